"""The footnotes every table built from run records carries (``add_footnotes``).

- Each minADE column's convention: official (the ADE of the lowest-FDE mode) or ``_indep`` (the
  TaPD paper's minimum over the modes).
- ``—`` for a value a record lacks (written before lengthbench reported that metric), never
  replaced by another metric; the note names the rows and seeds.
- The caveats methods record in ``record.notes["caveats"]`` (a list of strings), marked ``[c1]`` …
  after the row's name and printed once per distinct text, naming the row, method, dataset and seeds.
"""

from __future__ import annotations

from typing import Iterable, Optional

from lengthbench.core.metrics import INDEPENDENT, OFFICIAL, ade_convention, paper_key
from lengthbench.reporting.methods import method_display_name
from lengthbench.reporting.tables.model import Row, Table
from lengthbench.reporting.tables.render import UNAVAILABLE

__all__ = ["add_footnotes", "row_name"]


def _convention_note(metric: str) -> Optional[str]:
    convention, k = ade_convention(metric), metric.split("_")[1]
    if convention == OFFICIAL:
        return (f"{metric}: official Argoverse convention, the ADE of the mode with the lowest FDE; the TaPD paper's "
                f"numbers (leaderboards/reference) take the minimum ADE over the modes instead ({paper_key(metric)}, "
                f"`--metric {paper_key(metric)}`), so they are not comparable with this column")
    if convention == INDEPENDENT:
        return (f"{metric}: the TaPD paper's convention, the minimum over the {k} modes of each mode's ADE, taken "
                f"independently of the FDE (the paper's minADE_{k}); never above the official minADE_{k} (the ADE "
                "of the lowest-FDE mode)")
    return None


def row_name(row: Row) -> str:
    """``DeMo_LaKD (lakd)``; rows whose stub is only check marks: ``TaPD (tapd, PS+PKD+TBM)``."""
    label = " ".join(s for s in row.stub if s)
    if not any(ch.isalnum() for ch in label):
        label = method_display_name(row.method)
        return f"{label} ({row.method}, {row.setting})" if row.setting else f"{label} ({row.method})"
    return f"{label} ({row.method})" if row.method else label


def _seeds_text(pairs: Iterable[tuple[str, int]]) -> str:
    """``sim-av2 seeds 0, 1; sim-av1 seed 0`` from (dataset, seed) pairs."""
    by_dataset: dict[str, list[int]] = {}
    for dataset, seed in pairs:
        by_dataset.setdefault(dataset, [])
        if seed not in by_dataset[dataset]:
            by_dataset[dataset].append(seed)
    return "; ".join(f"{d} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))}"
                     for d, seeds in by_dataset.items())


def add_footnotes(table: Table) -> Table:
    """Append the footnotes (see module docstring): which convention each minADE column uses, why
    a ``—`` cell has no value, which rows are scored on other scenes than the rest, and the caveats
    of the runs behind each row (``[cN]`` marks on the rows, one note per distinct caveat text)."""
    shown = list(dict.fromkeys(m for c in table.columns for m in c.metrics))
    table.notes += [note for note in map(_convention_note, shown) if note]
    lacking: dict[str, dict[str, list[tuple[str, int]]]] = {}
    for row in table.rows:
        for column, entries in zip(table.columns, row.cells, strict=True):
            for entry in entries:
                if entry.stat is None and entry.unavailable:
                    runs = lacking.setdefault(entry.metric, {}).setdefault(row_name(row), [])
                    runs += [(column.dataset, seed) for seed in entry.lacking_seeds]
    for metric, rows in lacking.items():
        what = " (the paper-convention minADE)" if ade_convention(metric) == INDEPENDENT else ""
        runs = "; ".join(f"{name}, {_seeds_text(pairs)}" for name, pairs in rows.items())
        table.notes.append(f"{UNAVAILABLE} {metric} unavailable: the record predates {metric}{what}; rerun eval to "
                           f"fill it (no other metric is shown in its place). Records without it: {runs}")
    scored: dict[str, dict[str, str]] = {}  # dataset -> row -> the split and samples its values come from
    for row in table.rows:
        for dataset, text in row.scored_on.items():
            scored.setdefault(dataset, {})[row_name(row)] = text
    for dataset, by_row in scored.items():
        if len(set(by_row.values())) > 1:
            table.notes.append(f"{dataset}: the rows are scored on different scenes ("
                               + "; ".join(f"{name} {text}" for name, text in by_row.items())
                               + "), so their means are not over the same scenes (a lead's test uses the scenes "
                               "both rows have)")
    texts: dict[str, dict[str, list[tuple[str, int]]]] = {}
    for row in table.rows:
        for caveat in row.caveats:
            texts.setdefault(caveat.text, {}).setdefault(row_name(row), []).append((caveat.dataset, caveat.seed))
    marks = {text: f"c{n}" for n, text in enumerate(texts, start=1)}
    for row in table.rows:
        row.marks = list(dict.fromkeys(marks[c.text] for c in row.caveats))
    for text, rows in texts.items():
        runs = " and ".join(f"{name}, {_seeds_text(pairs)}" for name, pairs in rows.items())
        table.notes.append(f"[{marks[text]}] caveat recorded by {runs}: {text}")
    return table
