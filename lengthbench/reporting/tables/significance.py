"""Is a column's best really ahead? ``attach_tests`` tests each best's lead over the second best on
the runs' per-sample files (``lengthbench.reporting.statistics``), Holm-adjusts the p values over
every test the table makes, and writes the footnotes that say what the marks mean.

Every best (rank 1) ends in one of three states (``Entry.lead``), each unambiguous in the output:

- significant — no mark: Holm-adjusted p < alpha, ``best − second < 0`` and its interval below 0;
- not significant — ``†``;
- untested — ``°``, with the reason in a footnote and in the CSV (no per-sample files, a tie for
  best, one seed against several, per-sample values that are not the record's …).

With ≥ 2 seeds of each method the seeds are the unit (Welch on per-seed means); with one seed of
each the test is over scenarios and the footnote says it is about those two trained models only.
Before a per-sample file is used it must match the record it sits beside (its mean and its
sample count), so a file from one process of a multi-process run or a stale one is not tested.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final, Optional, Union

from lengthbench.reporting.statistics import (
    DEFAULT_ALPHA,
    PAIRED_T,
    WELCH,
    LeadTest,
    PerSample,
    Untested,
    compare_runs,
    load_per_sample,
    per_sample_key,
    record_mismatch,
    with_holm,
)
from lengthbench.reporting.tables.footnotes import row_name
from lengthbench.reporting.tables.model import Entry, Table

__all__ = ["attach_tests", "NO_PER_SAMPLE", "TIED"]

NO_PER_SAMPLE: Final = "no per-sample file beside a run's record"
TIED: Final = "several rows tie for best at the printed precision"
_MAX_LISTED: Final = 4


def _worst(results: list[LeadTest]) -> LeadTest:
    """Of the tests against tied seconds, the least favourable (the lead must beat them all)."""
    return max(results, key=lambda t: (not (t.estimate < 0 and t.ci_high < 0), t.p_value))


def attach_tests(table: Table, backfill: bool = False, alpha: float = DEFAULT_ALPHA,
                 level: Optional[float] = None) -> None:
    """Test every best's lead (rank 1) over the second best(s) where per-sample files allow,
    Holm-adjust within the table, set ``Entry.test`` / ``Entry.untested``, and add the footnotes.
    ``level`` (the intervals' confidence) defaults to 1 − ``alpha``, so that "the interval lies below
    0" and "adjusted p < α" are one criterion."""
    level = 1.0 - alpha if level is None else level
    cache: dict[Path, Optional[PerSample]] = {}

    def per_sample(entry: Entry, key: str) -> Union[list[PerSample], str]:
        """Every seed's per-sample values behind ``entry``, or why they cannot be used."""
        loaded = []
        for run in entry.runs:
            if run.run_dir is None:
                return NO_PER_SAMPLE
            if run.run_dir not in cache:
                cache[run.run_dir] = load_per_sample(run.run_dir)
            values = cache[run.run_dir]
            if values is None:
                return NO_PER_SAMPLE
            mismatch = record_mismatch(values, key, run.value, run.count)
            if mismatch:
                return mismatch
            loaded.append(values)
        return loaded if loaded else NO_PER_SAMPLE

    tested: list[tuple[Entry, LeadTest]] = []
    where: dict[int, str] = {}
    for section in table.sections:
        rows = [row for row in table.rows_in(section) if row.rankable]
        for c, column in enumerate(table.columns):
            for m, metric in enumerate(column.metrics):
                entries = [(row, row.cells[c][m]) for row in rows]
                best = [(row, e) for row, e in entries if e.rank == 1]
                second = [e for _, e in entries if e.rank == 2]
                if not best:
                    continue
                if len(best) > 1 or not second:
                    for _, entry in best:
                        entry.untested = TIED
                    continue
                (row, entry), = best
                if column.obs_len is None:
                    entry.untested = "the column has no observation length"
                    continue
                key = per_sample_key(column.obs_len, metric, backfill=backfill)
                mine = per_sample(entry, key)
                if isinstance(mine, str):
                    entry.untested = mine
                    continue
                results: list[LeadTest] = []
                for other in second:
                    theirs = per_sample(other, key)
                    result = Untested(theirs) if isinstance(theirs, str) else compare_runs(mine, theirs, key, alpha,
                                                                                           level)
                    if isinstance(result, Untested):
                        entry.untested = result.reason
                        break
                    results.append(result)
                else:
                    tested.append((entry, _worst(results)))
                    group = f"{column.group} " if column.group else ""
                    which = f" {metric}" if len(column.metrics) > 1 else ""
                    where[id(entry)] = f"{row_name(row)} at {group}{column.label}{which}"
    for (entry, _), test in zip(tested, with_holm([t for _, t in tested]), strict=True):
        entry.test = test
    table.notes += _notes([e for e, _ in tested], _untested(table), where, alpha, level)


def _untested(table: Table) -> list[Entry]:
    return [e for row in table.rows if row.rankable for cell in row.cells for e in cell if e.lead == "untested"]


def _percent(level: float) -> str:
    return f"{100 * level:g} %"


def _notes(tested: list[Entry], untested: list[Entry], where: dict[int, str], alpha: float,
           level: float) -> list[str]:
    notes = []
    if tested:
        failing = sum(not e.test.significant for e in tested)
        notes.append(f"Each best's lead over the second best is tested on the mean difference best − second "
                     f"(two-sided, α = {alpha:g}, Holm-adjusted over the {len(tested)} test"
                     f"{'s' if len(tested) > 1 else ''} of this table; p_adjusted in the CSV). A best without a mark "
                     f"leads significantly: adjusted p < {alpha:g}, the difference is negative and its "
                     f"{_percent(level)} confidence interval lies below 0. † the lead is not significant "
                     f"({failing} of {len(tested)} tested)")
        welch = sum(e.test.test == WELCH for e in tested)
        paired = sum(e.test.test == PAIRED_T for e in tested)
        if welch:
            notes.append(f"With ≥ 2 seeds of each method ({welch} test{'s' if welch > 1 else ''}) the unit is the "
                         "seed: Welch's t-test on the per-seed means (each over the common scenarios), so the "
                         "seed-to-seed variation of training is part of the test")
        if paired:
            notes.append(f"With one seed of each method ({paired} test{'s' if paired > 1 else ''}) the test is a "
                         "paired t-test over scenarios and is about those two trained models only: it says how they "
                         "differ on these scenarios, not whether the methods differ, since it cannot see how much "
                         "training another seed would change either of them")
        differ = [e for e in tested if e.test.scenarios_differ]
        if differ:
            listed = "; ".join(f"{where[id(e)]}: {e.test.n_scenarios} common of "
                               f"{min(e.test.scenario_counts)}–{max(e.test.scenario_counts)}"
                               for e in differ[:_MAX_LISTED])
            more = f"; and {len(differ) - _MAX_LISTED} more" if len(differ) > _MAX_LISTED else ""
            leads = f"{len(differ)} tested lead{'s' if len(differ) > 1 else ''}"
            notes.append(f"The runs' scenario sets differ for {leads} "
                         f"({listed}{more}): those tests use the scenarios common to all the runs (sorted "
                         "intersection), so their estimate can differ from the difference of the shown means")
    if untested:
        reasons: dict[str, int] = {}
        for entry in untested:
            reason = entry.untested or "no test was run for this table"
            reasons[reason] = reasons.get(reason, 0) + 1
        items = list(reasons.items())
        listed = "; ".join(f"{reason} ({count})" for reason, count in items[:_MAX_LISTED])
        more = f"; {len(items) - _MAX_LISTED} other reasons, in the CSV notes" if len(items) > _MAX_LISTED else ""
        bests = f"{len(untested)} best{'s' if len(untested) > 1 else ''}"
        notes.append(f"° the lead is untested ({bests}): {listed}{more}. "
                     "Bold there marks the lowest mean only")
    return notes
