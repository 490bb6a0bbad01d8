"""Results on disk for analysis: a pandas table of every run's metrics and the eval sets
``lengthbench eval`` stores beside a record (the state of every run folder is
``lengthbench.run_folders``).

- ``load_results(runs_dir, dataset, method, preset)``: one row per run × length × metric
  (``RESULT_COLUMNS``) from the complete records, optionally with the stored eval sets.
- Eval sets: ``save_eval_set`` writes ``<run folder>/eval/<split>-<lengths digest>.json``
  (atomically) for each ``lengthbench eval``: the lengths, the split and the metrics per length;
  ``merged_metrics`` adds the lengths of the eval sets on a record's own split to its metrics
  (``plot --kind length`` draws those curves); ``write_eval_outputs`` is ``eval --out PATH``
  (``PATH.json``, the same document, and ``PATH.csv``, one row per length; into PATH when it is
  an existing folder).

This module reads what the engine writes (``engine.records``) and imports nothing above it;
pandas is imported only by ``load_results``. See docs/results.md.
"""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import io
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Mapping, Optional, Sequence

from lengthbench.core.errors import DataError
from lengthbench.core.io import atomic_write_json, atomic_write_text
from lengthbench.engine.records import ResultStore, RunRecord

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["RESULT_COLUMNS", "EVAL_FOLDER", "load_results", "preset_name", "eval_set_name", "eval_document",
           "record_split", "scored_on", "save_eval_set", "load_eval_set", "stored_eval_sets", "merged_metrics",
           "write_eval_outputs", "eval_output_paths"]

RESULT_COLUMNS: Final = ("method", "dataset", "backbone", "preset", "seed", "config_hash", "split", "length", "metric",
                         "value", "source", "run_dir")
EVAL_FOLDER: Final = "eval"
EVAL_KIND: Final = "lengthbench-eval-set"
EVAL_SCHEMA_VERSION: Final = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _run_dir(record: RunRecord, store: Optional[ResultStore] = None) -> Path:
    """The folder of a record: where it was read from, else where the store keeps it."""
    if record.location is not None:
        return Path(record.location).parent
    return (store or ResultStore()).run_dir(record.dataset, record.method, record.config_hash, record.seed)


# ---------------------------------------------------------------------------------------------
# Eval sets: what `lengthbench eval` computed, stored beside the record


def eval_set_name(split: str, lengths: Sequence[int]) -> str:
    """``<split>-<12 hex digits>.json``: the digest of the sorted lengths, so evaluating the same
    lengths on the same split again replaces the earlier file."""
    text = ",".join(str(int(n)) for n in sorted(set(lengths)))
    return f"{split}-{hashlib.sha256(text.encode()).hexdigest()[:12]}.json"


def eval_document(record: RunRecord, result: RunRecord, split: str) -> dict[str, Any]:
    """The eval set of ``result`` (``engine.runner.evaluate_record``'s answer for ``record``) as JSON data."""
    return {
        "kind": EVAL_KIND, "schema_version": EVAL_SCHEMA_VERSION,
        "method": record.method, "dataset": record.dataset, "config_hash": record.config_hash, "seed": record.seed,
        "checkpoint_sha256": record.checkpoint_sha256, "split": split, "lengths": sorted(result.metrics),
        "metrics": {str(n): result.metrics[n] for n in sorted(result.metrics)},
        "backfill_metrics": {str(n): result.backfill_metrics[n] for n in sorted(result.backfill_metrics)},
        "created_at": _now(),
    }


def save_eval_set(record: RunRecord, document: Mapping[str, Any]) -> Path:
    """Store an ``eval_document`` of ``record`` as ``<record's folder>/eval/<split>-<lengths digest>.json``,
    atomically (the same split and lengths again replace the file)."""
    path = _run_dir(record) / EVAL_FOLDER / eval_set_name(document["split"], document["lengths"])
    return atomic_write_json(path, dict(document), sort_keys=True)


def _metric_table(value: Any, what: str, fail) -> dict[int, dict[str, float]]:
    if not isinstance(value, dict):
        fail(f"{what} is not an object")
    table: dict[int, dict[str, float]] = {}
    for length, metrics in value.items():
        if not str(length).isdigit() or not isinstance(metrics, dict):
            fail(f"{what} key {length!r} is not an observation length with a metric table")
        for name, number in metrics.items():
            if isinstance(number, bool) or not isinstance(number, (int, float)) or not math.isfinite(number):
                fail(f"{what}[{length}][{name}] is not a finite number")
        table[int(length)] = {str(k): float(v) for k, v in metrics.items()}
    return table


def load_eval_set(path: str | os.PathLike, record: Optional[RunRecord] = None) -> dict[str, Any]:
    """A stored eval set, checked field by field (and, given ``record``, to belong to its run);
    metric tables keyed by int lengths. A ``DataError`` naming the file otherwise."""
    path = Path(path)

    def fail(reason: str):
        raise DataError(path, f"{reason}; delete it or rerun `lengthbench eval`")

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise DataError(path, f"cannot be read ({error.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        fail("not valid JSON")
    if not isinstance(data, dict) or data.get("kind") != EVAL_KIND:
        fail("not a lengthbench eval set")
    version = data.get("schema_version")
    if isinstance(version, bool) or not isinstance(version, int) or version > EVAL_SCHEMA_VERSION:
        fail(f"schema version {version!r} is not one this lengthbench reads ({EVAL_SCHEMA_VERSION})")
    for key, types in (("split", str), ("method", str), ("dataset", str), ("config_hash", str), ("seed", int),
                       ("created_at", str)):
        if not isinstance(data.get(key), types) or isinstance(data.get(key), bool):
            fail(f"field {key!r} is missing or not a {types.__name__}")
    data["metrics"] = _metric_table(data.get("metrics"), "metrics", fail)
    data["backfill_metrics"] = _metric_table(data.get("backfill_metrics", {}), "backfill_metrics", fail)
    if record is not None and (data["method"], data["dataset"], data["config_hash"], data["seed"]) != (
            record.method, record.dataset, record.config_hash, record.seed):
        fail(f"it holds an eval set of {data['dataset']}/{data['method']}/{data['config_hash']}-s{data['seed']}, "
             f"not of this run ({record.dataset}/{record.method}/{record.run_id})")
    data["path"] = path
    return data


def stored_eval_sets(record: RunRecord, run_dir: Optional[str | os.PathLike] = None,
                     split: Optional[str] = None) -> list[dict[str, Any]]:
    """The eval sets stored beside ``record`` (in ``run_dir``, default the folder it was read from;
    none for a record that has neither), oldest first; only those of ``split`` when given."""
    if run_dir is None and record.location is None:
        return []  # a record never saved or loaded has no folder
    folder = Path(run_dir) if run_dir is not None else _run_dir(record)
    sets = [load_eval_set(path, record) for path in sorted((folder / EVAL_FOLDER).glob("*.json"))]
    sets = [s for s in sets if split is None or s["split"] == split]
    return sorted(sets, key=lambda s: (s["created_at"], str(s["path"])))


def record_split(record: RunRecord) -> str:
    """The split a record's metrics were computed on (``notes["eval_split"]``, ``val`` by default)."""
    return str(record.notes.get("eval_split") or "val")


def scored_on(records) -> str:
    """The splits the records' metrics come from and how many samples each scored, e.g.
    ``test (5000 samples)``; several entries, ``+``-joined, where the records differ."""

    def one(record) -> str:
        counts = {int(m["count"]) for m in record.metrics.values() if "count" in m}
        scored = (f"{min(counts)}" + (f"–{max(counts)}" if len(counts) > 1 else "") + " samples" if counts
                  else "samples not recorded")
        return f"{record_split(record)} ({scored})"

    return " + ".join(sorted({one(r) for r in records})) or "no records"


def merged_metrics(record: RunRecord, run_dir: Optional[str | os.PathLike] = None) -> dict[int, dict[str, float]]:
    """The record's metrics plus every length of the eval sets stored beside it on the record's own
    split that the record lacks (the newest set wins a length two sets hold). The record's own
    values are kept: an eval set of the same checkpoint and split reproduces them."""
    merged: dict[int, dict[str, float]] = {}
    for stored in stored_eval_sets(record, run_dir, split=record_split(record)):
        merged.update(stored["metrics"])
    merged.update({n: dict(v) for n, v in record.metrics.items()})
    return dict(sorted(merged.items()))


def eval_output_paths(out: str | os.PathLike, document: Mapping[str, Any]) -> tuple[Path, Path]:
    """``eval --out PATH``: ``(PATH.json, PATH.csv)`` (a ``.json`` or ``.csv`` suffix on PATH is
    dropped first); when PATH is an existing folder, the eval set's own name inside it."""
    base = Path(out)
    if base.is_dir():
        base = base / Path(eval_set_name(document["split"], document["lengths"])).stem
    elif base.suffix.lower() in (".json", ".csv"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".json"), base.with_name(base.name + ".csv")


def _csv_text(document: Mapping[str, Any]) -> str:
    """One row per length: ``split, obs_len``, every metric (``count`` last), then ``backfill_<metric>``."""
    metrics, backfill = document["metrics"], document.get("backfill_metrics", {})
    names = sorted({k for v in metrics.values() for k in v if k != "count"})
    names += ["count"] if any("count" in v for v in metrics.values()) else []
    extra = sorted({k for v in backfill.values() for k in v})
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["split", "obs_len", *names, *(f"backfill_{k}" for k in extra)])
    for length in sorted(metrics, key=int):
        row = metrics[length]
        filled = backfill.get(length, {})
        writer.writerow([document["split"], int(length), *(row.get(k, "") for k in names),
                         *(filled.get(k, "") for k in extra)])
    return buffer.getvalue()


def write_eval_outputs(document: Mapping[str, Any], out: str | os.PathLike) -> tuple[Path, Path]:
    """``eval --out PATH``: the eval set as ``PATH.json`` and its per-length table as ``PATH.csv``, atomically."""
    json_path, csv_path = eval_output_paths(out, document)
    plain = {k: v for k, v in document.items() if k != "path"}
    atomic_write_json(json_path, plain, sort_keys=True)
    atomic_write_text(csv_path, _csv_text(plain))
    return json_path, csv_path


# ---------------------------------------------------------------------------------------------
# A pandas table of every run's metrics


def preset_name(record: RunRecord) -> Optional[str]:
    """The record's preset name (None for methods that train nothing)."""
    preset = record.config.get("preset")
    return preset.get("name") if isinstance(preset, dict) else None


def _rows(record: RunRecord, run_dir: Path, split: str, source: str, metrics: Mapping[int, Mapping[str, float]],
          backfill: Mapping[int, Mapping[str, float]]) -> list[tuple]:
    base = (record.method, record.dataset, record.config.get("backbone"), preset_name(record), record.seed,
            record.config_hash, split)
    rows = []
    for prefix, table in (("", metrics), ("backfill_", backfill)):
        for length in sorted(table):
            for name, value in sorted(table[length].items()):
                rows.append((*base, int(length), prefix + name, float(value), source, str(run_dir)))
    return rows


def load_results(runs_dir: str | os.PathLike | None = None, dataset: Optional[str] = None,
                 method: Optional[str] = None, preset: Optional[str] = None,
                 include_eval_sets: bool = False) -> "pd.DataFrame":
    """Every complete run's metrics as a long DataFrame: one row per run × length × metric.

    Columns (``RESULT_COLUMNS``): ``method, dataset, backbone, preset`` (None for methods that
    train nothing, e.g. cv), ``seed, config_hash, split`` (the split the values were computed on),
    ``length`` (observed steps), ``metric`` (``minADE_6`` …, ``count`` = scored samples; backfill
    metrics as ``backfill_<name>``), ``value``, ``source`` (``record``, or ``eval/<file>`` for a
    stored eval set) and ``run_dir``. ``runs_dir`` defaults to ``$LENGTHBENCH_RUNS`` or ``./runs``.

    With ``include_eval_sets`` the rows of every eval set stored beside the records are added; a
    length a record holds then appears once per source (filter on ``source`` before averaging).
    """
    import pandas as pd

    store = ResultStore(runs_dir)
    rows: list[tuple] = []
    for record in store.find(method=method, dataset=dataset):
        if preset is not None and preset_name(record) != preset:
            continue
        run_dir = _run_dir(record, store)
        rows += _rows(record, run_dir, record_split(record), "record", record.metrics, record.backfill_metrics)
        if include_eval_sets:
            for stored in stored_eval_sets(record, run_dir):
                rows += _rows(record, run_dir, stored["split"], f"{EVAL_FOLDER}/{Path(stored['path']).name}",
                              stored["metrics"], stored["backfill_metrics"])
    frame = pd.DataFrame(rows, columns=list(RESULT_COLUMNS))
    return frame.astype({"seed": "int64", "length": "int64", "value": "float64"})
