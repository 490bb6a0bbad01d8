"""cli: the ``lengthbench`` command, one module per subcommand; parses strings once into typed config."""

from __future__ import annotations

from typing import Optional, Sequence

__all__ = ["main"]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """The ``lengthbench`` command (``lengthbench.cli.app.main``; imported on call, so importing the
    package costs nothing and has no import cycle with its modules)."""
    from lengthbench.cli.app import main as run_main

    return run_main(argv)
