"""The state of every run folder under a runs root, and what a finished run no longer needs.

- ``list_runs(runs_dir, dataset, method)``: every run folder's ``RunStatus``: ``done`` (a complete
  record), ``partial`` (checkpoints or logs but no record: a run that was stopped; rerunning
  the same command continues it), ``running`` (no record yet, and the run's lock names a live
  process on this host) or ``invalid`` (a record that does not load). ``stages`` say which stages
  (models) are finished: a stage is done when its ``checkpoints/<stage>/final.pt`` exists or the
  record is complete; an unfinished one shows the epoch and step of the last row of its step log
  ``logs/<stage>.csv``.
- ``drop_training_state(statuses)``: ``lengthbench runs --drop-training-state``, the checkpoints and
  step logs of done runs deleted once their ``model.pt`` verifies (docs/results.md).

Reads what the engine writes (``engine.records``, ``engine.locks``); see docs/results.md.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import os
import re
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Iterable, Optional

from lengthbench.core.errors import DataError
from lengthbench.engine.records import ResultStore, RunRecord, runs_root
from lengthbench.results import EVAL_FOLDER, preset_name

__all__ = ["StageState", "RunStatus", "list_runs", "drop_training_state", "drop_partial_logs", "TRAINING_STATE_FOLDERS"]

_RUN_ID: Final = re.compile(r"^(?P<hash>[0-9a-f]{12})-s(?P<seed>\d+)$")
# What a finished run no longer needs (``drop_training_state``); its record, model.pt,
# per-sample file and eval sets stay.
TRAINING_STATE_FOLDERS: Final = ("checkpoints", "logs", "tensorboard")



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
        wall_s: the record's ``timings["total_s"]``: the wall time of the process that wrote it (None
            without a record); a run resumed by later processes took longer, see ``train_s``.
        train_s: training seconds of every model the record lists, summed over all the processes
            that trained them (the record's ``training["models"][name]["seconds"]``; None if it lists none).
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
    train_s: Optional[float] = None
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


def _stages(run_dir: Path, complete: Optional[RunRecord] = None) -> tuple[StageState, ...]:
    """The stages found in ``checkpoints/`` and ``logs/``; given the run's ``complete`` record, also
    the stages it lists, all done."""
    checkpoints = run_dir / "checkpoints"
    names = {p.name for p in checkpoints.iterdir() if p.is_dir()} if checkpoints.is_dir() else set()
    names |= {p.stem for p in (run_dir / "logs").glob("*.csv")}
    if complete is not None:
        names |= {str(stage.get("stage")) for model in (complete.training or {}).get("models", {}).values()
                  for stage in model.get("stages", []) if isinstance(stage, dict) and stage.get("stage")}
    stages = []
    for name in sorted(names):
        done = complete is not None or (checkpoints / name / "final.pt").is_file()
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


def _training_seconds(record: RunRecord) -> Optional[float]:
    """Wall time of the record's models, summed (a model taken from an Ori record counts with the
    time of that run: ``StageProgress.adopted_from``)."""
    models = (record.training or {}).get("models") or {}
    seconds = [float(m["seconds"]) for m in models.values() if m.get("seconds") is not None]
    return sum(seconds) if seconds else None


def _status(store: ResultStore, dataset: str, method: str, config_hash: str, seed: int, run_dir: Path) -> RunStatus:
    common = dict(dataset=dataset, method=method, config_hash=config_hash, seed=seed, path=run_dir,
                  updated=_newest_write(run_dir), eval_sets=len(list((run_dir / EVAL_FOLDER).glob("*.json"))))
    if not (run_dir / "record.json").is_file():
        return RunStatus(state="running" if _lock_is_held(run_dir) else "partial", stages=_stages(run_dir), **common)
    try:
        record = store.get(method, dataset, config_hash, seed)
    except DataError as error:
        return RunStatus(state="invalid", problem=error.reason, stages=_stages(run_dir), **common)
    except ValueError as error:  # a folder name that cannot be a run's (check_path_name)
        return RunStatus(state="invalid", problem=str(error), stages=_stages(run_dir), **common)
    assert record is not None  # the file exists
    state = "done" if record.status == "complete" else record.status
    wall = record.timings.get("total_s")
    return RunStatus(state=state, preset=preset_name(record), wall_s=float(wall) if wall is not None else None,
                     train_s=_training_seconds(record),
                     lengths=tuple(sorted(record.metrics)), record=record,
                     stages=_stages(run_dir, record if state == "done" else None), **common)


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
            except DataError as error:
                skipped.append((status.path, error.reason))
                continue
        removed += _remove_folders(status.path, TRAINING_STATE_FOLDERS)
    return removed, skipped


def _remove_folders(run_dir: Path, names: Iterable[str]) -> list[tuple[Path, int]]:
    """Delete the folders ``names`` of ``run_dir`` that exist: (folder, bytes freed) each."""
    removed = []
    for name in names:
        folder = run_dir / name
        if folder.is_dir():
            size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
            shutil.rmtree(folder)
            removed.append((folder, size))
    return removed


def drop_partial_logs(statuses: Iterable[RunStatus]) -> list[tuple[Path, int]]:
    """Delete the step ``logs/`` and ``tensorboard/`` of every ``partial`` run (not ``running``) whose
    method does not read its step log to resume (``Method.resumes_from_step_log``; LaKD does, an
    unregistered method is kept): a rerun continues from ``checkpoints/`` alone, which holds the
    stage's progress and val curve, and the step log restarts at the checkpoint's step. Before a
    commit of a multi-session sweep this keeps each session from adding a longer copy of every
    unfinished run's log (about 220 bytes a step) to the repository's history. Returns (folder,
    bytes freed) per removed folder."""
    from lengthbench.core.registry import METHODS

    removed = []
    for status in statuses:
        if status.state != "partial" or status.method not in METHODS.names():
            continue
        if not METHODS.get(status.method).resumes_from_step_log:
            removed += _remove_folders(status.path, ("logs", "tensorboard"))
    return removed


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
