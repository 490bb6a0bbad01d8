"""Name → factory registries for methods, backbones and datasets, resolved lazily.

Each module registers its objects with a decorator::

    @register_method("ori")
    class Ori(Method): ...

and each registry knows, without importing anything, which module defines which name: the
built-in names are declared in ``BUILTIN`` below, and a user's own package declares its names as
entry points (``[project.entry-points."lengthbench.methods"] my-method = "my_pkg.my_method"``,
likewise ``lengthbench.backbones`` / ``lengthbench.datasets``; the value is the module to import).
``names()`` lists every declared name without importing a module (``lengthbench list`` needs no
torch); ``get(name)`` imports only the module that defines ``name``. Adding a method is adding one
file plus one line here (or one entry point in another package). Duplicates are refused; an
unknown name raises ``UnknownNameError`` with the known names and the closest match.
"""

from __future__ import annotations

import difflib
import importlib
from importlib.metadata import entry_points
from typing import Callable, Generic, Iterator, Mapping, TypeVar

__all__ = [
    "Registry",
    "UnknownNameError",
    "BUILTIN",
    "METHODS",
    "BACKBONES",
    "DATASETS",
    "register_method",
    "register_backbone",
    "register_dataset",
    "load_plugins",
]

T = TypeVar("T")

# name -> module that registers it, per registry kind (the explicit import list of DESIGN.md).
BUILTIN: Mapping[str, Mapping[str, str]] = {
    "method": {
        "cv": "baselines.cv", "ori": "baselines.ori", "it": "baselines.it", "dto": "baselines.dto",
        "fln": "baselines.fln", "lakd": "baselines.lakd", "clls": "baselines.clls",
        "tapd": "tapd", "tapd-oaf": "tapd", "tapd-ps": "tapd",
    },
    "backbone": {"demo": "lengthbench.backbones.demo", "hivt": "lengthbench.backbones.hivt"},
    "dataset": {name: "lengthbench.data.datasets" for name in ("av2", "av1", "sim-av2", "sim-av1")},
}
ENTRY_POINT_GROUPS: Mapping[str, str] = {"method": "lengthbench.methods", "backbone": "lengthbench.backbones",
                                         "dataset": "lengthbench.datasets"}


class UnknownNameError(KeyError):
    """An unknown registry name; the message lists the known names and the closest match."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class Registry(Generic[T]):
    """A registry of one kind of thing (``kind`` is used in messages and names its declarations)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, T] = {}
        self._declared: dict[str, str] | None = None  # name -> module, read on first use

    def register(self, name: str) -> Callable[[T], T]:
        def decorator(obj: T) -> T:
            self.add(name, obj)
            return obj

        return decorator

    def add(self, name: str, obj: T) -> None:
        if name in self._entries and self._entries[name] is not obj:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = obj

    def declared(self) -> dict[str, str]:
        """Every declared name and the module that defines it (built-ins, then entry points)."""
        if self._declared is None:
            declared = dict(BUILTIN.get(self.kind, {}))
            for point in entry_points(group=ENTRY_POINT_GROUPS.get(self.kind, "")):
                if point.name in declared and declared[point.name] != point.value:
                    raise ValueError(f"{self.kind} {point.name!r} is declared twice "
                                     f"({declared[point.name]}, {point.value})")
                declared[point.name] = point.value.split(":")[0]
            self._declared = declared
        return self._declared

    def get(self, name: str) -> T:
        if name not in self._entries and name in self.declared():
            importlib.import_module(self.declared()[name])  # registers the name on import
        if name not in self._entries:
            known = self.names()
            close = difflib.get_close_matches(name, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}{hint}; known {self.kind}s: {', '.join(known) or 'none'}"
            )
        return self._entries[name]

    def names(self) -> list[str]:
        """Declared and registered names, without importing anything."""
        return sorted(set(self._entries) | set(self.declared()))

    def __contains__(self, name: str) -> bool:
        return name in self._entries or name in self.declared()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


METHODS: Registry = Registry("method")
BACKBONES: Registry = Registry("backbone")
DATASETS: Registry = Registry("dataset")

register_method = METHODS.register
register_backbone = BACKBONES.register
register_dataset = DATASETS.register


def load_plugins() -> None:
    """Import every declared module (for code that needs every object, e.g. a test over the registry)."""
    for registry in (METHODS, BACKBONES, DATASETS):
        for name in registry.names():
            registry.get(name)
