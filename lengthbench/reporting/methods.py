"""What reporting knows about methods and backbones: row labels, row order, ablation variants.

Methods are read from their classes through the registry (``METHODS.get(name)``): ``label`` /
``display_name()`` is the name a table prints and ``order`` the row position (lower first, ties by
name). A record of a method that is no longer registered still renders: its label is its name and
its order ``UNKNOWN_ORDER`` (after every registered method).

Backbone labels are a small mapping here (``BACKBONE_LABELS``; an unlisted backbone prints its
registry name): the backbone registry holds factory functions without metadata, and a label is
the paper's spelling of a name, which reporting may know without importing any model code.

Ablation variants (``declare_ablation_variants``) are methods that exist to take a method apart
(TaPD's ``tapd-ps``, ``tapd-oaf``): the shared tables (compare, fixed-length, the plots' default
selection) leave them to the tables of the method that declares them, unless they are named.
"""

from __future__ import annotations

from typing import Final, Optional

from lengthbench.core.registry import METHODS

__all__ = ["UNKNOWN_ORDER", "BACKBONE_LABELS", "method_display_name", "method_order", "method_sort_key",
           "backbone_label", "method_label", "declare_ablation_variants", "is_ablation_variant"]

UNKNOWN_ORDER: Final = 100
BACKBONE_LABELS: Final = {"demo": "DeMo", "hivt": "HiVT"}

_ablation_variants: set[str] = set()


def _method_class(name: str) -> Optional[type]:
    """The registered class of ``name``, or None for a method no longer registered."""
    return METHODS.get(name) if name in METHODS else None


def method_display_name(name: str) -> str:
    """The method's ``display_name()`` (``TaPD``), or ``name`` when it is not registered."""
    cls = _method_class(name)
    return cls.display_name() if cls is not None else name


def method_order(name: str) -> int:
    """The method's ``order``, or ``UNKNOWN_ORDER`` when it is not registered."""
    cls = _method_class(name)
    return int(cls.order) if cls is not None else UNKNOWN_ORDER


def method_sort_key(name: str) -> tuple[int, str]:
    """Rows by the methods' ``order`` (the paper's: cv, ori, it, dto, fln, lakd, clls, TaPD's variants,
    tapd), ties and unregistered methods by name."""
    return (method_order(name), name)


def backbone_label(backbone: str) -> str:
    """``DeMo`` for ``demo``; an unlisted backbone prints its registry name."""
    return BACKBONE_LABELS.get(backbone, backbone)


def method_label(method: str, backbone: Optional[str]) -> str:
    """``DeMo_TaPD``-style row names (``CV`` for methods without a backbone)."""
    name = method_display_name(method)
    return f"{backbone_label(backbone)}_{name}" if backbone else name


def declare_ablation_variants(*names: str) -> None:
    """Mark methods as ablation variants (called by the plugin whose tables show them)."""
    _ablation_variants.update(names)


def is_ablation_variant(name: str) -> bool:
    """Whether the plugin of method ``name`` declared it an ablation variant (importing the
    method's module, which declares its variants)."""
    _method_class(name)
    return name in _ablation_variants
