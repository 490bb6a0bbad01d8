"""The ``compare`` table: methods × observation lengths, datasets side by side (AV2 left, AV1 right).

Cells are ``minADE_6/minFDE_6`` by default (``--metric``). Ablation variants (declared by their
plugin, e.g. ``tapd-ps``), non-default training lengths and backbones other than ``demo`` are
left to their own tables. ``compare_groups`` is that selection (the plots use it too).
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

from lengthbench.reporting.methods import is_ablation_variant
from lengthbench.reporting.tables.groups import RunGroup, choose_configs, on_demo_with_default_lengths, require_groups
from lengthbench.reporting.tables.model import Table
from lengthbench.reporting.tables.rows import (
    DEFAULT_METRICS,
    build_rows,
    caption_metrics,
    finish_table,
    length_columns,
    method_rows,
)

__all__ = ["compare_groups", "build_compare"]


def compare_groups(groups: Sequence[RunGroup], methods: Optional[Sequence[str]] = None,
                   notes: Optional[list[str]] = None) -> list[RunGroup]:
    """The groups a compare table shows: demo backbone (or none), default training lengths, one config
    per dataset × method (``choose_configs``); ablation variants only when named in ``methods``."""
    notes = notes if notes is not None else []
    keep = [g for g in groups if on_demo_with_default_lengths(g)
            and (g.method in methods if methods else not is_ablation_variant(g.method))]
    return choose_configs(keep, lambda g: (g.method,), notes)


def build_compare(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS,
                  all_lengths: bool = False, select_default: bool = True,
                  lengths: Optional[Mapping[str, Sequence[int]]] = None) -> Table:
    """Methods × lengths (datasets side by side). ``select_default=False`` shows every group given
    (``lengthbench compare`` passes exactly its own records); ``lengths`` restricts a dataset's columns."""
    notes: list[str] = []
    if select_default:
        groups = compare_groups(groups, notes=notes)
    require_groups(groups, "compare: no records of methods on the demo backbone with the default training lengths",
                   "lengthbench compare --methods ori,it,tapd")
    columns = length_columns(groups, metrics, backfill=False, all_lengths=all_lengths, only=lengths)
    table = Table("compare", f"{caption_metrics(metrics)} by observation length (Ts = observed steps)", ["Method"],
                  columns, build_rows(method_rows(groups), columns, backfill=False))
    notes.append("the paper's numbers (real Argoverse data): leaderboards/reference/compare.csv (tab:av2_av1_compare)")
    return finish_table(table, groups, notes)
