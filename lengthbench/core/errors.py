"""Errors a user can act on.

Anything raised as ``UserError`` reaches the user as one line ``error: <message>`` and exit
status 2 from the CLI, with no traceback. Messages name the file or value at fault and say what
to do about it.
"""

from __future__ import annotations

__all__ = ["UserError", "DataError"]


class UserError(ValueError):
    """A problem with the user's input (a name, a value, a path); the message says what to do."""


class DataError(UserError):
    """A data file that cannot be used; ``path`` names it."""

    def __init__(self, path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
