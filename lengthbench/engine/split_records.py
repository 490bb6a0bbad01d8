"""Records scored on another split: every complete record of a runs root evaluated on ``split``
(the built-in data's held-out ``test``) and written as a record of a second runs root, so that
``tables``, ``claims`` and ``plot`` read them unchanged (``lengthbench eval --runs-dir SRC --split
test --into DST``).

Why: a run's own record is scored on val, and val is what the benchmark's preset was chosen on
(Ori's val error decided the learning rate and the budget, docs/benchmark.md); the test split was
looked at by nothing, so the numbers to report come from it. Nothing is retrained.

A derived record is its source with the metrics, backfill metrics and per-sample values of
``split``: same method, dataset, config hash, seed and training summary; ``checkpoint`` none (the
weights stay with the source; ``notes["evaluated_from"]`` names the source record and its
checkpoint's SHA-256) and ``notes["eval_split"]`` the split (``test``: all its scenes, whatever
the run's preset, so every derived record of a root is scored on the same scenes; ``test-N`` for
its first N with ``size``); ``git_revision`` is the code that evaluated it. A source whose
derived record already holds the same split, checkpoint and lengths is skipped, so rerunning over
a growing sweep scores only its new runs; a record that cannot be scored (an older model that no
longer rebuilds, a missing checkpoint) is reported and skipped, and ``PartialEvaluation`` is raised
after the others are written.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Optional, Sequence

from lengthbench.core.errors import DataError, UserError
from lengthbench.core.progress import say
from lengthbench.engine.records import ResultStore, RunRecord, loaded_revision

__all__ = ["evaluate_split_into", "is_current", "PartialEvaluation"]


class PartialEvaluation(UserError):
    """Some records could not be scored (each was logged and skipped; the others were written)."""


def is_current(derived: Optional[RunRecord], source: RunRecord, split: str, lengths: Sequence[int]) -> bool:
    """Whether ``derived`` already is ``source`` scored on ``split`` (a label: ``test``, the whole
    split, or ``test-N``, its first N scenes) at every length of ``lengths``."""
    if derived is None:
        return False
    origin = derived.notes.get("evaluated_from") or {}
    return (derived.notes.get("eval_split") == split and origin.get("checkpoint_sha256") == source.checkpoint_sha256
            and set(lengths) <= set(derived.metrics))


def evaluate_split_into(source_root: str | os.PathLike, target_root: str | os.PathLike, split: str,
                        lengths: Optional[Sequence[int]] = None, dataset: Optional[str] = None,
                        method: Optional[str] = None, config_hash: Optional[str] = None,
                        preset: Optional[str] = None, data_root: Optional[str] = None,
                        cache_dir: Optional[str] = None, device: Optional[str] = None, size: Optional[int] = None,
                        log: Callable[[str], None] = say) -> list[Path]:
    """Score every complete record under ``source_root`` (of ``dataset`` / ``method`` / ``config_hash``
    / trained under ``preset`` when given; a run that trains nothing, e.g. cv, has no preset and is
    kept by any) on ``split`` (its first ``size`` scenes when given, as ``evaluate_record``) at
    ``lengths`` (default: the lengths each record holds) and write each as a record under
    ``target_root``; returns the derived records' paths (already current ones included)."""
    from lengthbench.engine.runner import evaluate_record

    source, target = ResultStore(source_root), ResultStore(target_root)
    if source.root.resolve() == target.root.resolve():
        raise UserError(f"--into {target_root}: give another runs root than the one evaluated ({source_root})")
    records = [r for r in source.find(method=method, dataset=dataset, hash_=config_hash)
               if preset is None or r.preset_name in (None, preset)]
    if not records:
        raise UserError(f"{source.root}: no complete run records to evaluate"
                        + (f" for {dataset or '*'}/{method or '*'}" if dataset or method else "")
                        + (f" with config hash {config_hash}" if config_hash else "")
                        + (f" trained under preset {preset}" if preset else ""))
    label = split if size is None else f"{split}-{size}"  # as ``eval --size`` labels its eval sets
    paths: list[Path] = []
    failed: list[Optional[Path]] = []
    for number, record in enumerate(records, 1):
        wanted = tuple(lengths or sorted(record.metrics))
        tag = f"[{number}/{len(records)} {record.dataset} {record.method} {record.config_hash}-s{record.seed}]"
        existing = target.get(record.method, record.dataset, record.config_hash, record.seed)
        if is_current(existing, record, label, wanted):
            log(f"{tag} already scored on {label}: {existing.location}")
            paths.append(existing.location)
            continue
        run_dir = target.run_dir(record.dataset, record.method, record.config_hash, record.seed)
        try:
            with tempfile.TemporaryDirectory() as scratch:  # the per-sample file lands only with its record
                scratch_file = Path(scratch) / "per_sample.npz"
                scored = evaluate_record(record, lengths=wanted, split=split, data_root=data_root,
                                         cache_dir=cache_dir, device=device, per_sample_path=scratch_file, size=size)
                run_dir.mkdir(parents=True, exist_ok=True)
                shutil.move(scratch_file, run_dir / "per_sample.npz")
        except (UserError, DataError) as error:  # e.g. a record of an older model that no longer rebuilds
            failed.append(record.location)
            log(f"{tag} skipped: {error}")
            continue
        origin = {"record": str(record.location), "checkpoint_sha256": record.checkpoint_sha256,
                  "git_revision": record.git_revision}
        derived = dataclasses.replace(record, metrics=scored.metrics, backfill_metrics=scored.backfill_metrics,
                                      checkpoint=None, checkpoint_sha256=None, git_revision=loaded_revision(),
                                      created_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                                      notes={**record.notes, "eval_split": label, "evaluated_from": origin,
                                             "eval_scenes": size or "all", "lengths_evaluated": list(wanted)})
        paths.append(target.save(derived))
        log(f"{tag} scored on {label}: {paths[-1]}")
    if failed:
        raise PartialEvaluation(f"{len(failed)} record(s) could not be scored (see the lines above) and were "
                                f"skipped; {len(paths)} scored")
    return paths
