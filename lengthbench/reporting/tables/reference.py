"""Published reference numbers: the TaPD paper's tables as long-format CSV (``leaderboards/reference``).

These are facts from the paper, never outputs of lengthbench. Columns (``REFERENCE_COLUMNS``):

- ``source``: the paper table label (``tab:av2_av1_compare`` …); ``table``: our table kind
  (``compare``, ``fixed-length``, ``ablation``, ``combination``, ``plugplay``, ``backfill``,
  ``efficiency``).
- ``method``: the row name as printed (``DeMo_LaKD``, ``QCNet``); ``method_key`` / ``backbone``:
  the lengthbench registry names where lengthbench has that method (else empty).
- ``dataset``: ``av2`` or ``av1`` (the validation split); ``obs_len``: observed steps;
  ``setting``: the ablation switches (``PS+PKD``) or training lengths (``30/40/50``).
- ``metric``, ``value``; ``mark``: ``bold`` / ``underline`` as printed in the paper.

Cells the paper leaves as "-" (not reported) have no row. ``tests/test_reference.py`` checks every
value against the paper's LaTeX source.

Metric names are the paper's, in the paper's convention: its ``minADE_K`` is the minimum over the
K modes of each mode's ADE (the paper's eq. for minADE_K; the DeMo/Forecast-MAE torchmetrics), which
lengthbench reports as ``minADE_K_indep``; lengthbench's own ``minADE_K`` is the official Argoverse
one (the ADE of the lowest-FDE mode), a number the paper does not publish. ``minFDE_K`` and ``MR_K``
mean the same in both. ``reference_metric`` maps our key to the reference name of the same quantity.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Optional

from lengthbench.core.errors import DataError, UserError
from lengthbench.core.metrics import INDEPENDENT, OFFICIAL, ade_convention

__all__ = ["REFERENCE_COLUMNS", "ReferenceRow", "reference_dir", "load_reference", "reference_metric"]

REFERENCE_COLUMNS: Final = ("source", "table", "method", "method_key", "backbone", "dataset", "obs_len",
                            "setting", "metric", "value", "mark")


@dataclass(frozen=True)
class ReferenceRow:
    """One published number (fields as ``REFERENCE_COLUMNS``)."""

    source: str
    table: str
    method: str
    method_key: str
    backbone: str
    dataset: str
    obs_len: Optional[int]
    setting: str
    metric: str
    value: float
    mark: str


def reference_metric(key: str) -> Optional[str]:
    """The reference CSVs' metric name for the quantity our ``key`` measures, None if the paper
    publishes no such number: ``minADE_6_indep`` → ``minADE_6``; our official ``minADE_6`` → None;
    ``minFDE_6``, ``MR_6``, ``minADE_1`` … unchanged."""
    convention = ade_convention(key)
    if convention == INDEPENDENT:
        return key.removesuffix("_indep")
    return None if convention == OFFICIAL else key


def reference_dir() -> Path:
    """``leaderboards/reference`` of this checkout (the CSVs ship with the repository, not the wheel)."""
    return Path(__file__).resolve().parents[3] / "leaderboards" / "reference"


def _parse(row: dict[str, str], path: Path, line: int) -> ReferenceRow:
    try:
        value = float(row["value"])
        obs_len = int(row["obs_len"]) if row["obs_len"] else None
    except ValueError:
        raise DataError(path, f"line {line}: value {row['value']!r} / obs_len {row['obs_len']!r} "
                              "is not a number") from None
    return ReferenceRow(**{**row, "value": value, "obs_len": obs_len})


def load_reference(folder: str | Path | None = None, table: Optional[str] = None) -> list[ReferenceRow]:
    """Every reference row (of one ``table`` kind when given) from the CSVs in ``folder``."""
    folder = Path(folder) if folder else reference_dir()
    paths = sorted(folder.glob("*.csv"))
    if not paths:
        raise UserError(f"{folder}: no reference CSVs; run from a lengthbench checkout (leaderboards/reference)")
    rows = []
    for path in paths:
        with path.open(newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            if tuple(reader.fieldnames or ()) != REFERENCE_COLUMNS:
                raise DataError(path, f"columns {reader.fieldnames} differ from {list(REFERENCE_COLUMNS)}")
            rows += [_parse(row, path, n + 2) for n, row in enumerate(reader)]
    return [row for row in rows if table is None or row.table == table]
