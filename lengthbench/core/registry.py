"""Name → factory registries for methods, backbones and datasets.

Each module registers itself with a decorator::

    @register_method("ori")
    class Ori(Method): ...

Names are resolved lazily: the modules that define methods (``baselines``, ``tapd``) and the
built-in backbones and datasets are imported the first time a registry is asked for a name, via
the explicit list in ``PLUGIN_MODULES``, so adding a method is adding one file plus one line there.
Duplicates are refused; an unknown name raises ``UnknownNameError`` listing the known ones.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Callable, Generic, Iterator, TypeVar

__all__ = [
    "Registry",
    "UnknownNameError",
    "METHODS",
    "BACKBONES",
    "DATASETS",
    "register_method",
    "register_backbone",
    "register_dataset",
    "load_plugins",
]

T = TypeVar("T")

# Modules imported before any lookup; each registers its names at import.
PLUGIN_MODULES: tuple[str, ...] = (
    "lengthbench.data.datasets",
    "lengthbench.backbones",
    "baselines",
    "tapd",
)


class UnknownNameError(KeyError):
    """An unknown registry name; the message lists the known names and the closest match."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class Registry(Generic[T]):
    """A registry of one kind of thing (``kind`` is used in messages)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        def decorator(obj: T) -> T:
            self.add(name, obj)
            return obj

        return decorator

    def add(self, name: str, obj: T) -> None:
        if name in self._entries and self._entries[name] is not obj:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = obj

    def get(self, name: str) -> T:
        load_plugins()
        if name not in self._entries:
            known = sorted(self._entries)
            close = difflib.get_close_matches(name, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}{hint}; known {self.kind}s: {', '.join(known) or 'none'}"
            )
        return self._entries[name]

    def names(self) -> list[str]:
        load_plugins()
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        load_plugins()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


METHODS: Registry = Registry("method")
BACKBONES: Registry = Registry("backbone")
DATASETS: Registry = Registry("dataset")

register_method = METHODS.register
register_backbone = BACKBONES.register
register_dataset = DATASETS.register

_loaded = False


def load_plugins() -> None:
    """Import every plugin module once (idempotent). A missing optional module is skipped."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    for module in PLUGIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:
            # Only a module that does not exist yet is skipped; errors inside a module propagate.
            if error.name != module and not module.startswith(str(error.name)):
                raise
