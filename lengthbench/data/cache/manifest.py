"""Part manifests: what a prepared part holds, whether it can be reused, and its summary line.

A part is reused only when its manifest matches the settings and every shard file has the size
and BLAKE2b digest the manifest recorded and holds what a shard must (``shards.load_shard``); a
mismatched, unreadable or malformed manifest rebuilds the part, a corrupt or missing shard
rebuilds that shard.

A manifest is read as data, never trusted: every field the cache uses is type-checked, each
shard's ``file`` must be one of the cache's own names (``shard-KKKKK.pt``, inside the part
folder), and the shards' sources must be exactly the part's sources, each once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch

import lengthbench
from lengthbench.data.cache.keys import MANIFEST, SCHEMA_VERSION, file_digest, is_shard_name, settings_hash, shard_file
from lengthbench.data.cache.shards import ShardResult
from lengthbench.data.datasets import Source

__all__ = ["PrepareSummary", "manifest_problem", "shard_problem", "build_manifest", "result_from_entry", "summary_of"]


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


def manifest_problem(manifest: Optional[dict], reason: str, settings: dict, part: tuple[int, int],
                      source_names: list[str], source_indices: Optional[list[int]] = None) -> str:
    """Why a part manifest cannot be reused ("" when it can). ``source_indices``: the part's global
    source indices (default ``range(i, i + N * len, N)``)."""
    if manifest is None:
        return f"manifest {reason}"
    if manifest.get("complete") is not True:
        return "manifest marks an incomplete preparation"
    if not isinstance(manifest.get("settings"), dict):
        return "manifest is malformed (no settings object)"
    if manifest["settings"] != settings:
        differing = sorted(k for k in settings if manifest["settings"].get(k) != settings[k])
        return f"manifest settings differ ({', '.join(differing) or 'keys'})"
    if not isinstance(manifest.get("part"), list) or manifest["part"] != list(part):
        return f"manifest is for slice {_short(manifest.get('part'))}, not {list(part)}"
    if source_indices is None:
        source_indices = list(range(part[0], part[0] + part[1] * len(source_names), part[1]))
    malformed = _structure_problem(manifest, source_indices)
    if malformed:
        return f"manifest is malformed ({malformed})"
    if [s["name"] for s in manifest["sources"]] != source_names:
        return "manifest lists other sources"
    return ""


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:39] + "…"


def _count(value: Any) -> bool:
    return type(value) is int and value >= 0


def _records(manifest: dict, key: str, fields: dict[str, Any]) -> str:
    """"" when ``manifest[key]`` is a list of objects whose ``fields`` pass their checks."""
    items = manifest.get(key)
    if not isinstance(items, list):
        return f"{key} is not a list"
    for n, item in enumerate(items):
        if not isinstance(item, dict):
            return f"{key}[{n}] is not an object"
        for name, ok in fields.items():
            if not ok(item.get(name)):
                return f"{key}[{n}].{name} is {_short(item.get(name))}"
    return ""


def _structure_problem(manifest: dict, source_indices: list[int]) -> str:
    """What is malformed in a manifest whose settings and part match ("" when nothing): every field
    the cache reads, with its type; shard file names; sources covered exactly once."""
    text = lambda v: isinstance(v, str)  # noqa: E731
    problem = (_records(manifest, "sources", {"index": _count, "name": text, "samples": _count})
               or _records(manifest, "bad_files", {"source": text, "path": text, "reason": text})
               or _records(manifest, "shards", {"samples": _count, "bytes": _count, "digest": text,
                                                "source_indices": lambda v: isinstance(v, list)
                                                and all(_count(i) for i in v)}))
    if problem:
        return problem
    for n, entry in enumerate(manifest["shards"]):
        for key in ("agents_cut", "lanes_cut"):  # absent in older manifests (read as 0)
            if key in entry and not _count(entry[key]):
                return f"shards[{n}].{key} is {_short(entry[key])}"
        if not is_shard_name(entry.get("file")):
            return (f"shards[{n}].file {_short(entry.get('file'))} is not a shard file name of this cache "
                    "(shard-NNNNN.pt inside the part folder)")
    files = [e["file"] for e in manifest["shards"]]
    if len(set(files)) != len(files):
        return "a shard file is listed twice"
    if [s["index"] for s in manifest["sources"]] != source_indices:
        return "sources carry other indices than this part's"
    covered = sorted(i for e in manifest["shards"] for i in e["source_indices"])
    if covered != sorted(source_indices):
        return "shards do not cover this part's sources exactly once"
    per_source = {s["index"]: s["samples"] for s in manifest["sources"]}
    for n, entry in enumerate(manifest["shards"]):
        if entry["samples"] != sum(per_source[i] for i in entry["source_indices"]):
            return f"shards[{n}].samples differs from its sources' samples"
    counts = manifest.get("counts")
    expected = {"sources": len(source_indices), "bad": len(manifest["bad_files"]),
                "good": len(source_indices) - len(manifest["bad_files"]),
                "samples": sum(e["samples"] for e in manifest["shards"])}
    if not isinstance(counts, dict) or any(counts.get(k) != v for k, v in expected.items()):
        return "counts differ from its sources and shards"
    return ""


def shard_problem(part_dir: Path, entry: dict) -> str:
    """Why a recorded shard file cannot be used ("" when size and digest match)."""
    if not entry.get("samples"):
        return ""
    path = shard_file(part_dir, entry["file"])
    if path is None:
        return "resolves outside the part folder (a link)"
    if not path.is_file():
        return "missing"
    if path.stat().st_size != entry.get("bytes"):
        return f"size {path.stat().st_size} bytes, manifest says {entry.get('bytes')}"
    if file_digest(path) != entry.get("digest"):
        return "content digest differs from the manifest (corrupt)"
    return ""


def _shard_entry(result: ShardResult) -> dict:
    return {"file": result.file, "samples": result.samples, "bytes": result.bytes, "digest": result.digest,
            "source_indices": result.source_indices, "agents_cut": result.agents_cut,
            "lanes_cut": result.lanes_cut}


def build_manifest(settings: dict, part: tuple[int, int], data_root: Optional[str],
                   part_sources: list[tuple[int, Source]],
              results: dict[str, ShardResult], seconds: float) -> dict:
    ordered = sorted(results.values(), key=lambda r: r.file)
    per_source = {g: c for r in ordered for g, c in zip(r.source_indices, r.per_source, strict=True)}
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
        "settings_hash": settings_hash(settings),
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


def result_from_entry(entry: dict, manifest: dict) -> ShardResult:
    """A built shard as recorded in a manifest (so a partial rebuild keeps the other shards)."""
    indices = list(entry["source_indices"])
    by_index = {s["index"]: s["samples"] for s in manifest["sources"]}
    names = {s["index"]: s["name"] for s in manifest["sources"]}
    bad = [b for b in manifest["bad_files"] if b["source"] in {names[i] for i in indices}]
    return ShardResult(file=entry["file"], source_indices=indices, samples=entry["samples"], bytes=entry["bytes"],
                        digest=entry["digest"], per_source=[by_index[i] for i in indices], bad=bad,
                        agents_cut=entry.get("agents_cut", 0), lanes_cut=entry.get("lanes_cut", 0))


def summary_of(dataset: str, split: str, key_dir: Path, part_dir: Path, part: tuple[int, int], manifest: dict,
             reused: bool, rebuilt: int, started: float) -> PrepareSummary:
    counts = manifest["counts"]
    return PrepareSummary(
        dataset=dataset, split=split, cache_dir=key_dir, part_dir=part_dir, manifest_path=part_dir / MANIFEST,
        part=part, sources=counts["sources"], good=counts["good"], bad=counts["bad"], samples=counts["samples"],
        shards=sum(1 for s in manifest["shards"] if s["samples"]), reused=reused, rebuilt_shards=rebuilt,
        bad_files=tuple(manifest["bad_files"]), seconds=time.perf_counter() - started,
    )
