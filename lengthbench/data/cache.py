"""The canonical feature cache: Samples with the full standard history, prepared once per setting.

Layout (one folder per setting that matters, named by its hash; the settings are saved beside)::

    <cache root>/<dataset>/<split>/<settings hash>/
        settings.json                      what the hash covers (human-readable)
        part-000-of-001/manifest.json      a full prepare is part 0 of 1
        part-000-of-001/shard-00000.pt     torch.save of {key: stacked tensor} + lists of strings
        part-002-of-008/...                `--shard 2/8`: every 8th source starting at source 2

- The cache root is ``cache_dir``, else ``$LENGTHBENCH_CACHE``, else ``~/.cache/lengthbench``.
- The key hash covers the schema and feature versions, the feature config, the protocol, the
  dataset, the split, the windows and the sources' identity (sim: seed and count; real: the
  sorted relative file names). The history is never truncated here: one cache serves every
  observation length.
- A part is reused only when its manifest matches the settings and every shard file has the size
  and BLAKE2b digest the manifest recorded; a mismatched or unreadable manifest rebuilds the part,
  a corrupt or missing shard rebuilds that shard. Nothing is silently reused.
- Every file is written atomically (a temp file in the same folder, then ``os.replace``).
- A source whose file is corrupt or incomplete (``DataError``) is skipped and listed in the
  manifest's ``bad_files``; each one is printed as a warning line, and a summary line counts
  good and bad sources.
- ``load_split`` merges the parts of one complete ``of-N`` set (preparing any missing part here)
  and serves Samples by indexing the stacked shard tensors, which are memory-mapped
  (``torch.load(weights_only=True, mmap=True)``): no pickled objects, no per-sample objects.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Final, Iterator, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

import lengthbench
from lengthbench.data import datasets as _datasets
from lengthbench.data.datasets import DatasetSpec, Source, get_dataset
from lengthbench.data.features import (
    FEATURE_VERSION,
    WINDOW_MODES,
    FeatureConfig,
    SceneArrays,
    extract_with_info,
    window_ends,
)
from lengthbench.data.sample import META_KEYS, TENSOR_KEYS
from lengthbench.core.errors import DataError, UserError
from lengthbench.core.protocol import TruncationProtocol

__all__ = [
    "SCHEMA_VERSION",
    "SAMPLES_PER_SHARD",
    "CACHE_ENV",
    "PrepareSummary",
    "CachedSplit",
    "cache_root",
    "parse_shard",
    "prepare_split",
    "load_split",
    "split_cache_dir",
    "split_identity",
]

SCHEMA_VERSION: Final = 1
SAMPLES_PER_SHARD: Final = 256
CACHE_ENV: Final = "LENGTHBENCH_CACHE"
MANIFEST: Final = "manifest.json"
SETTINGS: Final = "settings.json"
_EXTRA_KEYS: Final = ("source_index", "window_end")

Log = Callable[[str], None]


def _stderr(message: str) -> None:
    tqdm.write(message, file=sys.stderr)


# --------------------------------------------------------------------------------------------
# Settings, keys, paths
# --------------------------------------------------------------------------------------------


def cache_root(cache_dir: Optional[os.PathLike | str] = None) -> Path:
    """``cache_dir``, else ``$LENGTHBENCH_CACHE``, else ``~/.cache/lengthbench``."""
    if cache_dir not in (None, ""):
        return Path(cache_dir).expanduser()
    env = os.environ.get(CACHE_ENV, "")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lengthbench"


def parse_shard(text: str | Sequence[int] | None) -> tuple[int, int]:
    """``"i/N"`` (or ``(i, N)``) → ``(i, N)`` with ``0 <= i < N``; UserError otherwise."""
    if text is None:
        return (0, 1)
    if isinstance(text, str):
        parts = text.split("/")
        try:
            if len(parts) != 2:
                raise ValueError
            index, count = int(parts[0]), int(parts[1])
        except ValueError:
            raise UserError(f"--shard {text!r}: write it as i/N, e.g. 0/8 for the first of 8 slices") from None
    else:
        index, count = (int(v) for v in text)
    if count < 1 or not 0 <= index < count:
        raise UserError(f"--shard {index}/{count}: need N >= 1 and 0 <= i < N (slices are numbered from 0)")
    return index, count


def _settings(spec: DatasetSpec, split: str, sources: list[Source], config: FeatureConfig,
              windows: str) -> dict[str, Any]:
    settings = {
        "schema_version": SCHEMA_VERSION,
        "feature_version": FEATURE_VERSION,
        "dataset": spec.name,
        "split": split,
        "protocol": asdict(spec.protocol),
        "feature_config": config.to_dict(),
        "windows": windows,
        "window_ends": list(window_ends(spec.protocol, windows)),
        "sources": spec.source_identity(split, sources),
    }
    return json.loads(json.dumps(settings))  # the form a manifest reads back (tuples → lists)


def _settings_hash(settings: dict) -> str:
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def split_cache_dir(root: Path, settings: dict) -> Path:
    """The folder of one setting: ``<root>/<dataset>/<split>/<hash>``."""
    return root / settings["dataset"] / settings["split"] / _settings_hash(settings)


def _part_name(index: int, count: int) -> str:
    return f"part-{index:03d}-of-{count:03d}"


# --------------------------------------------------------------------------------------------
# Atomic files
# --------------------------------------------------------------------------------------------


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    done = False
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        done = True
    finally:
        if not done:
            Path(tmp).unlink(missing_ok=True)


def _atomic_write_json(path: Path, value: dict) -> None:
    _atomic_write_bytes(path, (json.dumps(value, indent=1, sort_keys=True) + "\n").encode())


def _digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=20).hexdigest()


def _file_digest(path: Path) -> str:
    hasher = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            hasher.update(block)
    return hasher.hexdigest()


# --------------------------------------------------------------------------------------------
# Building shards (runs in worker processes)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ShardTask:
    """One shard to build: its file and the (global index, source) pairs it covers."""

    part_dir: str
    file: str
    sources: tuple[tuple[int, Source], ...]
    protocol: TruncationProtocol
    config: FeatureConfig
    ends: tuple[int, ...]


@dataclass
class _ShardResult:
    file: str
    source_indices: list[int]
    samples: int = 0
    bytes: int = 0
    digest: str = ""
    per_source: list[int] = field(default_factory=list)
    bad: list[dict] = field(default_factory=list)
    agents_cut: int = 0
    lanes_cut: int = 0


def _source_samples(source: Source, task: _ShardTask) -> tuple[list[dict], int, int]:
    """The Samples of one source (one per window end) and how many of them lost agents / lanes."""
    scene = _datasets.load_source(source)
    arrays = SceneArrays.from_scene(scene, task.config)
    samples, agents_cut, lanes_cut = [], 0, 0
    for end in task.ends:
        sample, info = extract_with_info(arrays, task.protocol, task.config, end)
        sample["source_index"] = torch.tensor(0)  # placeholder, set by the caller
        sample["window_end"] = torch.tensor(end, dtype=torch.int64)
        samples.append(sample)
        agents_cut += info.agents_in_range > task.config.max_agents
        lanes_cut += info.lanes_in_range > task.config.max_lanes
    return samples, agents_cut, lanes_cut


def _stack(samples: list[dict]) -> dict[str, Any]:
    """``{key: [S, ...] tensor}`` for tensor keys, ``{key: [str] * S}`` for metadata."""
    payload: dict[str, Any] = {key: torch.stack([s[key] for s in samples]) for key in TENSOR_KEYS + _EXTRA_KEYS}
    for key in META_KEYS:
        payload[key] = [str(s[key]) for s in samples]
    payload["schema_version"] = SCHEMA_VERSION
    return payload


def _build_shard(task: _ShardTask) -> _ShardResult:
    """Load, extract and write one shard; DataError sources are recorded and skipped."""
    result = _ShardResult(file=task.file, source_indices=[g for g, _ in task.sources])
    samples: list[dict] = []
    for global_index, source in task.sources:
        try:
            produced, agents_cut, lanes_cut = _source_samples(source, task)
        except DataError as error:
            result.bad.append({"source": source.name, "path": error.path, "reason": error.reason})
            result.per_source.append(0)
            continue
        for sample in produced:
            sample["source_index"] = torch.tensor(global_index, dtype=torch.int64)
        samples.extend(produced)
        result.per_source.append(len(produced))
        result.agents_cut += agents_cut
        result.lanes_cut += lanes_cut
    if samples:
        buffer = io.BytesIO()
        torch.save(_stack(samples), buffer)
        data = buffer.getvalue()
        _atomic_write_bytes(Path(task.part_dir) / task.file, data)
        result.samples, result.bytes, result.digest = len(samples), len(data), _digest(data)
    return result


def _worker_init() -> None:
    torch.set_num_threads(1)


def _pool_context():
    """A forkserver (preloaded with this module, so each worker forks ready) where available,
    else spawn. Never plain fork: the parent may hold torch / pyarrow threads."""
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        context = get_context("forkserver")
        # Modules that fail to import are skipped by the forkserver (e.g. a reader not installed).
        context.set_forkserver_preload([__name__, "lengthbench.data.datasets", "lengthbench.data.av2",
                                        "lengthbench.data.av1", "lengthbench.data.sim.generate"])
        return context
    return get_context("spawn")


def _run_tasks(tasks: list[_ShardTask], workers: int, desc: str) -> Iterator[_ShardResult]:
    """Build shards in-process (workers <= 1) or in a process pool, with a progress bar on a TTY."""
    total = sum(len(t.sources) for t in tasks)
    bar = tqdm(total=total, desc=desc, unit="scene", disable=not sys.stderr.isatty(), file=sys.stderr)
    try:
        if workers <= 1 or len(tasks) <= 1:
            for task in tasks:
                result = _build_shard(task)
                bar.update(len(task.sources))
                yield result
            return
        context = _pool_context()
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context,
                                 initializer=_worker_init) as pool:
            futures = {pool.submit(_build_shard, task): task for task in tasks}
            for future in as_completed(futures):
                bar.update(len(futures[future].sources))
                yield future.result()
    finally:
        bar.close()


# --------------------------------------------------------------------------------------------
# Manifests
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PrepareSummary:
    """What ``prepare_split`` did for one part.

    Attributes:
        cache_dir: the setting's folder. part_dir / manifest_path: this part's.
        part: ``(i, N)``. sources: sources in this part. good / bad: usable and skipped sources.
        samples, shards: written (or reused) counts. reused: nothing had to be built.
        rebuilt_shards: shards rebuilt because they were corrupt or missing.
        bad_files: ``[{"source", "path", "reason"}]``. seconds: wall time.
    """

    dataset: str
    split: str
    cache_dir: Path
    part_dir: Path
    manifest_path: Path
    part: tuple[int, int]
    sources: int
    good: int
    bad: int
    samples: int
    shards: int
    reused: bool
    rebuilt_shards: int
    bad_files: tuple[dict, ...]
    seconds: float

    def line(self) -> str:
        i, n = self.part
        slice_text = f" slice {i}/{n}" if n > 1 else ""
        state = "reused" if self.reused else f"prepared in {self.seconds:.1f} s"
        return (f"{self.dataset}/{self.split}{slice_text}: {self.good} good and {self.bad} bad source(s) → "
                f"{self.samples} samples in {self.shards} shard(s), {state} ({self.part_dir})")


def _read_json(path: Path) -> tuple[Optional[dict], str]:
    """``(value, "")`` or ``(None, reason)``."""
    if not path.is_file():
        return None, "missing"
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        return None, f"unreadable ({error})"
    if not isinstance(value, dict):
        return None, "not a JSON object"
    return value, ""


def _manifest_problem(manifest: Optional[dict], reason: str, settings: dict, part: tuple[int, int],
                      source_names: list[str]) -> str:
    """Why a part manifest cannot be reused ("" when it can)."""
    if manifest is None:
        return f"manifest {reason}"
    if manifest.get("complete") is not True:
        return "manifest marks an incomplete preparation"
    if manifest.get("settings") != settings:
        differing = sorted(k for k in settings if manifest.get("settings", {}).get(k) != settings[k])
        return f"manifest settings differ ({', '.join(differing) or 'keys'})"
    if tuple(manifest.get("part", ())) != part:
        return f"manifest is for slice {manifest.get('part')}, not {list(part)}"
    if [s.get("name") for s in manifest.get("sources", [])] != source_names:
        return "manifest lists other sources"
    return ""


def _shard_problem(part_dir: Path, entry: dict) -> str:
    """Why a recorded shard file cannot be used ("" when size and digest match)."""
    if not entry.get("samples"):
        return ""
    path = part_dir / entry["file"]
    if not path.is_file():
        return "missing"
    if path.stat().st_size != entry.get("bytes"):
        return f"size {path.stat().st_size} bytes, manifest says {entry.get('bytes')}"
    if _file_digest(path) != entry.get("digest"):
        return "content digest differs from the manifest (corrupt)"
    return ""


def _shard_entry(result: _ShardResult) -> dict:
    return {"file": result.file, "samples": result.samples, "bytes": result.bytes, "digest": result.digest,
            "source_indices": result.source_indices, "agents_cut": result.agents_cut,
            "lanes_cut": result.lanes_cut}


def _manifest(settings: dict, part: tuple[int, int], data_root: Optional[str], part_sources: list[tuple[int, Source]],
              results: dict[str, _ShardResult], seconds: float) -> dict:
    ordered = sorted(results.values(), key=lambda r: r.file)
    per_source = {g: c for r in ordered for g, c in zip(r.source_indices, r.per_source)}
    bad = [b for r in ordered for b in r.bad]
    return {
        "schema_version": SCHEMA_VERSION,
        "feature_version": settings["feature_version"],
        "feature_config": settings["feature_config"],
        "protocol": settings["protocol"],
        "dataset": settings["dataset"],
        "split": settings["split"],
        "windows": settings["windows"],
        "settings": settings,
        "settings_hash": _settings_hash(settings),
        "part": list(part),
        "data_root": data_root,
        "sources": [{"index": g, "name": s.name, "samples": per_source.get(g, 0)} for g, s in part_sources],
        "counts": {"sources": len(part_sources), "good": len(part_sources) - len(bad), "bad": len(bad),
                   "samples": sum(r.samples for r in ordered),
                   "samples_with_agents_cut": sum(r.agents_cut for r in ordered),
                   "samples_with_lanes_cut": sum(r.lanes_cut for r in ordered)},
        "shards": [_shard_entry(r) for r in ordered],
        "bad_files": bad,
        "seconds": round(seconds, 3),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "lengthbench_version": lengthbench.__version__,
        "torch_version": torch.__version__,
        "complete": True,
    }


def _result_from_entry(entry: dict, manifest: dict) -> _ShardResult:
    """A built shard as recorded in a manifest (so a partial rebuild keeps the other shards)."""
    indices = list(entry["source_indices"])
    by_index = {s["index"]: s["samples"] for s in manifest["sources"]}
    names = {s["index"]: s["name"] for s in manifest["sources"]}
    bad = [b for b in manifest["bad_files"] if b["source"] in {names[i] for i in indices}]
    return _ShardResult(file=entry["file"], source_indices=indices, samples=entry["samples"], bytes=entry["bytes"],
                        digest=entry["digest"], per_source=[by_index[i] for i in indices], bad=bad,
                        agents_cut=entry.get("agents_cut", 0), lanes_cut=entry.get("lanes_cut", 0))


# --------------------------------------------------------------------------------------------
# prepare_split
# --------------------------------------------------------------------------------------------


def _resolve(dataset: DatasetSpec | str, split: str, windows: str, feature_config: Optional[FeatureConfig]):
    spec = get_dataset(dataset) if isinstance(dataset, str) else dataset
    spec.check_split(split)
    if windows not in WINDOW_MODES:
        raise UserError(f"--windows {windows!r}: choose one of {', '.join(WINDOW_MODES)}")
    return spec, feature_config or spec.feature_config


def _tasks(part_dir: Path, part_sources: list[tuple[int, Source]], spec: DatasetSpec, config: FeatureConfig,
           ends: tuple[int, ...], workers: int = 1) -> list[_ShardTask]:
    """Shards of up to ``SAMPLES_PER_SHARD`` samples, smaller when that keeps every worker busy
    (the layout does not matter to readers: samples are ordered by source index on load)."""
    per_shard = max(1, min(SAMPLES_PER_SHARD // len(ends), math.ceil(len(part_sources) / max(1, workers))))
    return [
        _ShardTask(part_dir=str(part_dir), file=f"shard-{k:05d}.pt",
                   sources=tuple(part_sources[start:start + per_shard]), protocol=spec.protocol,
                   config=config, ends=ends)
        for k, start in enumerate(range(0, len(part_sources), per_shard))
    ]


def _reusable(part_dir: Path, settings: dict, part: tuple[int, int], part_sources, log: Log):
    """The part's manifest and the names of its bad shards, or (None, all) when it must rebuild."""
    manifest, reason = _read_json(part_dir / MANIFEST)
    problem = _manifest_problem(manifest, reason, settings, part, [s.name for _, s in part_sources])
    if problem:
        if manifest is not None or reason != "missing":
            log(f"warning: {part_dir}: {problem}; rebuilding this part")
        return None, set()
    bad = set()
    for entry in manifest["shards"]:
        shard_issue = _shard_problem(part_dir, entry)
        if shard_issue:
            log(f"warning: {part_dir / entry['file']}: {shard_issue}; rebuilding this shard")
            bad.add(entry["file"])
    return manifest, bad


def prepare_split(dataset_spec: DatasetSpec | str, split: str, data_root: Optional[os.PathLike | str] = None,
                  cache_dir: Optional[os.PathLike | str] = None, workers: int = 1,
                  shard: str | tuple[int, int] | None = (0, 1), feature_config: Optional[FeatureConfig] = None,
                  windows: str = "end", size: Optional[int] = None, log: Optional[Log] = _stderr) -> PrepareSummary:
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
    job = _job(dataset_spec, split, data_root, cache_dir, feature_config, windows, size)
    return _prepare_part(job, part, workers, log or (lambda message: None))


@dataclass(frozen=True)
class _Job:
    """Everything one split's cache depends on, resolved once (sources listed once)."""

    spec: DatasetSpec
    split: str
    config: FeatureConfig
    sources: list
    settings: dict
    key_dir: Path
    data_root: Optional[str]


def _job(dataset: DatasetSpec | str, split: str, data_root, cache_dir, feature_config, windows: str,
         size: Optional[int]) -> _Job:
    spec, config = _resolve(dataset, split, windows, feature_config)
    sources = spec.sources(split, data_root, size, config)
    settings = _settings(spec, split, sources, config, windows)
    root_text = str(spec.resolve_root(data_root)) if spec.kind == "real" else None
    return _Job(spec, split, config, sources, settings, split_cache_dir(cache_root(cache_dir), settings), root_text)


def _prepare_part(job: _Job, part: tuple[int, int], workers: int, log: Log) -> PrepareSummary:
    """Verify and reuse, repair, or build one part of a job's cache."""
    started = time.perf_counter()
    spec, split = job.spec, job.split
    _write_settings(job.key_dir, job.settings)
    part_dir = job.key_dir / _part_name(*part)
    part_sources = [(g, job.sources[g]) for g in range(part[0], len(job.sources), part[1])]
    ends = tuple(job.settings["window_ends"])

    manifest, bad_shards = _reusable(part_dir, job.settings, part, part_sources, log)
    if manifest is not None and not bad_shards:
        summary = _summary(spec.name, split, job.key_dir, part_dir, part, manifest, True, 0, started)
        log(summary.line())
        return summary
    results: dict[str, _ShardResult] = {}
    if manifest is None:
        shutil.rmtree(part_dir, ignore_errors=True)
        part_dir.mkdir(parents=True, exist_ok=True)
        tasks = _tasks(part_dir, part_sources, spec, job.config, ends, workers)
    else:  # keep the good shards, rebuild the bad ones from the sources the manifest recorded
        entries = {e["file"]: e for e in manifest["shards"]}
        results = {f: _result_from_entry(e, manifest) for f, e in entries.items() if f not in bad_shards}
        tasks = [_ShardTask(str(part_dir), f, tuple((g, job.sources[g]) for g in entries[f]["source_indices"]),
                            spec.protocol, job.config, ends) for f in sorted(bad_shards)]
        (part_dir / MANIFEST).unlink(missing_ok=True)  # the part is incomplete until rewritten
    desc = f"prepare {spec.name}/{split}" + (f" {part[0]}/{part[1]}" if part[1] > 1 else "")
    for result in _run_tasks(tasks, workers, desc):
        results[result.file] = result
        for bad in result.bad:
            log(f"warning: skipped {bad['path']}: {bad['reason']}")
    manifest = _manifest(job.settings, part, job.data_root, part_sources, results, time.perf_counter() - started)
    _atomic_write_json(part_dir / MANIFEST, manifest)
    summary = _summary(spec.name, split, job.key_dir, part_dir, part, manifest, False, len(bad_shards), started)
    log(summary.line())
    return summary


def _write_settings(key_dir: Path, settings: dict) -> None:
    current, _ = _read_json(key_dir / SETTINGS)
    if current != settings:
        _atomic_write_json(key_dir / SETTINGS, settings)


def _summary(dataset: str, split: str, key_dir: Path, part_dir: Path, part: tuple[int, int], manifest: dict,
             reused: bool, rebuilt: int, started: float) -> PrepareSummary:
    counts = manifest["counts"]
    return PrepareSummary(
        dataset=dataset, split=split, cache_dir=key_dir, part_dir=part_dir, manifest_path=part_dir / MANIFEST,
        part=part, sources=counts["sources"], good=counts["good"], bad=counts["bad"], samples=counts["samples"],
        shards=sum(1 for s in manifest["shards"] if s["samples"]), reused=reused, rebuilt_shards=rebuilt,
        bad_files=tuple(manifest["bad_files"]), seconds=time.perf_counter() - started,
    )


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


class CachedSplit(Dataset):
    """A map-style Dataset of Samples over the stacked tensors of a cache's shard files.

    Items are Sample dicts (``sample.py``'s keys plus ``scenario_id``/``city``), ordered by source
    index, then window end — so a merged ``--shard`` set equals a full prepare. Shards are
    memory-mapped lazily (also after pickling into DataLoader workers).

    Attributes:
        source_index: ``[S]`` int64, the source each sample came from.
        window_end: ``[S]`` int64, each sample's window end step.
        manifests: the part manifests merged.
    """

    def __init__(self, part_dirs: Sequence[Path], manifests: Sequence[dict]) -> None:
        self.part_dirs = [Path(p) for p in part_dirs]
        self.manifests = list(manifests)
        self.files = [Path(d) / e["file"] for d, m in zip(self.part_dirs, self.manifests)
                      for e in m["shards"] if e["samples"]]
        self.settings = self.manifests[0]["settings"] if self.manifests else {}
        self._shards: Optional[list[dict]] = None
        index_parts, window_parts, shard_ids, rows = [], [], [], []
        for shard_id, shard in enumerate(self._load()):
            count = int(shard["source_index"].shape[0])
            index_parts.append(shard["source_index"].clone())
            window_parts.append(shard["window_end"].clone())
            shard_ids.append(np.full(count, shard_id, dtype=np.int32))
            rows.append(np.arange(count, dtype=np.int64))
        if not index_parts:
            raise UserError(f"the cache at {self.part_dirs[0].parent} holds no usable samples "
                            "(every source was skipped; see the manifest's bad_files)")
        source_index = torch.cat(index_parts)
        window_end = torch.cat(window_parts)
        order = np.lexsort((window_end.numpy(), source_index.numpy()))
        self.source_index = source_index[order]
        self.window_end = window_end[order]
        self._shard_of = np.concatenate(shard_ids)[order]
        self._row_of = np.concatenate(rows)[order]

    def _load(self) -> list[dict]:
        if self._shards is None:
            self._shards = [torch.load(path, map_location="cpu", weights_only=True, mmap=True) for path in self.files]
        return self._shards

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_shards"] = None  # re-mapped in the receiving process
        return state

    def __len__(self) -> int:
        return int(self._shard_of.shape[0])

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} samples")
        shard = self._load()[self._shard_of[index]]
        row = int(self._row_of[index])
        item = {key: shard[key][row] for key in TENSOR_KEYS}
        for key in META_KEYS:
            item[key] = shard[key][row]
        return item


def _part_sets(key_dir: Path) -> dict[int, list[int]]:
    """``{N: [i, ...]}`` of the part folders that hold a manifest."""
    found: dict[int, list[int]] = {}
    for path in key_dir.glob("part-*-of-*"):
        pieces = path.name.split("-")
        if len(pieces) == 4 and pieces[1].isdigit() and pieces[3].isdigit() and (path / MANIFEST).is_file():
            found.setdefault(int(pieces[3]), []).append(int(pieces[1]))
    return found


def _choose_part_count(key_dir: Path) -> int:
    """The N of the part set to use: a complete set (fewest parts) first, else the fullest set."""
    sets = _part_sets(key_dir)
    complete = sorted(n for n, parts in sets.items() if set(parts) >= set(range(n)))
    if complete:
        return complete[0]
    if sets:
        return max(sets, key=lambda n: (len(sets[n]) / n, -n))
    return 1


def split_identity(dataset_name: str, split: str, data_root: Optional[os.PathLike | str] = None,
                   windows: str = "end", size: Optional[int] = None,
                   feature_config: Optional[FeatureConfig] = None) -> dict[str, Any]:
    """What identifies the Samples of a split without reading them: the cache key and the settings it
    covers (sources, feature config and version). Run configs hold it, so a record made on other
    data, features or generator is never reused."""
    job = _job(dataset_name, split, data_root, None, feature_config, windows, size)
    keep = ("sources", "feature_config", "feature_version", "window_ends")
    return {"cache_key": _settings_hash(job.settings), **{k: job.settings[k] for k in keep}}


def load_split(dataset_name: str, split: str, data_root: Optional[os.PathLike | str] = None,
               cache_dir: Optional[os.PathLike | str] = None, windows: str = "end", size: Optional[int] = None,
               feature_config: Optional[FeatureConfig] = None, workers: int = 1,
               log: Optional[Log] = _stderr) -> CachedSplit:
    """The cached Samples of a split, preparing whatever is missing, stale or corrupt first.

    Parts made by ``--shard i/N`` jobs are merged when their set is complete; missing parts of a
    started set are prepared here. Items are ordered by source, then window end.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"workers must be a positive integer, got {workers!r}")
    job = _job(dataset_name, split, data_root, cache_dir, feature_config, windows, size)
    count = _choose_part_count(job.key_dir)
    quiet = log or (lambda message: None)
    summaries = [_prepare_part(job, (i, count), workers, quiet) for i in range(count)]
    manifests = [_read_json(s.manifest_path)[0] for s in summaries]
    return CachedSplit([s.part_dir for s in summaries], manifests)
