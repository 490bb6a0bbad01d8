"""The ``fixed-length`` table: minFDE_6 / minADE_6 / MR_6 at the full history, our rows above the TaPD
paper's published rows (``leaderboards/reference``), which are marked as numbers on other data.

Both use the paper's minADE convention (min over modes, our ``minADE_6_indep``; see
``lengthbench.core.metrics``). Ablation variants, other backbones and non-default training lengths
are left out, as in ``compare``.
"""

from __future__ import annotations

from typing import Final, Sequence

from lengthbench.core.metrics import paper_key
from lengthbench.reporting.methods import is_ablation_variant
from lengthbench.reporting.tables.footnotes import add_footnotes
from lengthbench.reporting.tables.groups import (
    RunGroup,
    choose_configs,
    on_demo_with_default_lengths,
    ordered_datasets,
    require_groups,
)
from lengthbench.reporting.tables.model import Column, Entry, Row, Stat, Table, rank_table
from lengthbench.reporting.tables.reference import load_reference, reference_metric
from lengthbench.reporting.tables.rows import (
    add_training_caption,
    budget_notes,
    build_rows,
    check_setups,
    method_rows,
    seed_note,
)
from lengthbench.reporting.tables.significance import attach_tests

__all__ = ["FIXED_LENGTH_METRICS", "build_fixed_length"]

FIXED_LENGTH_METRICS: Final = ("minFDE_6", "minADE_6", "MR_6")
_PUBLISHED_SOURCES: Final = {"av2": "tab:av2_single", "av1": "tab:table_av1"}
_DATASET_NAMES: Final = {"av2": "Argoverse 2 val", "av1": "Argoverse 1 val"}


def _published_rows(protocol: str, dataset: str, columns: Sequence[Column]) -> list[Row]:
    """The paper's full-history rows for a protocol, in the columns of ``dataset``; a column of our
    metric ``m`` shows the paper's number for the same quantity (``reference_metric(m)``: the
    paper's minADE_6 under ``minADE_6_indep``), or nothing where the paper publishes none."""
    source = _PUBLISHED_SOURCES.get(protocol)
    reference = [r for r in load_reference(table="fixed-length") if r.source == source]
    by_method: dict[str, dict[str, float]] = {}
    for ref in reference:
        by_method.setdefault(ref.method, {})[ref.metric] = ref.value
    section = (f"published, {_DATASET_NAMES[protocol]} ({source}, TaPD paper): other data and training, "
               "for orientation only")
    rows = []
    for method, values in by_method.items():
        cells = [[Entry(m, Stat(values[reference_metric(m)], float("nan"), 1)
                        if c.dataset == dataset and reference_metric(m) in values else None, published=True)
                  for m in c.metrics] for c in columns]
        rows.append(Row(stub=[f"{method} [paper]"], cells=cells, section=section, method="", rankable=False,
                        source=source))
    return rows


def build_fixed_length(groups: Sequence[RunGroup], metrics: Sequence[str] = FIXED_LENGTH_METRICS) -> Table:
    """minFDE_6 / minADE_6 / MR_6 at the full history: our rows, then the paper's published rows.

    ``metrics`` name the paper's quantities; each column shows our metric for the same quantity
    (``paper_key``), so the minADE column is ``minADE_6_indep`` (min over modes) for our rows and
    the paper's alike. A record without ``minADE_6_indep`` shows ``—`` there (never the official
    minADE_6)."""
    notes: list[str] = []
    groups = [g for g in groups if not is_ablation_variant(g.method) and on_demo_with_default_lengths(g)]
    groups = choose_configs(groups, lambda g: (g.method,), notes)
    groups = [g for g in groups if g.t_obs in g.lengths()]
    require_groups(groups, "fixed-length: no records evaluated at the full history",
                   "lengthbench compare --methods ori,tapd")
    datasets = ordered_datasets(groups)
    t_obs = {d: next(g.t_obs for g in groups if g.dataset == d) for d in datasets}
    ours = [paper_key(m) for m in metrics]
    columns = [Column(label=m, metrics=(m,), group=f"{d} ({t_obs[d]}Ts)", dataset=d, obs_len=t_obs[d])
               for d in datasets for m in ours]
    table = Table("fixed-length", "Full-history accuracy: our runs above the TaPD paper's published numbers "
                  "(minADE in the paper's convention, min over modes, in both)",
                  ["Method"], columns, build_rows(method_rows(groups, section="ours"), columns, backfill=False))
    check_setups(table)
    add_training_caption(table, groups)  # our runs' setup and seeds
    rank_table(table)
    attach_tests(table)
    training = budget_notes(table, groups)  # our rows only, before the published ones join
    shown: set[str] = set()
    for dataset in datasets:
        protocol = next(g.protocol_name for g in groups if g.dataset == dataset)
        if protocol in _PUBLISHED_SOURCES and protocol not in shown:
            shown.add(protocol)
            table.rows += _published_rows(protocol, dataset, columns)
    table.notes = [n for n in [seed_note(groups)] if n] + training + table.notes + notes
    if shown:
        table.notes.append("[paper]: published numbers (leaderboards/reference) on the real validation sets with "
                           "the paper's training; not comparable with runs on other data. Their minADE_6 is the "
                           "paper's min over modes, shown under minADE_6_indep beside ours in the same convention; "
                           "minFDE_6 and MR_6 mean the same in both conventions")
    return add_footnotes(table)
