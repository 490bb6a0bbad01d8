"""The ``plugplay`` table: methods on the ``hivt`` backbone (upper section) beside the same methods
on ``demo`` (lower section)."""

from __future__ import annotations

from typing import Sequence

from lengthbench.reporting.methods import backbone_label, method_label, method_sort_key
from lengthbench.reporting.tables.budget import setup_section
from lengthbench.reporting.tables.groups import RunGroup, choose_configs, require_groups
from lengthbench.reporting.tables.model import Table
from lengthbench.reporting.tables.rows import (
    DEFAULT_METRICS,
    RowSpec,
    build_rows,
    caption_metrics,
    finish_table,
    length_columns,
    rows_by,
    several_setups,
)

__all__ = ["build_plugplay"]


def build_plugplay(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """Methods on the ``hivt`` backbone (upper section) beside the same methods on ``demo`` (lower)."""
    notes: list[str] = []
    hivt = [g for g in groups if g.backbone == "hivt" and g.default_lengths]
    require_groups(hivt, "plugplay: no records with backbone hivt",
                   "lengthbench compare --backbone hivt --methods ori,it,fln,tapd", dataset="sim-av1")
    methods = {g.method for g in hivt}
    demo = [g for g in groups if g.backbone == "demo" and g.method in methods and g.default_lengths]
    chosen = choose_configs(hivt + demo, lambda g: (g.method, g.backbone), notes)
    rows = rows_by(chosen, lambda g: (g.backbone != "hivt", method_sort_key(g.method),
                                      method_label(g.method, g.backbone)))
    specs, several = [], several_setups(rows)
    for (setup, (on_demo, _, label)), by in rows.items():
        backbone = "demo" if on_demo else "hivt"
        specs.append(RowSpec([label], next(iter(by.values())).method, by,
                             section=setup_section(backbone_label(backbone), setup, several), setting=backbone))
    columns = length_columns(chosen, metrics, backfill=False, all_lengths=False)
    table = Table("plugplay", f"Plug and play: the methods on HiVT and on DeMo ({caption_metrics(metrics)})",
                  ["Method"], columns, build_rows(specs, columns, backfill=False))
    return finish_table(table, chosen, notes)
