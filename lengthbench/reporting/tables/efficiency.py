"""The ``efficiency`` table and the records it reads: parameters, FLOPs and latency per method and length.

Written by ``lengthbench efficiency`` (``lengthbench.reporting.efficiency``) to
``<runs>/<dataset>/efficiency/*.json``. A file is either the probe's record, an object
``{"schema": "lengthbench.reporting.efficiency/1", "created": ISO time, "settings", "environment",
"scenes", "rows": [...]}``, or a bare JSON list of rows (hand-written or older files). The
fields read here, per row::

    {"method": "tapd", "obs_len": 10, "params": 6831000, "flops": 1.213e9,
     "latency_ms_median": 88.6, "latency_ms_p90": 91.0, "device": "cuda"}

``params``: parameters on the inference path; ``flops``: floating-point operations of one
forward pass (the batch size the probe used; FLOPs, not MACs); latencies in milliseconds.
``latency_ms_p90``, ``device``, ``params_effective`` and ``batch_size`` are optional; the probe
writes many more fields (see ``lengthbench.reporting.efficiency.probe``), which the table does not need.
When several files hold the same (method, obs_len, device), the newest wins: files are read in
the order of their ``created`` time (bare lists, which have none, first), then by name.

The table (``build_efficiency``): one row per length, per dataset and method (and device, when a
dataset's records were probed on several) the columns Params (M), FLOPs (G), Lat. (ms) and Lat.
p90 (ms); methods in their registry order, under their labels.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Final, Optional, Sequence

from lengthbench.core.errors import DataError
from lengthbench.engine.records import ResultStore
from lengthbench.reporting.methods import method_display_name, method_sort_key
from lengthbench.reporting.tables.groups import NoRecords
from lengthbench.reporting.tables.model import Column, Entry, Row, Stat, Table

__all__ = ["EfficiencyRow", "efficiency_dir", "load_efficiency", "build_efficiency"]

_REQUIRED: Final = ("method", "obs_len", "params", "flops", "latency_ms_median")


@dataclass(frozen=True)
class EfficiencyRow:
    """One row of an efficiency record as the table reads it (the probe writes ``efficiency.probe.EfficiencyRow``)."""

    method: str
    obs_len: int
    params: float
    flops: float
    latency_ms_median: float
    latency_ms_p90: Optional[float] = None
    device: str = ""
    params_effective: Optional[float] = None
    batch_size: Optional[int] = None
    trained: bool = False  # records without the field came from untrained weights


def efficiency_dir(runs_root: str | Path, dataset: str) -> Path:
    return Path(runs_root) / dataset / "efficiency"


def _number(row: dict, key: str, path: Path, index: int) -> Optional[float]:
    value = row.get(key)
    if value is None and key not in _REQUIRED:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataError(path, f"row {index}: {key!r} is {value!r}, not a number; rerun `lengthbench efficiency`")
    return float(value)


def _parse_row(row: Any, path: Path, index: int) -> EfficiencyRow:
    if not isinstance(row, dict):
        raise DataError(path, f"row {index} is not an object; rerun `lengthbench efficiency`")
    missing = [key for key in _REQUIRED if key not in row]
    if missing:
        raise DataError(path, f"row {index} lacks {missing}; rerun `lengthbench efficiency`")
    if not isinstance(row["method"], str) or isinstance(row["obs_len"], bool) or not isinstance(row["obs_len"], int):
        raise DataError(path, f"row {index}: method must be a string and obs_len an integer")
    batch = row.get("batch_size")
    return EfficiencyRow(method=row["method"], obs_len=row["obs_len"],
                         **{key: _number(row, key, path, index)
                            for key in ("params", "flops", "latency_ms_median", "latency_ms_p90", "params_effective")},
                         device=str(row.get("device", "")),
                         batch_size=batch if isinstance(batch, int) and not isinstance(batch, bool) else None,
                         trained=row.get("trained") is True)


def _read_file(path: Path) -> tuple[str, list[EfficiencyRow]]:
    """(created time or "", rows) of one file."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise DataError(path, f"not valid JSON ({error.msg} at line {error.lineno}); delete it and rerun "
                              "`lengthbench efficiency`") from None
    except OSError as error:
        raise DataError(path, f"cannot be read ({error.strerror})") from None
    rows = data.get("rows") if isinstance(data, dict) else data
    if not isinstance(rows, list):
        raise DataError(path, "holds neither a list of rows nor {\"rows\": [...]}")
    created = data.get("created") if isinstance(data, dict) else None
    return (created if isinstance(created, str) else ""), [_parse_row(row, path, n) for n, row in enumerate(rows)]


def load_efficiency(runs_root: str | Path, dataset: str) -> list[EfficiencyRow]:
    """All efficiency rows of a dataset (empty when none were written), one per (method, obs_len, device)."""
    latest: dict[tuple[str, int, str], EfficiencyRow] = {}
    files = [(path, *_read_file(path)) for path in sorted(efficiency_dir(runs_root, dataset).glob("*.json"))]
    for _, _, rows in sorted(files, key=lambda item: (item[1], item[0].name)):
        for row in rows:
            latest[(row.method, row.obs_len, row.device)] = row
    return sorted(latest.values(), key=lambda r: (r.method, r.device, r.obs_len))


_FIELDS: Final[tuple[tuple[str, str, Callable[[EfficiencyRow], Optional[float]]], ...]] = (
    ("Params (M)", "params_M", lambda r: r.params / 1e6), ("FLOPs (G)", "flops_G", lambda r: r.flops / 1e9),
    ("Lat. (ms)", "latency_ms_median", lambda r: r.latency_ms_median),
    ("Lat. p90 (ms)", "latency_ms_p90", lambda r: r.latency_ms_p90))


def build_efficiency(store: ResultStore, datasets: Sequence[str]) -> Table:
    """Params (M), FLOPs (G) and latency (ms) per method × length from the efficiency records."""
    rows_by_dataset = {d: load_efficiency(store.root, d) for d in datasets}
    rows_by_dataset = {d: rows for d, rows in rows_by_dataset.items() if rows}
    if not rows_by_dataset:
        where = ", ".join(str(efficiency_dir(store.root, d)) for d in datasets) or f"{store.root}/<dataset>/efficiency"
        raise NoRecords(f"efficiency: no efficiency records (JSON) in {where}",
                        "lengthbench efficiency --methods it,tapd", dataset="sim-av2", presets=False)
    columns: list[Column] = []
    sources: list[tuple[dict[int, EfficiencyRow], Callable[[EfficiencyRow], Optional[float]]]] = []
    for dataset, rows in rows_by_dataset.items():
        several_devices = len({r.device for r in rows}) > 1
        for method, device in sorted({(r.method, r.device) for r in rows}, key=lambda k: (method_sort_key(k[0]), k[1])):
            group = method_display_name(method) + (f" ({device})" if several_devices else "")
            group = f"{dataset}: {group}" if len(rows_by_dataset) > 1 else group
            by_length = {r.obs_len: r for r in rows if (r.method, r.device) == (method, device)}
            for label, metric, value_of in _FIELDS:
                columns.append(Column(label=label, metrics=(metric,), group=group, dataset=dataset))
                sources.append((by_length, value_of))
    lengths = sorted({r.obs_len for rows in rows_by_dataset.values() for r in rows})
    table_rows = []
    for length in lengths:
        cells = []
        for column, (by_length, value_of) in zip(columns, sources, strict=True):
            value = value_of(by_length[length]) if length in by_length else None
            cells.append([Entry(column.metrics[0], Stat(value, float("nan"), 1) if value is not None else None)])
        table_rows.append(Row(stub=[f"{length}Ts"], cells=cells, setting=str(length)))
    devices = sorted({r.device or "unknown" for rows in rows_by_dataset.values() for r in rows})
    all_rows = [r for rows in rows_by_dataset.values() for r in rows]
    weights = ("untrained weights" if not any(r.trained for r in all_rows)
               else "trained weights" if all(r.trained for r in all_rows) else "some weights untrained (see records)")
    return Table("efficiency", "Parameters (M), FLOPs (G) and latency (ms, median and 90th percentile) by input "
                 f"length ({weights})", ["Len"], columns, table_rows, notes=[f"device: {', '.join(devices)}"],
                 ranked=False)
