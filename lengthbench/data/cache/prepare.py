"""``prepare_split``: verify and reuse, repair, or build one part of a split's cache.

A full prepare is part 0 of 1; ``--shard i/N`` prepares every N-th source starting at i. Every
file is written atomically (``lengthbench.core.io``). Each skipped source is printed as a
warning line, and a summary line counts good and bad sources. While shards build, a bar on a
terminal (``shards.run_tasks``), else a progress line at least every minute (``core.progress``).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Optional

from tqdm import tqdm

from lengthbench.core.errors import DataError, UserError
from lengthbench.core.io import atomic_write_json
from lengthbench.core.progress import Progress
from lengthbench.data.cache.keys import (
    MANIFEST,
    SETTINGS,
    Log,
    cache_root,
    parse_shard,
    part_name,
    read_json,
    shard_name,
    split_cache_dir,
    split_settings,
)
from lengthbench.data.cache.manifest import (
    PrepareSummary,
    build_manifest,
    manifest_problem,
    result_from_entry,
    shard_problem,
    summary_of,
)
from lengthbench.data.cache.shards import ShardLayout, ShardResult, ShardTask, load_shard, run_tasks
from lengthbench.data.datasets import DatasetSpec, Source, get_dataset
from lengthbench.data.features import WINDOW_MODES, FeatureConfig

__all__ = ["SAMPLES_PER_SHARD", "prepare_split", "resolve_job", "prepare_part", "prepare_checked", "stderr_log"]

SAMPLES_PER_SHARD: Final = 256


def stderr_log(message: str) -> None:
    tqdm.write(message, file=sys.stderr)


def _silent(message: str) -> None:
    """``log=None``: no lines, and no progress either."""


def _resolve(dataset: DatasetSpec | str, split: str, windows: str, feature_config: Optional[FeatureConfig]):
    spec = get_dataset(dataset) if isinstance(dataset, str) else dataset
    spec.check_split(split)
    if windows not in WINDOW_MODES:
        raise UserError(f"--windows {windows!r}: choose one of {', '.join(WINDOW_MODES)}")
    return spec, feature_config or spec.feature_config


def _tasks(part_dir: Path, part_sources: list[tuple[int, Source]], spec: DatasetSpec, config: FeatureConfig,
           ends: tuple[int, ...], workers: int = 1) -> list[ShardTask]:
    """Shards of up to ``SAMPLES_PER_SHARD`` samples, smaller when that keeps every worker busy
    (the layout does not matter to readers: samples are ordered by source index on load)."""
    per_shard = max(1, min(SAMPLES_PER_SHARD // len(ends), math.ceil(len(part_sources) / max(1, workers))))
    return [
        ShardTask(part_dir=str(part_dir), file=shard_name(k),
                   sources=tuple(part_sources[start:start + per_shard]), protocol=spec.protocol,
                   config=config, ends=ends)
        for k, start in enumerate(range(0, len(part_sources), per_shard))
    ]


def _reusable(part_dir: Path, settings: dict, part: tuple[int, int], part_sources, log: Log):
    """The part's manifest, the names of its bad shards and the checked payloads of its good ones
    (``{path: payload}``), or ``(None, set(), {})`` when the whole part must rebuild."""
    manifest, reason = read_json(part_dir / MANIFEST)
    problem = manifest_problem(manifest, reason, settings, part, [s.name for _, s in part_sources],
                               [g for g, _ in part_sources])
    if problem:
        if manifest is not None or reason != "missing":
            log(f"warning: {part_dir}: {problem}; rebuilding this part")
        return None, set(), {}
    bad, loaded = set(), {}
    # Checking a large cache reads every shard: quiet when quick, a line a minute when not.
    with Progress(f"verify {settings['dataset']}/{settings['split']}", len(manifest["shards"]),
                  unit="shard", announce=False, enabled=_reporting(log)) as shown:
        for entry in manifest["shards"]:
            path = part_dir / entry["file"]
            shard_issue = shard_problem(part_dir, entry)
            if not shard_issue and entry["samples"]:
                try:
                    loaded[path] = load_shard(path, ShardLayout.of(settings, entry))
                except DataError as error:
                    shard_issue = error.reason
            if shard_issue:
                log(f"warning: {path}: {shard_issue}; rebuilding this shard")
                bad.add(entry["file"])
            shown.update(1, samples=int(entry["samples"] or 0))
    return manifest, bad, loaded


def _reporting(log: Log) -> bool:
    """Progress is shown by the process that logs (not ``log=None``) and, under torchrun, by rank 0."""
    return log is not _silent and os.environ.get("RANK", "0") == "0"


def prepare_split(dataset_spec: DatasetSpec | str, split: str, data_root: Optional[os.PathLike | str] = None,
                  cache_dir: Optional[os.PathLike | str] = None, workers: int = 1,
                  shard: str | tuple[int, int] | None = (0, 1), feature_config: Optional[FeatureConfig] = None,
                  windows: str = "end", size: Optional[int] = None, log: Optional[Log] = stderr_log) -> PrepareSummary:
    """Prepare (or verify and reuse) one slice of a split's canonical cache.

    Args:
        dataset_spec: a ``DatasetSpec`` or its registered name.
        split: split name (``train``, ``val``, ``test``).
        data_root: real datasets: the root (else the spec's environment variable).
        cache_dir: the cache root (else ``$LENGTHBENCH_CACHE``, else ``~/.cache/lengthbench``).
        workers: processes; 1 runs in this process.
        shard: ``(i, N)`` or ``"i/N"``: prepare every N-th source starting at i (default: all).
        feature_config: Scene → Sample settings (default: the spec's).
        windows: ``"end"`` or ``"all-ends"`` (see ``features.window_ends``).
        size: keep only the first ``size`` sources of the split (sim: default size of the split).
        log: where warning and summary lines go (None: silent).
    Returns:
        a ``PrepareSummary``; its manifest is complete on return.
    """
    part = parse_shard(shard)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers!r}")
    job = resolve_job(dataset_spec, split, data_root, cache_dir, feature_config, windows, size)
    return prepare_part(job, part, workers, log or _silent)


@dataclass(frozen=True)
class Job:
    """Everything one split's cache depends on, resolved once (sources listed once)."""

    spec: DatasetSpec
    split: str
    config: FeatureConfig
    sources: list
    settings: dict
    key_dir: Path
    data_root: Optional[str]


def resolve_job(dataset: DatasetSpec | str, split: str, data_root, cache_dir, feature_config, windows: str,
         size: Optional[int]) -> Job:
    spec, config = _resolve(dataset, split, windows, feature_config)
    sources = spec.sources(split, data_root, size, config)
    settings = split_settings(spec, split, sources, config, windows)
    root_text = str(spec.resolve_root(data_root)) if spec.kind == "real" else None
    return Job(spec, split, config, sources, settings, split_cache_dir(cache_root(cache_dir), settings), root_text)


def prepare_part(job: Job, part: tuple[int, int], workers: int, log: Log) -> PrepareSummary:
    """Verify and reuse, repair, or build one part of a job's cache."""
    return prepare_checked(job, part, workers, log)[0]


def prepare_checked(job: Job, part: tuple[int, int], workers: int, log: Log) -> tuple[PrepareSummary, dict, dict]:
    """``prepare_part``, also returning the part's manifest and the payloads of the shards it reused
    (``{path: payload}``, already checked, so a ``CachedSplit`` need not load them again)."""
    started = time.perf_counter()
    spec, split = job.spec, job.split
    _write_settings(job.key_dir, job.settings, log)
    part_dir = job.key_dir / part_name(*part)
    part_sources = [(g, job.sources[g]) for g in range(part[0], len(job.sources), part[1])]
    ends = tuple(job.settings["window_ends"])

    manifest, bad_shards, loaded = _reusable(part_dir, job.settings, part, part_sources, log)
    if manifest is not None and not bad_shards:
        summary = summary_of(spec.name, split, job.key_dir, part_dir, part, manifest, True, 0, started)
        log(summary.line())
        return summary, manifest, loaded
    results: dict[str, ShardResult] = {}
    if manifest is None:
        shutil.rmtree(part_dir, ignore_errors=True)
        part_dir.mkdir(parents=True, exist_ok=True)
        tasks = _tasks(part_dir, part_sources, spec, job.config, ends, workers)
    else:  # keep the good shards, rebuild the bad ones from the sources the manifest recorded
        entries = {e["file"]: e for e in manifest["shards"]}
        results = {f: result_from_entry(e, manifest) for f, e in entries.items() if f not in bad_shards}
        tasks = [ShardTask(str(part_dir), f, tuple((g, job.sources[g]) for g in entries[f]["source_indices"]),
                            spec.protocol, job.config, ends) for f in sorted(bad_shards)]
        (part_dir / MANIFEST).unlink(missing_ok=True)  # the part is incomplete until rewritten
        for f in bad_shards:  # a checked name (shard-NNNNN.pt): a link goes, never what it points at
            path = part_dir / f
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
    desc = f"prepare {spec.name}/{split}" + (f" {part[0]}/{part[1]}" if part[1] > 1 else "")
    # A bar on a terminal is run_tasks' own; elsewhere lines, at least one a minute (core.progress).
    with Progress(desc, sum(len(t.sources) for t in tasks), unit="scene", bar=False,
                  enabled=_reporting(log)) as shown:
        for result in run_tasks(tasks, workers, desc):
            results[result.file] = result
            shown.update(len(result.source_indices))
            for bad in result.bad:
                log(f"warning: skipped {bad['path']}: {bad['reason']}")
    manifest = build_manifest(job.settings, part, job.data_root, part_sources, results, time.perf_counter() - started)
    atomic_write_json(part_dir / MANIFEST, manifest, indent=1, sort_keys=True)
    summary = summary_of(spec.name, split, job.key_dir, part_dir, part, manifest, False, len(bad_shards), started)
    log(summary.line())
    return summary, manifest, loaded


def _write_settings(key_dir: Path, settings: dict, log: Log) -> None:
    current, reason = read_json(key_dir / SETTINGS)
    if current != settings:
        if current is not None or reason != "missing":
            problem = f"settings {reason}" if current is None else "settings differ from this cache's key"
            log(f"warning: {key_dir / SETTINGS}: {problem}; rewriting it")
        atomic_write_json(key_dir / SETTINGS, settings, indent=1, sort_keys=True)
