"""Results on disk for analysis: a pandas table of every run's metrics, the state of every run
folder, and the eval sets ``lengthbench eval`` stores beside a record.

- ``load_results(runs_dir, dataset, method, preset)``: one row per run × length × metric
  (``RESULT_COLUMNS``) from the complete records, optionally with the stored eval sets.
- ``list_runs(runs_dir, dataset, method)``: every run folder's ``RunStatus``: ``done`` (a complete
  record), ``partial`` (checkpoints or logs but no record: a run that was stopped; rerunning
  the same command continues it), ``running`` (no record yet, and the run's lock names a live process on this
  host) or ``invalid`` (a record that does not load). ``stages`` say which stages (models) are
  finished: a stage is done when its ``checkpoints/<stage>/final.pt`` exists; an unfinished one
  shows the epoch and step of the last row of its step log ``logs/<stage>.csv``.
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
import re
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Iterable, Mapping, Optional, Sequence

from lengthbench.core.errors import DataError, UserError
from lengthbench.core.io import atomic_write_json, atomic_write_text
from lengthbench.engine.records import ResultStore, RunRecord, runs_root

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["RESULT_COLUMNS", "EVAL_FOLDER", "load_results", "StageState", "RunStatus", "list_runs",
           "eval_set_name", "eval_document", "record_split", "save_eval_set", "load_eval_set", "stored_eval_sets",
           "merged_metrics", "write_eval_outputs", "eval_output_paths", "drop_training_state", "TRAINING_STATE_FOLDERS"]

RESULT_COLUMNS: Final = ("method", "dataset", "backbone", "preset", "seed", "config_hash", "split", "length", "metric",
                         "value", "source", "run_dir")
EVAL_FOLDER: Final = "eval"
# What a finished run no longer needs (``drop_training_state``); its record, model.pt,
# per-sample file and eval sets stay.
TRAINING_STATE_FOLDERS: Final = ("checkpoints", "logs", "tensorboard")
EVAL_KIND: Final = "lengthbench-eval-set"
EVAL_SCHEMA_VERSION: Final = 1
_RUN_ID: Final = re.compile(r"^(?P<hash>[0-9a-f]{12})-s(?P<seed>\d+)$")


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


def _preset_name(record: RunRecord) -> Optional[str]:
    preset = record.config.get("preset")
    return preset.get("name") if isinstance(preset, dict) else None


def _rows(record: RunRecord, run_dir: Path, split: str, source: str, metrics: Mapping[int, Mapping[str, float]],
          backfill: Mapping[int, Mapping[str, float]]) -> list[tuple]:
    base = (record.method, record.dataset, record.config.get("backbone"), _preset_name(record), record.seed,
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
        if preset is not None and _preset_name(record) != preset:
            continue
        run_dir = _run_dir(record, store)
        rows += _rows(record, run_dir, record_split(record), "record", record.metrics, record.backfill_metrics)
        if include_eval_sets:
            for stored in stored_eval_sets(record, run_dir):
                rows += _rows(record, run_dir, stored["split"], f"{EVAL_FOLDER}/{Path(stored['path']).name}",
                              stored["metrics"], stored["backfill_metrics"])
    frame = pd.DataFrame(rows, columns=list(RESULT_COLUMNS))
    return frame.astype({"seed": "int64", "length": "int64", "value": "float64"})


# ---------------------------------------------------------------------------------------------
# The state of every run folder


@dataclass(frozen=True)
class StageState:
    """One training stage (one model, or one phase of a method) of a run.

    ``done``: its ``final.pt`` exists, or the run's record is complete (a done run may have had
    its training state dropped: its stages are then the ones its record lists). ``epoch``/``step``:
    the last row of its step log (the epoch index, 0-based, and the optimiser step reached), None
    without one.
    """

    name: str
    done: bool
    epoch: Optional[int] = None
    step: Optional[int] = None

    def describe(self) -> str:
        if self.done:
            return f"{self.name} done"
        if self.step is None:
            return f"{self.name} started"
        return f"{self.name} at epoch {(self.epoch or 0) + 1}, step {self.step}"


@dataclass(frozen=True)
class RunStatus:
    """What one run folder ``<runs>/<dataset>/<method>/<hash>-s<seed>/`` holds.

    Attributes:
        state: ``done`` | ``partial`` | ``running`` | ``invalid`` (or a record's own non-complete status).
        preset: the record's preset name (None without a record, or for methods that train nothing).
        stages: the stages found in ``checkpoints/`` and ``logs/``, by name.
        wall_s: the record's ``timings["total_s"]`` (None without a record).
        updated: UTC time of the newest file in the folder (ISO 8601).
        lengths: the lengths the record holds; eval_sets: how many eval sets are stored beside it.
        problem: why a record is ``invalid``.
    """

    dataset: str
    method: str
    config_hash: str
    seed: int
    state: str
    path: Path
    preset: Optional[str] = None
    stages: tuple[StageState, ...] = ()
    wall_s: Optional[float] = None
    updated: Optional[str] = None
    lengths: tuple[int, ...] = ()
    eval_sets: int = 0
    problem: Optional[str] = None
    record: Optional[RunRecord] = field(default=None, compare=False, repr=False)

    @property
    def run_id(self) -> str:
        return f"{self.config_hash}-s{self.seed}"


def _last_log_row(path: Path) -> Optional[dict[str, str]]:
    """The last row of a step-log CSV, read from the file's end (logs of long runs are large)."""
    try:
        with path.open("rb") as handle:
            header = handle.readline().decode("utf-8", "replace").strip()
            handle.seek(0, os.SEEK_END)
            handle.seek(max(0, handle.tell() - 8192))
            lines = [line for line in handle.read().decode("utf-8", "replace").splitlines() if line.strip()]
    except OSError:
        return None
    if not header or not lines or lines[-1].strip() == header:
        return None
    names = next(csv.reader([header]))
    values = next(csv.reader([lines[-1]]))
    return dict(zip(names, values)) if len(values) == len(names) else None


def _as_int(text: Optional[str]) -> Optional[int]:
    try:
        return int(float(text)) if text not in (None, "") else None
    except ValueError:
        return None


def _stages(run_dir: Path, record: Optional[RunRecord] = None) -> tuple[StageState, ...]:
    """The stages found in ``checkpoints/`` and ``logs/``; with a complete ``record``, also the
    stages it lists, all done."""
    checkpoints = run_dir / "checkpoints"
    names = {p.name for p in checkpoints.iterdir() if p.is_dir()} if checkpoints.is_dir() else set()
    names |= {p.stem for p in (run_dir / "logs").glob("*.csv")}
    complete = record is not None
    if complete:
        names |= {str(stage.get("stage")) for model in (record.training or {}).get("models", {}).values()
                  for stage in model.get("stages", []) if isinstance(stage, dict) and stage.get("stage")}
    stages = []
    for name in sorted(names):
        done = complete or (checkpoints / name / "final.pt").is_file()
        row = None if done else _last_log_row(run_dir / "logs" / f"{name}.csv")
        stages.append(StageState(name, done, _as_int((row or {}).get("epoch")), _as_int((row or {}).get("step"))))
    return tuple(stages)


def _newest_write(run_dir: Path) -> Optional[str]:
    newest = 0.0
    for folder, _, files in os.walk(run_dir):
        for name in files:
            try:
                newest = max(newest, os.stat(os.path.join(folder, name)).st_mtime)
            except OSError:
                continue
    if not newest:
        return None
    return _dt.datetime.fromtimestamp(newest, _dt.timezone.utc).isoformat(timespec="seconds")


def _lock_is_held(run_dir: Path) -> bool:
    """The run's lock names a live process on this host (``engine.locks`` clears it on release)."""
    try:
        holder = json.loads((run_dir / ".lock").read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        return False
    if not isinstance(holder, dict) or holder.get("host") != socket.gethostname():
        return False
    pid = holder.get("pid")
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _status(store: ResultStore, dataset: str, method: str, config_hash: str, seed: int, run_dir: Path) -> RunStatus:
    common = dict(dataset=dataset, method=method, config_hash=config_hash, seed=seed, path=run_dir,
                  stages=_stages(run_dir), updated=_newest_write(run_dir),
                  eval_sets=len(list((run_dir / EVAL_FOLDER).glob("*.json"))))
    if not (run_dir / "record.json").is_file():
        return RunStatus(state="running" if _lock_is_held(run_dir) else "partial", **common)
    try:
        record = store.get(method, dataset, config_hash, seed)
    except DataError as error:
        return RunStatus(state="invalid", problem=error.reason, **common)
    except ValueError as error:  # a folder name that cannot be a run's (check_path_name)
        return RunStatus(state="invalid", problem=str(error), **common)
    assert record is not None  # the file exists
    state = "done" if record.status == "complete" else record.status
    if state == "done":
        common["stages"] = _stages(run_dir, record)
    wall = record.timings.get("total_s")
    return RunStatus(state=state, preset=_preset_name(record), wall_s=float(wall) if wall is not None else None,
                     lengths=tuple(sorted(record.metrics)), record=record, **common)


def drop_training_state(statuses: Iterable[RunStatus]) -> tuple[list[tuple[Path, int]], list[tuple[Path, str]]]:
    """Delete what a finished run no longer needs — its ``checkpoints/``, step ``logs/`` and
    ``tensorboard/`` — for every ``done`` run among ``statuses`` whose ``model.pt`` verifies
    against its record (so the record is still reused, evaluated and tabled, and the trained
    weights are never left without a copy). Partial and running runs are left alone: their
    checkpoints and logs are what a rerun resumes from (LaKD rebuilds its per-epoch history from
    the step log). A record keeps each model's val curve and its training summary.

    Returns ``(removed, skipped)``: (folder, bytes freed) per removed folder, and (run folder,
    why) per done run left alone because its model did not verify.

    This is what keeps a committed runs root small (``leaderboards/records``: the benchmark's
    records travel with the repository, so the next session's sweep reuses them).
    """
    removed, skipped = [], []
    for status in statuses:
        if status.state != "done" or status.record is None:
            continue
        if status.record.checkpoint:
            try:
                status.record.verified_checkpoint()
            except (DataError, UserError) as error:
                skipped.append((status.path, getattr(error, "reason", str(error))))
                continue
        for name in TRAINING_STATE_FOLDERS:
            folder = status.path / name
            if folder.is_dir():
                size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
                shutil.rmtree(folder)
                removed.append((folder, size))
    return removed, skipped


def list_runs(runs_dir: str | os.PathLike | None = None, dataset: Optional[str] = None,
              method: Optional[str] = None) -> list[RunStatus]:
    """The status of every run folder under the runs root (filtered by dataset and method), sorted
    by dataset, method, hash and seed. A record that does not load is listed as ``invalid``."""
    root = runs_root(runs_dir)
    store = ResultStore(root)
    found = []
    for run_dir in sorted(root.glob(f"{dataset or '*'}/{method or '*'}/*-s*")):
        match = _RUN_ID.match(run_dir.name)
        if not run_dir.is_dir() or match is None:
            continue
        found.append(_status(store, run_dir.parent.parent.name, run_dir.parent.name, match["hash"],
                             int(match["seed"]), run_dir))
    return found
