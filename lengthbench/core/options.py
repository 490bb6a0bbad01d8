"""Options from the command line: ``--set key=value`` pairs and their strict conversion to typed values.

One coercer serves method options and preset settings: the type comes from the default value, and
a string that is not clearly of that type is a ``UserError`` naming the key (``amp=flase`` is an
error, never ``False``).
"""

from __future__ import annotations

import enum
from typing import Any, Mapping, Optional, Sequence

from lengthbench.core.errors import UserError

__all__ = ["TRUE_WORDS", "FALSE_WORDS", "coerce", "parse_set_options", "split_preset_options"]

TRUE_WORDS = frozenset({"1", "true", "yes", "on"})
FALSE_WORDS = frozenset({"0", "false", "no", "off"})


def coerce(raw: str, default: Any, flag: str, nullable: bool = False) -> Any:
    """``raw`` as the type of ``default``.

    Args:
        raw: the text after ``=``.
        default: the option's default; its type decides (a mode enum, bool, int, float, tuple of
            its first element's type, str). A ``None`` default keeps the text.
        flag: how the user wrote the key (``--set preset.amp``), for the error message.
        nullable: ``none`` gives None (settings whose default may be None, e.g. sizes).
    Raises:
        UserError: the text is not of that type.
    """
    text = raw.strip()
    if nullable and text.lower() == "none":
        return None
    if isinstance(default, enum.Enum):  # a mode (``core.method.Choice``): one of its values
        parse = getattr(type(default), "parse", None)
        return parse(text, flag) if parse is not None else type(default)(text)
    if isinstance(default, bool):
        if text.lower() in TRUE_WORDS:
            return True
        if text.lower() in FALSE_WORDS:
            return False
        raise UserError(f"{flag}={raw}: expects true or false")
    try:
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, (tuple, list)):
            element = type(default[0]) if default else str
            return tuple(element(v.strip()) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{flag}={raw}: expects a {type(default).__name__}") from None
    return text


def parse_set_options(pairs: Optional[Sequence[str]]) -> dict[str, str]:
    """``["k=v", ...]`` → ``{"k": "v"}``; a pair without ``=`` is a UserError."""
    options: dict[str, str] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {pair!r}: write it as key=value")
        options[key.strip()] = value.strip()
    return options


def split_preset_options(options: Mapping[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """``--set`` options → (preset settings without their ``preset.`` prefix, method options)."""
    preset = {k.removeprefix("preset."): v for k, v in options.items() if k.startswith("preset.")}
    method = {k: v for k, v in options.items() if not k.startswith("preset.")}
    return preset, method
