"""TaPD's own table kinds: ``ablation``, ``combination`` and ``backfill`` (the TaPD paper's tables).

Importing this module registers them with ``lengthbench.reporting.tables.kinds`` and declares
``tapd-ps`` and ``tapd-oaf`` ablation variants, which the shared tables (compare, fixed-length)
then leave to the ablation table. The tables are built with reporting's public helpers
(``tables.groups``, ``tables.rows``); they know their own rows:

- ``ablation``: PS / PKD / TBM check marks × lengths, from ``it`` (none of them), ``tapd-ps``,
  ``tapd-oaf`` and ``tapd``; the switches are read from the method classes (``use_pkd``,
  ``use_tbm``; every TaPD variant shares parameters).
- ``combination``: ``it`` and ``tapd`` trained on different ``train_lengths`` × lengths (TaPD-k:
  trained on k lengths).
- ``backfill``: ``RunRecord.backfill_metrics`` (the reconstructed hidden past; FDE at the oldest
  step) per short length, for every method that records them.
"""

from __future__ import annotations

from typing import Final, Optional, Sequence

from lengthbench.reporting.methods import declare_ablation_variants, method_label
from lengthbench.reporting.tables.budget import setup_section
from lengthbench.reporting.tables.groups import RunGroup, choose_configs, on_demo_with_default_lengths, require_groups
from lengthbench.reporting.tables.kinds import register_table_kind
from lengthbench.reporting.tables.model import Table
from lengthbench.reporting.tables.rows import (
    DEFAULT_METRICS,
    RowSpec,
    build_rows,
    caption_metrics,
    finish_table,
    length_columns,
    method_rows,
    rows_by,
    several_setups,
)
from tapd.method import TaPD, TaPDOAF, TaPDPS

__all__ = ["ABLATION_SWITCHES", "build_ablation", "build_combination", "build_backfill"]

BASELINE: Final = "it"  # isolated training: one model per length, none of TaPD's components
COMPONENTS: Final = ("PS", "PKD", "TBM")
# PS (parameter sharing) is what every TaPD variant is; PKD and TBM are switched on the classes.
ABLATION_SWITCHES: Final = {BASELINE: (False, False, False),
                            **{cls.name: (True, cls.use_pkd, cls.use_tbm) for cls in (TaPDPS, TaPDOAF, TaPD)}}
CHECK: Final = "✓"

declare_ablation_variants(TaPDPS.name, TaPDOAF.name)


def _setting(switches: tuple[bool, ...]) -> str:
    """``PS+PKD`` for the switches that are on, ``none`` when none is."""
    return "+".join(c for c, on in zip(COMPONENTS, switches, strict=True) if on) or "none"


def build_ablation(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """PS / PKD / TBM check marks × lengths from ``it``, ``tapd-ps``, ``tapd-oaf``, ``tapd``."""
    notes: list[str] = []
    groups = [g for g in groups if g.method in ABLATION_SWITCHES and on_demo_with_default_lengths(g)]
    groups = choose_configs(groups, lambda g: (g.method,), notes)
    order = list(ABLATION_SWITCHES)
    require_groups(groups, f"ablation: no records of {', '.join(order[:-1])} or {order[-1]}",
                   f"lengthbench compare --methods {','.join(order)}")
    rows = rows_by(groups, lambda g: (order.index(g.method),))
    several = several_setups(rows)
    specs = [RowSpec([CHECK if on else "" for on in ABLATION_SWITCHES[order[i]]], order[i], by,
                     section=setup_section("", setup, several), setting=_setting(ABLATION_SWITCHES[order[i]]))
             for (setup, (i,)), by in rows.items()]
    columns = length_columns(groups, metrics, backfill=False, all_lengths=False)
    table = Table("ablation", f"Ablation of TaPD ({caption_metrics(metrics)}): PS parameter sharing, "
                  "PKD progressive distillation (OAF), TBM temporal backfilling", list(COMPONENTS), columns,
                  build_rows(specs, columns, backfill=False))
    notes.append("rows: " + ", ".join(f"{name} ({_setting(on)})" for name, on in ABLATION_SWITCHES.items()))
    return finish_table(table, groups, notes)


def _combination_key(group: RunGroup) -> tuple[int, ...]:
    """Training lengths as positions counted from the full length (AV2 30/40/50 and AV1 10/15/20 are both
    ``(-3, -2, -1)``), so one row spans datasets; lengths off the standard grid keep their values."""
    lengths, standard = group.train_lengths or group.standard_lengths, group.standard_lengths
    if all(n in standard for n in lengths):
        return tuple(sorted(standard.index(n) - len(standard) for n in lengths))
    return tuple(sorted(1000 + n for n in lengths))


def _combination_text(lengths: Optional[tuple[int, ...]]) -> str:
    return "/".join(map(str, lengths)) if lengths else "-"


def build_combination(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """``it`` and ``tapd`` with each distinct ``train_lengths`` × lengths (TaPD-k: trained on k lengths)."""
    notes: list[str] = []
    tapd = [g for g in groups if g.method == TaPD.name and g.backbone in (None, "demo")]
    require_groups(tapd, "combination: no tapd records", "lengthbench run --method tapd --train-lengths 30,40,50",
                   note="(and 20,30,40,50 and the default)")
    it = [g for g in groups if g.method == BASELINE and on_demo_with_default_lengths(g)]
    chosen = (choose_configs(it, lambda g: (BASELINE,), notes)
              + choose_configs(tapd, lambda g: (g.train_lengths,), notes))
    rows = rows_by(chosen, lambda g: (g.method != BASELINE, len(_combination_key(g)), _combination_key(g))
                   if g.method != BASELINE else (False, 0, ()))
    specs, several = [], several_setups(rows)
    for (setup, (is_tapd, _, positions)), by in rows.items():
        label = method_label(TaPD.name, "demo") + f"-{len(positions)}" if is_tapd else method_label(BASELINE, "demo")
        texts = list(dict.fromkeys(_combination_text(g.train_lengths) for g in by.values()))
        text = "; ".join(texts) if is_tapd else "-"
        specs.append(RowSpec([label, text], TaPD.name if is_tapd else BASELINE, by, setting=text,
                             section=setup_section("", setup, several)))
    columns = length_columns(chosen, metrics, backfill=False, all_lengths=False)
    table = Table("combination", f"TaPD trained on different length combinations ({caption_metrics(metrics)})",
                  ["Method", "Combination"], columns, build_rows(specs, columns, backfill=False))
    return finish_table(table, chosen, notes)


def build_backfill(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """The reconstructed hidden past (``backfill_metrics``; FDE at the oldest step) per short length."""
    notes: list[str] = []
    groups = [g for g in groups if any(r.backfill_metrics for r in g.records) and g.default_lengths]
    groups = choose_configs(groups, lambda g: (g.method, g.backbone), notes)
    require_groups(groups, "backfill: no records with backfill metrics", "lengthbench run --method tapd")
    columns = length_columns(groups, metrics, backfill=True, all_lengths=False)
    table = Table("backfill", f"Backfilled (hidden) past, {caption_metrics(metrics)} against the true past; "
                  "FDE at the oldest hidden step", ["Method"], columns,
                  build_rows(method_rows(groups), columns, backfill=True))
    return finish_table(table, groups, notes, backfill=True)


register_table_kind("ablation", lambda inputs: build_ablation(inputs.groups, inputs.metrics), order=20)
register_table_kind("combination", lambda inputs: build_combination(inputs.groups, inputs.metrics), order=30)
register_table_kind("backfill", lambda inputs: build_backfill(inputs.groups, inputs.metrics), order=40)
