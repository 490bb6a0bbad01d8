"""The format-independent table that every ``lengthbench tables`` kind is built into.

A ``Table`` has stub columns (method, setting, check marks …), value ``Column``s (a dataset and
an observation length, or a metric), and ``Row``s grouped into sections. Each cell holds one
``Entry`` per metric (``0.617/1.203`` is two entries), each a seed ``Stat`` (mean, std, n).
``rank_table`` marks the best (rank 1) and second best (rank 2) per column, metric and
section, lower being better; ``render`` turns a Table into Markdown, LaTeX or CSV.

Footnotes: an ``Entry`` whose record lacks its metric carries the reason in ``unavailable``
(rendered ``—``, never another metric in its place); a ``Row`` carries its runs' ``Caveat``s
(``record.notes["caveats"]``) and the footnote ``marks`` the table builder gave them.

Leads: every best (rank 1) is in exactly one of three states (``Entry.lead``): ``SIGNIFICANT``
(its test rejects after the table's Holm adjustment, with the lead's sign and an interval below
zero), ``NOT_SIGNIFICANT`` (tested, not significant) or ``UNTESTED`` (no test: no per-sample
files, a tie, seed counts that allow no test …, with the reason in ``Entry.untested``). The
renderers mark the last two; an unmarked best therefore always means a significant lead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lengthbench.reporting.statistics import LeadTest

__all__ = ["Stat", "SeedRun", "Entry", "Caveat", "Column", "Row", "Table", "rank_table", "rank_cells",
           "SIGNIFICANT", "NOT_SIGNIFICANT", "UNTESTED"]

SIGNIFICANT = "significant"
NOT_SIGNIFICANT = "not significant"
UNTESTED = "untested"


@dataclass(frozen=True)
class Stat:
    """A metric over seeds: ``mean``, sample ``std`` (ddof 1; NaN with one seed) and ``n`` seeds."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> Optional["Stat"]:
        """The statistic of ``values``, or None when there are none. A non-finite value is a
        ``ValueError`` (never dropped: the cell would average fewer seeds than it says)."""
        values = [float(v) for v in values]
        if not values:
            return None
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"Stat.of: non-finite value among {values}")
        std = float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")
        return cls(mean=float(np.mean(values)), std=std, n=len(values))


@dataclass(frozen=True)
class SeedRun:
    """One seed's run behind an entry: its folder (for the per-sample file), its record's value
    and sample ``count`` (None when the record has none) — what the per-sample file must match."""

    seed: int
    run_dir: Optional[Path]
    value: float
    count: Optional[float] = None


@dataclass
class Entry:
    """One number of a cell.

    Attributes:
        metric: the metric key (``minADE_6`` …).
        stat: its seed statistic, None when the row has no value there.
        rank: 1 best, 2 second best, 0 not ranked.
        test: for a rank-1 entry whose lead was tested on per-sample data, the test (its
            ``p_adjusted`` Holm-adjusted within the table).
        untested: for a rank-1 entry without a test, why (a footnote reason).
        runs: the seeds behind ``stat`` (``SeedRun``: folder, record value, count).
        n_runs: seeds of the row's group here; a ``stat.n`` below it is shown as "2 of 3 seeds".
        published: a number from the paper (``leaderboards/reference``), not one of our runs.
        unavailable: why there is no value although the row has runs here (e.g. the record
            predates the metric); empty otherwise. Rendered ``—`` with a footnote.
        lacking_seeds: the seeds whose records lack the metric (for that footnote).
    """

    metric: str
    stat: Optional[Stat] = None
    rank: int = 0
    test: Optional[LeadTest] = None
    published: bool = False
    unavailable: str = ""
    lacking_seeds: tuple[int, ...] = ()
    untested: str = ""
    runs: tuple[SeedRun, ...] = ()
    n_runs: int = 0

    @property
    def lead(self) -> str:
        """For a best (rank 1): ``SIGNIFICANT``, ``NOT_SIGNIFICANT`` or ``UNTESTED`` (no test, for
        whatever reason, including a table that never ran one); ``""`` for any other entry."""
        if self.rank != 1:
            return ""
        if self.test is None:
            return UNTESTED
        return SIGNIFICANT if self.test.significant else NOT_SIGNIFICANT

    @property
    def lead_not_significant(self) -> bool:
        return self.lead == NOT_SIGNIFICANT

    @property
    def seeds_short(self) -> bool:
        """Fewer seeds behind the value than the row's group has (the cell says "k of n seeds")."""
        return self.stat is not None and not self.published and self.n_runs > self.stat.n


@dataclass(frozen=True)
class Caveat:
    """A human-readable caveat a method recorded about one run (``record.notes["caveats"]``)."""

    dataset: str
    seed: int
    text: str


@dataclass(frozen=True)
class Column:
    """A value column: ``label`` under an optional ``group`` (a dataset or a method)."""

    label: str
    metrics: tuple[str, ...]
    group: str = ""
    dataset: str = ""
    obs_len: Optional[int] = None


@dataclass
class Row:
    """One table row.

    Attributes:
        stub: the label cells (one per ``Table.stub_headers``).
        cells: ``[column][metric]`` entries, aligned with ``Table.columns`` and each column's metrics.
        section: rows with the same section are ranked among themselves and printed together.
        method: registry name of the method (CSV), ``setting``: e.g. the training lengths.
        config_hashes: ``{dataset: config hash}`` of the runs behind the row (CSV).
        scored_on: ``{dataset: split and samples}`` its values were scored on (``results.scored_on``; CSV).
        run_dirs: ``{dataset: [run folder per seed]}`` for per-sample files.
        rankable: whether the row takes part in best/second marking.
        source: ``"ours"`` or the paper table label of a published row.
        caveats: the caveats recorded by the runs behind the row (every dataset and seed).
        marks: footnote labels (``c1`` …) of those caveats, printed after the first stub cell.
        setups: the training setups (``tables.budget.TrainingSetup``) of the row's trained runs;
            one at most for a row built by ``build_rows``.
        updates: each run's counted updates per model (``tables.budget.updates_text``), for the
            budget footnote.
        cost: the runs' training samples and time per seed (``tables.budget.cost_text``; per
            dataset, prefixed by its name, when the row spans several), for the same footnote.
    """

    stub: list[str]
    cells: list[list[Entry]]
    section: str = ""
    method: str = ""
    setting: str = ""
    config_hashes: dict[str, str] = field(default_factory=dict)
    scored_on: dict[str, str] = field(default_factory=dict)
    run_dirs: dict[str, list[Path]] = field(default_factory=dict)
    rankable: bool = True
    source: str = "ours"
    caveats: list[Caveat] = field(default_factory=list)
    marks: list[str] = field(default_factory=list)
    setups: tuple = ()
    updates: list[str] = field(default_factory=list)
    cost: str = ""


@dataclass
class Table:
    """A rendered-format-independent table (see module docstring)."""

    kind: str
    caption: str
    stub_headers: list[str]
    columns: list[Column]
    rows: list[Row] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    digits: int = 3
    ranked: bool = True

    @property
    def sections(self) -> list[str]:
        seen: list[str] = []
        for row in self.rows:
            if row.section not in seen:
                seen.append(row.section)
        return seen

    def rows_in(self, section: str) -> list[Row]:
        return [row for row in self.rows if row.section == section]


def rank_cells(entries: Sequence[Entry], digits: int) -> None:
    """Set rank 1 on the lowest displayed mean(s) and rank 2 on the next distinct one(s); a lone
    value (the others missing or unavailable) is not ranked."""
    valued = [e for e in entries if e.stat is not None and math.isfinite(e.stat.mean)]
    if len(valued) < 2:
        return
    levels = sorted({round(e.stat.mean, digits) for e in valued})
    for entry in valued:
        level = round(entry.stat.mean, digits)
        entry.rank = 1 if level == levels[0] else 2 if len(levels) > 1 and level == levels[1] else 0


def rank_table(table: Table) -> None:
    """Rank every column × metric within each section, among the rankable rows (lower is better)."""
    if not table.ranked:
        return
    for section in table.sections:
        rows = [row for row in table.rows_in(section) if row.rankable]
        if len(rows) < 2:
            continue
        for c, column in enumerate(table.columns):
            for m in range(len(column.metrics)):
                rank_cells([row.cells[c][m] for row in rows], table.digits)
