"""Building a rows × observation-length table from seed groups: the helpers every kind shares.

A kind picks its groups, describes its rows (``RowSpec``: stub cells, method, ``{dataset: group}``),
takes the length columns (``length_columns``: per dataset, AV2 left) and builds the rows
(``build_rows``). ``finish_table`` ranks the cells (best bold, second underlined per column, metric
and section), tests each best's lead where per-sample files allow (``significance``), and adds the
seed note and the footnotes (``footnotes``). Plugins' table kinds (``tapd.tables``) use these too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Final, Mapping, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.metrics import metric_keys
from lengthbench.reporting.methods import method_label, method_sort_key
from lengthbench.reporting.statistics import DEFAULT_ALPHA
from lengthbench.reporting.tables.footnotes import add_footnotes
from lengthbench.reporting.tables.groups import RunGroup, ordered_datasets
from lengthbench.reporting.tables.model import Column, Entry, Row, Table, rank_table
from lengthbench.reporting.tables.significance import attach_tests

__all__ = ["DEFAULT_METRICS", "parse_metrics", "RowSpec", "length_columns", "build_rows", "rows_by",
           "method_rows", "seed_note", "caption_metrics", "finish_table"]

DEFAULT_METRICS: Final = ("minADE_6", "minFDE_6")


def parse_metrics(text: str | Sequence[str], backfill: bool = False) -> tuple[str, ...]:
    """``"minADE_6,minFDE_6"`` → a tuple of metric keys; unknown keys are a UserError."""
    names = [m.strip() for m in (text.split(",") if isinstance(text, str) else text) if m.strip()]
    known = metric_keys((1, 6))
    if not names:
        raise UserError(f"--metric: name at least one metric, e.g. minADE_6,minFDE_6; known: {', '.join(known)}")
    for name in names:
        if name not in known:
            raise UserError(f"--metric {name}: unknown metric; known: {', '.join(known)}")
    return tuple(names)


@dataclass
class RowSpec:
    """One row to build: its ``stub`` cells, the ``method`` behind it and its groups by dataset."""

    stub: list[str]
    method: str
    groups: dict[str, RunGroup]
    section: str = ""
    setting: str = ""


def length_columns(groups: Sequence[RunGroup], metrics: tuple[str, ...], backfill: bool,
                   all_lengths: bool, only: Optional[Mapping[str, Sequence[int]]] = None) -> list[Column]:
    """Per dataset (AV2 left), its lengths: the protocol's standard ones present (all present when
    ``all_lengths`` or when none is standard; those of ``only[dataset]`` when given); backfill
    tables keep only lengths below ``t_obs``."""
    columns = []
    for dataset in ordered_datasets(groups):
        mine = [g for g in groups if g.dataset == dataset]
        present = set().union(*(g.lengths(backfill) for g in mine))
        if backfill:
            present = {n for n in present if n < mine[0].t_obs}
        standard = present & set(mine[0].standard_lengths)
        lengths = sorted(present if all_lengths or not standard else standard)
        if only is not None and dataset in only:
            lengths = [n for n in lengths if n in set(only[dataset])]
        columns += [Column(label=f"{n}Ts", metrics=metrics, group=dataset, dataset=dataset, obs_len=n) for n in lengths]
    return columns


def _entry(group: Optional[RunGroup], obs_len: int, metric: str, backfill: bool) -> Entry:
    """The cell entry of ``group``; unavailable (never another metric) when a seed's record lacks ``metric``."""
    if group is None:
        return Entry(metric)
    lacking = group.lacking(obs_len, metric, backfill)
    if lacking:
        which = (f"the record of seed {lacking[0]} predates" if len(lacking) == 1
                 else f"the records of seeds {', '.join(map(str, lacking))} predate")
        return Entry(metric, unavailable=f"{which} {metric}; rerun eval", lacking_seeds=tuple(lacking))
    runs = group.seed_runs(obs_len, metric, backfill)
    return Entry(metric, group.stat(obs_len, metric, backfill), runs=runs, n_runs=len(group.records))


def build_rows(specs: Sequence[RowSpec], columns: Sequence[Column], backfill: bool) -> list[Row]:
    """The table rows of ``specs`` in ``columns`` (each column's dataset and length, each of its metrics)."""
    rows = []
    for spec in specs:
        cells = [[_entry(spec.groups.get(c.dataset), c.obs_len, m, backfill) for m in c.metrics] for c in columns]
        rows.append(Row(stub=spec.stub, cells=cells, section=spec.section, method=spec.method, setting=spec.setting,
                        config_hashes={d: g.config_hash for d, g in spec.groups.items()},
                        run_dirs={d: list(g.run_dirs) for d, g in spec.groups.items()},
                        caveats=[c for g in spec.groups.values() for c in g.caveats()]))
    return rows


def rows_by(groups: Sequence[RunGroup], key: Callable[[RunGroup], tuple]) -> dict[tuple, dict[str, RunGroup]]:
    """``{row key: {dataset: group}}`` in the order of the sorted keys."""
    rows: dict[tuple, dict[str, RunGroup]] = {}
    for group in groups:
        rows.setdefault(key(group), {})[group.dataset] = group
    return dict(sorted(rows.items()))


def method_rows(groups: Sequence[RunGroup], section: str = "") -> list[RowSpec]:
    """One row per method label (``DeMo_TaPD``), in the methods' order, datasets side by side."""
    rows = rows_by(groups, lambda g: (method_sort_key(g.method), method_label(g.method, g.backbone)))
    return [RowSpec([label], next(iter(by.values())).method, by, section=section) for (_, label), by in rows.items()]


def seed_note(groups: Sequence[RunGroup]) -> Optional[str]:
    """How many seeds each row averages."""
    counts = sorted({len(g.records) for g in groups})
    if counts == [1]:
        return "one seed per run"
    return f"mean ± std over seeds ({'/'.join(map(str, counts))} seeds per row; n_seeds in the CSV)"


def caption_metrics(metrics: Sequence[str]) -> str:
    return "/".join(metrics)


def finish_table(table: Table, groups: Sequence[RunGroup], notes: Sequence[str], backfill: bool = False,
                 alpha: float = DEFAULT_ALPHA) -> Table:
    """Rank, test the leads, and add the seed note, ``notes`` and the footnotes."""
    rank_table(table)
    attach_tests(table, backfill=backfill, alpha=alpha)
    note = seed_note(groups)
    table.notes = ([note] if note else []) + table.notes + list(notes)
    return add_footnotes(table)
