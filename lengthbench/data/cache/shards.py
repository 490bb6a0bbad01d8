"""Shard files: building them (load or generate each source, extract its Samples, stack, write) and
reading them back (``load_shard``: a plain-tensor load and a check of what it holds).

Building runs in this process or in a process pool (forkserver where available); a source whose
file is corrupt or incomplete (``DataError``) is recorded in the shard's result and skipped.

Reading never trusts the file: ``torch.load(weights_only=True, mmap=True)`` (no pickled objects
run), then ``check_shard``: exactly the keys ``_stack`` writes, each tensor with the dtype
``sample.py`` documents and the shape the settings imply (``[S, N, T_obs, 2]`` …), the metadata
as lists of strings, finite floats, category codes in range, and sources and window ends that
the manifest lists. Any failure is one ``DataError`` naming the file (and the key).
"""

from __future__ import annotations

import io
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Final, Iterator, Optional

import torch
from tqdm import tqdm

from lengthbench.core.errors import DataError
from lengthbench.core.io import atomic_write_bytes
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.data import datasets as _datasets
from lengthbench.data.cache.keys import SCHEMA_VERSION, digest, one_line
from lengthbench.data.datasets import Source
from lengthbench.data.features import FeatureConfig, SceneArrays, extract_with_info
from lengthbench.data.sample import AGENT_TYPE_IDS, LANE_TYPE_IDS, META_KEYS, TENSOR_KEYS
from lengthbench.data.scene import TrackCategory

__all__ = ["ShardTask", "ShardResult", "ShardLayout", "run_tasks", "check_shard", "load_shard"]

_EXTRA_KEYS: Final = ("source_index", "window_end")

# What ``_stack`` writes: key → (dtype, shape after the sample dimension). Names are ShardLayout
# fields; the dtypes are sample.py's.
_LAYOUT: Final = {
    "agent_hist_pos": (torch.float32, ("agents", "t_obs", 2)),
    "agent_hist_heading": (torch.float32, ("agents", "t_obs")),
    "agent_hist_vel": (torch.float32, ("agents", "t_obs", 2)),
    "agent_hist_valid": (torch.bool, ("agents", "t_obs")),
    "agent_fut_pos": (torch.float32, ("agents", "t_fut", 2)),
    "agent_fut_valid": (torch.bool, ("agents", "t_fut")),
    "agent_type": (torch.int64, ("agents",)),
    "agent_category": (torch.int64, ("agents",)),
    "agent_mask": (torch.bool, ("agents",)),
    "lane_points": (torch.float32, ("lanes", "points", 2)),
    "lane_valid": (torch.bool, ("lanes", "points")),
    "lane_mask": (torch.bool, ("lanes",)),
    "lane_type": (torch.int64, ("lanes",)),
    "lane_intersection": (torch.bool, ("lanes",)),
    "origin": (torch.float64, (2,)),
    "theta": (torch.float64, ()),
    "kinematics_derived": (torch.bool, ()),
    "source_index": (torch.int64, ()),
    "window_end": (torch.int64, ()),
}
assert tuple(_LAYOUT) == TENSOR_KEYS + _EXTRA_KEYS, "the shard layout must list every Sample tensor"
_SHARD_KEYS: Final = frozenset(_LAYOUT) | frozenset(META_KEYS) | {"schema_version"}
_DIM_LABELS: Final = {"agents": "N", "t_obs": "T_obs", "t_fut": "T_fut", "lanes": "M", "points": "P"}
# Codes that index embeddings downstream: the largest legal value of each (padding is 0).
_CODE_MAX: Final = {"agent_type": max(AGENT_TYPE_IDS.values()), "agent_category": int(max(TrackCategory)),
                    "lane_type": max(LANE_TYPE_IDS.values())}


@dataclass(frozen=True)
class ShardLayout:
    """The shapes a shard of one setting must have, and what its manifest entry says it holds.

    Attributes:
        agents, t_obs, t_fut, lanes, points: N, T_obs, T_fut, M, P.
        samples: S, the rows the manifest recorded (None: any).
        sources: the global source indices the shard covers (empty: not checked).
        ends: the window ends of the setting (empty: not checked).
    """

    agents: int
    t_obs: int
    t_fut: int
    lanes: int
    points: int
    samples: Optional[int] = None
    sources: tuple[int, ...] = ()
    ends: tuple[int, ...] = ()

    @classmethod
    def of(cls, settings: dict, entry: Optional[dict] = None) -> "ShardLayout":
        """The layout a cache setting implies (``settings`` as ``keys.split_settings`` makes them),
        narrowed to one manifest ``entry`` when given. KeyError/TypeError/ValueError when the
        settings lack what it needs."""
        config, protocol = settings["feature_config"], settings["protocol"]
        sizes = [config["max_agents"], protocol["t_obs"], protocol["t_fut"], config["max_lanes"],
                 config["lane_points"]]
        if not all(type(v) is int and v > 0 for v in sizes):
            raise ValueError(f"sizes {sizes} are not positive integers")
        ends = tuple(int(v) for v in settings.get("window_ends", ()))
        if entry is None:
            return cls(*sizes, ends=ends)
        return cls(*sizes, samples=int(entry["samples"]), sources=tuple(int(v) for v in entry["source_indices"]),
                   ends=ends)


def _describe(value: Any) -> str:
    return repr(value) if len(repr(value)) <= 40 else repr(value)[:39] + "…"


def check_shard(payload: Any, path: Path | str, layout: ShardLayout, values: bool = True) -> dict:
    """``payload`` (what ``torch.load`` gave for the shard at ``path``) as a dict, or a ``DataError``
    naming the file and the key at fault.

    Always checked (no data read): the keys, the schema version, every tensor's type, layout,
    dtype and shape (``[S, ...]`` as ``layout`` implies), the metadata lists. With ``values``
    (one vectorised pass): finite float tensors, category codes in range, source indices and
    window ends the manifest lists.
    """
    if not isinstance(payload, dict):
        raise DataError(path, f"holds a {type(payload).__name__}, not the dict of tensors a shard holds")
    strange = [k for k in payload if not isinstance(k, str) or k not in _SHARD_KEYS]
    if strange:
        raise DataError(path, f"unexpected key {_describe(strange[0])} (not a shard of this cache)")
    missing = [k for k in (*_LAYOUT, *META_KEYS, "schema_version") if k not in payload]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise DataError(path, f"key {missing[0]!r} is missing{more}")
    version = payload["schema_version"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DataError(path, f"key 'schema_version': {_describe(version)}, expected {SCHEMA_VERSION}")
    count = layout.samples
    if count is None:
        first = payload["source_index"]
        count = int(first.shape[0]) if isinstance(first, torch.Tensor) and first.dim() == 1 else -1
    for key, (dtype, dims) in _LAYOUT.items():
        tensor = payload[key]
        if not isinstance(tensor, torch.Tensor):
            raise DataError(path, f"key {key!r}: a {type(tensor).__name__}, not a tensor")
        if tensor.layout != torch.strided or tensor.dtype != dtype:
            kind = tensor.dtype if tensor.layout == torch.strided else tensor.layout
            raise DataError(path, f"key {key!r}: {kind}, expected {dtype}")
        want = (count, *(getattr(layout, d) if isinstance(d, str) else d for d in dims))
        if tuple(tensor.shape) != want:
            names = ", ".join([f"S={count}"] + [f"{_DIM_LABELS[d]}={getattr(layout, d)}" if isinstance(d, str)
                                                  else str(d) for d in dims])
            raise DataError(path, f"key {key!r}: shape {list(tensor.shape)}, expected [{names}]")
    for key in META_KEYS:
        items = payload[key]
        if not isinstance(items, list) or len(items) != count or not all(type(v) is str for v in items):
            raise DataError(path, f"key {key!r}: expected a list of {count} strings")
    if values:
        _check_values(payload, path, layout)
    return dict(payload)


def _check_values(payload: dict, path: Path | str, layout: ShardLayout) -> None:
    for key, (dtype, _) in _LAYOUT.items():
        tensor = payload[key]
        if dtype.is_floating_point and not bool(torch.isfinite(tensor).all()):
            row = int((~torch.isfinite(tensor)).reshape(tensor.shape[0], -1).any(dim=1).nonzero()[0, 0])
            raise DataError(path, f"key {key!r}: non-finite values (NaN or inf), first in sample row {row}")
    for key, top in _CODE_MAX.items():
        tensor = payload[key]
        if tensor.numel() and not (int(tensor.min()) >= 0 and int(tensor.max()) <= top):
            raise DataError(path, f"key {key!r}: codes outside 0..{top} ({int(tensor.min())}..{int(tensor.max())})")
    for key, allowed in (("source_index", layout.sources), ("window_end", layout.ends)):
        tensor = payload[key]
        if allowed and tensor.numel() and not bool(torch.isin(tensor, torch.tensor(allowed, dtype=torch.int64)).all()):
            what = "sources" if key == "source_index" else "window ends"
            raise DataError(path, f"key {key!r}: values outside the {what} the manifest lists for this shard")


def load_shard(path: Path, layout: ShardLayout, values: bool = True) -> dict:
    """The checked payload of a shard file (memory-mapped plain tensors); ``DataError`` naming the
    file for anything else: garbage, a pickled object ``weights_only`` refuses (it is not run), a
    wrong key, dtype or shape, non-finite values (see ``check_shard``)."""
    try:
        with open(path, "rb") as handle:
            if handle.read(4) != b"PK\x03\x04":  # torch.save's zip format, the only one written here
                raise DataError(path, "is not a readable tensor file (not a zip archive: garbage, cut short "
                                      "or another format)")
        payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except DataError:
        raise
    except pickle.UnpicklingError:
        raise DataError(path, "holds pickled objects a plain-tensor load refuses (UnpicklingError; "
                              "nothing in it was run)") from None
    except OSError as error:
        raise DataError(path, f"cannot be read ({one_line(error)})") from None
    except Exception as error:  # noqa: BLE001 - whatever a malformed file makes torch raise
        raise DataError(path, f"is not a readable tensor file ({type(error).__name__}: {one_line(error)})") from None
    return check_shard(payload, path, layout, values)


@dataclass(frozen=True)
class ShardTask:
    """One shard to build: its file and the (global index, source) pairs it covers."""

    part_dir: str
    file: str
    sources: tuple[tuple[int, Source], ...]
    protocol: TruncationProtocol
    config: FeatureConfig
    ends: tuple[int, ...]


@dataclass
class ShardResult:
    file: str
    source_indices: list[int]
    samples: int = 0
    bytes: int = 0
    digest: str = ""
    per_source: list[int] = field(default_factory=list)
    bad: list[dict] = field(default_factory=list)
    agents_cut: int = 0
    lanes_cut: int = 0


def _source_samples(source: Source, task: ShardTask) -> tuple[list[dict], int, int]:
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


def _build_shard(task: ShardTask) -> ShardResult:
    """Load, extract and write one shard; DataError sources are recorded and skipped."""
    result = ShardResult(file=task.file, source_indices=[g for g, _ in task.sources])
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
        atomic_write_bytes(Path(task.part_dir) / task.file, data)
        result.samples, result.bytes, result.digest = len(samples), len(data), digest(data)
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
                                        "lengthbench.data.av1", "lengthbench.data.sim"])
        return context
    return get_context("spawn")


def run_tasks(tasks: list[ShardTask], workers: int, desc: str) -> Iterator[ShardResult]:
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
