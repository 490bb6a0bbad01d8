"""Building a rows × observation-length table from seed groups: the helpers every kind shares.

A kind picks its groups, describes its rows (``RowSpec``: stub cells, method, ``{dataset: group}``),
takes the length columns (``length_columns``: per dataset, AV2 left) and builds the rows
(``build_rows``). ``finish_table`` ranks the cells (best bold, second underlined per column, metric
and section), tests each best's lead where per-sample files allow (``significance``), names the
training setups and seeds in the caption (``training_caption``), and adds the seed note, the
budget notes (``budget``: each training setup's protocol and every row's counted updates) and the
footnotes (``footnotes``). Plugins' table kinds (``tapd.tables``) use these too.

Training setups (preset and budget protocol) never mix in a ranking: ``rows_by`` keys every row by
its setup, a kind puts each setup in its own section (``budget.setup_section``) when the table
holds several, and ``finish_table`` refuses a section whose rows trained under different setups.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Final, Mapping, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.metrics import metric_keys
from lengthbench.reporting.methods import method_label, method_sort_key
from lengthbench.reporting.statistics import DEFAULT_ALPHA
from lengthbench.reporting.tables.budget import TrainingSetup, budget_note, cost_text, setup_section, updates_text
from lengthbench.reporting.tables.footnotes import add_footnotes, row_name
from lengthbench.reporting.tables.groups import RunGroup, ordered_datasets
from lengthbench.reporting.tables.model import Column, Entry, Row, Table, rank_table
from lengthbench.reporting.tables.significance import attach_tests
from lengthbench.results import scored_on

__all__ = ["DEFAULT_METRICS", "parse_metrics", "RowSpec", "length_columns", "build_rows", "rows_by",
           "several_setups", "method_rows", "seed_note", "check_setups", "budget_notes", "caption_metrics",
           "seeds_text", "training_caption", "add_training_caption", "finish_table"]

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


def parse_metric(text: str, what: str) -> str:
    """One metric key (``--metric`` of a command that decides on one: ``what`` names it in the error)."""
    metrics = parse_metrics(text)  # an unknown name is a UserError listing the known ones
    if len(metrics) != 1:
        raise UserError(f"--metric {text}: {what} is about one metric; name one, e.g. minFDE_6")
    return metrics[0]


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
                        scored_on={d: scored_on(g.records) for d, g in spec.groups.items()},
                        run_dirs={d: list(g.run_dirs) for d, g in spec.groups.items()},
                        caveats=[c for g in spec.groups.values() for c in g.caveats()],
                        setups=tuple(dict.fromkeys(g.setup for g in spec.groups.values() if g.setup is not None)),
                        updates=[updates_text(r) for g in spec.groups.values() if g.setup is not None
                                 for r in g.records],
                        cost=_row_cost(spec.groups)))
    return rows


def _row_cost(groups: Mapping[str, RunGroup]) -> str:
    """``cost_text`` of a row's trained runs; per dataset (``sim-av2: …``) when it spans several."""
    trained = {dataset: group for dataset, group in groups.items() if group is not None and group.setup is not None}
    texts = {dataset: cost_text(group.records) for dataset, group in trained.items()}
    texts = {dataset: text for dataset, text in texts.items() if text}
    if len(texts) == 1:
        return next(iter(texts.values()))
    return ", ".join(f"{dataset}: {text}" for dataset, text in texts.items())


RowKey = tuple[Optional[TrainingSetup], tuple]


def _setup_order(setup: Optional[TrainingSetup]) -> tuple:
    return setup.sort_key if setup is not None else (-1,)


def rows_by(groups: Sequence[RunGroup], key: Callable[[RunGroup], tuple]) -> dict[RowKey, dict[str, RunGroup]]:
    """``{(training setup, row key): {dataset: group}}``, by setup, then key. Runs of two setups never
    share a row; a run that trains nothing (no setup: cv) joins its row in every setup present."""
    setups = sorted({g.setup for g in groups if g.setup is not None}, key=_setup_order) or [None]
    rows: dict[RowKey, dict[str, RunGroup]] = {}
    for group in groups:
        for setup in [group.setup] if group.setup is not None else setups:
            rows.setdefault((setup, key(group)), {})[group.dataset] = group
    return dict(sorted(rows.items(), key=lambda item: (_setup_order(item[0][0]), item[0][1])))


def several_setups(rows: Mapping[RowKey, object]) -> bool:
    """Whether ``rows_by``'s rows span more than one training setup (each then needs its own section)."""
    return len({setup for setup, _ in rows if setup is not None}) > 1


def method_rows(groups: Sequence[RunGroup], section: str = "") -> list[RowSpec]:
    """One row per method label (``DeMo_TaPD``) and training setup, in the methods' order, datasets
    side by side; a section per setup when there are several."""
    rows = rows_by(groups, lambda g: (method_sort_key(g.method), method_label(g.method, g.backbone)))
    several = several_setups(rows)
    return [RowSpec([label], next(iter(by.values())).method, by, section=setup_section(section, setup, several))
            for (setup, (_, label)), by in rows.items()]


def seed_note(groups: Sequence[RunGroup]) -> Optional[str]:
    """How many seeds each row averages: ``mean ± std over 3 seeds per row``, ``one seed per row (no
    std)``, or for rows of different counts ``mean ± std over seeds: 1 or 3 per row``."""
    counts = sorted({len(g.records) for g in groups})
    if not counts:
        return None
    if counts == [1]:
        return "one seed per row (no std)"
    if len(counts) == 1:
        return f"mean ± std over {counts[0]} seeds per row (n_seeds in the CSV)"
    listed = ", ".join(map(str, counts[:-1])) + f" or {counts[-1]}"
    return f"mean ± std over seeds: {listed} per row, a row of one seed without std (n_seeds in the CSV)"


def check_setups(table: Table) -> None:
    """A ``UserError`` when a section's rows trained under different setups (a ranking across budget
    protocols or presets would compare updates, not methods)."""
    for section in table.sections:
        setups = list(dict.fromkeys(s for row in table.rows_in(section) for s in row.setups))
        if len(setups) > 1:
            where = f"section {section!r} of " if section else ""
            raise UserError(f"{where}table {table.kind} mixes training setups ({'; '.join(s.label for s in setups)}); "
                            "its kind must give each setup its own section, or keep one setup in the runs folder")


def budget_notes(table: Table, groups: Sequence[RunGroup]) -> list[str]:
    """One note per training setup in the table: protocol, U and every row's counted updates."""
    setups = sorted({s for row in table.rows for s in row.setups}, key=lambda s: s.sort_key)
    notes = []
    for setup in setups:
        rows = [(row_name(row), row.updates, row.cost) for row in table.rows if setup in row.setups]
        records = [r for g in groups if g.setup == setup for r in g.records]
        notes.append(budget_note(setup, rows, records))
    if len(setups) > 1:
        notes.append("rows of different training setups are ranked and tested only within their own section")
    return notes


def caption_metrics(metrics: Sequence[str]) -> str:
    return "/".join(metrics)


def seeds_text(seeds: Sequence[int]) -> str:
    """``seed 0``, ``seeds 0, 1, 2``, ``seeds 0–9`` (a run of more than three)."""
    values = sorted(set(int(s) for s in seeds))
    if len(values) == 1:
        return f"seed {values[0]}"
    if len(values) > 3 and values == list(range(values[0], values[-1] + 1)):
        return f"seeds {values[0]}–{values[-1]}"
    return "seeds " + ", ".join(map(str, values))


def training_caption(table: Table, groups: Sequence[RunGroup]) -> str:
    """What the caption says of the runs behind the table: the training setup (preset and budget
    protocol; each setup when sections hold several) and the seeds, e.g. ``preset quick, budget
    updates; seeds 0, 1, 2``; ``""`` without runs."""
    setups = sorted({s for row in table.rows for s in row.setups}, key=lambda s: s.sort_key)
    parts = []
    if len(setups) == 1:
        parts.append(setups[0].label)
    elif setups:
        parts.append(f"{len(setups)} training setups, each in its own section: "
                     + " | ".join(s.label for s in setups))
    seeds = [r.seed for g in groups for r in g.records]
    if seeds:
        parts.append(seeds_text(seeds))
    return "; ".join(parts)


def add_training_caption(table: Table, groups: Sequence[RunGroup]) -> None:
    """Append ``training_caption`` to the table's caption (`` — preset quick, budget updates; seeds 0, 1, 2``)."""
    text = training_caption(table, groups)
    if text:
        table.caption = f"{table.caption} — {text}"


def finish_table(table: Table, groups: Sequence[RunGroup], notes: Sequence[str], backfill: bool = False,
                 alpha: float = DEFAULT_ALPHA) -> Table:
    """Rank, test the leads, name the training setups and seeds in the caption, and add the seed
    note, ``notes`` and the footnotes."""
    check_setups(table)
    add_training_caption(table, groups)
    rank_table(table)
    attach_tests(table, backfill=backfill, alpha=alpha)
    note = seed_note(groups)
    table.notes = ([note] if note else []) + budget_notes(table, groups) + table.notes + list(notes)
    return add_footnotes(table)
