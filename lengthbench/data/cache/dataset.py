"""The cached Samples of a split: ``load_split`` (preparing what is missing) and ``CachedSplit``.

``load_split`` merges the parts of one complete ``of-N`` set (preparing any missing part here)
and serves Samples by indexing the stacked shard tensors, which are memory-mapped
(``torch.load(weights_only=True, mmap=True)``): no pickled objects, no per-sample objects.

Every shard is checked when it is loaded (``shards.load_shard``: keys, dtypes, shapes, finite
values), once per open of the cache; a copy unpickled in a DataLoader worker re-maps the files
and re-checks keys, dtypes and shapes (no data pass: the opening process checked the values).
A file that fails is a ``DataError`` naming it; ``load_split`` rebuilds such a shard first.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from lengthbench.core.errors import DataError, UserError
from lengthbench.data.cache.keys import MANIFEST, Log, parse_part_name, settings_hash, shard_file
from lengthbench.data.cache.prepare import prepare_checked, resolve_job, stderr_log
from lengthbench.data.cache.shards import ShardLayout, load_shard
from lengthbench.data.features import FeatureConfig
from lengthbench.data.sample import META_KEYS, TENSOR_KEYS

__all__ = ["CachedSplit", "split_identity", "load_split", "sample_identities"]


def sample_identities(names: np.ndarray, source_index: np.ndarray, window_end: np.ndarray) -> np.ndarray:
    """``[S]`` str: each sample's scenario id where the split holds it once, else
    ``"<id>#<source index>"`` (and ``"@<window end>"`` when one source gives several windows).

    Runs are paired scene by scene through these ids (per-sample files, ``reporting.statistics``),
    so they must be unique. A real dataset names each scene once (its folder or file name); the
    procedural AV1 names are random 31-bit integers, which repeat by chance (about 0.6 % of
    5,000-scene splits, near certainly at 100,000 scenes). The source index is the scene's place
    in its split (its stream index for procedural data), so a repeat gets the same identity in
    every run on that split, and a name seen once keeps its plain id.
    """
    ids = np.asarray(names, dtype=str)
    for mark, values in (("#", source_index), ("@", window_end)):
        _, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
        repeated = counts[inverse] > 1
        if not repeated.any():
            break
        ids = np.where(repeated, np.char.add(np.char.add(ids, mark), np.asarray(values).astype(str)), ids)
    return ids


class CachedSplit(Dataset):
    """A map-style Dataset of Samples over the stacked tensors of a cache's shard files.

    Items are Sample dicts (``sample.py``'s keys plus ``scenario_id``/``city``), ordered by source
    index, then window end — so a merged ``--shard`` set equals a full prepare. Shards are
    memory-mapped lazily (also after pickling into DataLoader workers).

    Attributes:
        source_index: ``[S]`` int64, the source each sample came from.
        window_end: ``[S]`` int64, each sample's window end step.
        sample_ids: ``[S]`` str, each sample's identity for pairing runs scene by scene
            (``sample_identities``): its scenario id, made unique where the split repeats one.
        manifests: the part manifests merged.

    ``shards``: payloads already loaded and checked (``{path: payload}``, from ``load_split``);
    every other shard file is loaded and checked here. A shard name that is not the cache's own
    (``shard-NNNNN.pt`` inside its part folder) or a shard that fails its check is a
    ``DataError`` naming the file.
    """

    def __init__(self, part_dirs: Sequence[Path], manifests: Sequence[dict],
                 shards: Optional[Mapping[Path, dict]] = None) -> None:
        self.part_dirs = [Path(p) for p in part_dirs]
        self.manifests = list(manifests)
        self.files: list[Path] = []
        self._layouts: list[ShardLayout] = []
        for part_dir, manifest in zip(self.part_dirs, self.manifests, strict=True):
            for entry in manifest["shards"]:
                if not entry["samples"]:
                    continue
                path = shard_file(part_dir, entry["file"])
                if path is None:
                    raise DataError(part_dir / MANIFEST, f"shard file {entry['file']!r} is not a shard of this cache "
                                    "(shard-NNNNN.pt inside the part folder); prepare the split again to rebuild it")
                try:
                    layout = ShardLayout.of(manifest["settings"], entry)
                except (KeyError, TypeError, ValueError) as error:
                    raise DataError(part_dir / MANIFEST, f"malformed manifest ({type(error).__name__}: {error}); "
                                    "prepare the split again to rebuild it") from None
                self.files.append(path)
                self._layouts.append(layout)
        self.settings = self.manifests[0]["settings"] if self.manifests else {}
        self._preloaded = dict(shards or {})
        self._check_values = True
        self._shards: Optional[list[dict]] = None
        index_parts, window_parts, shard_ids, rows, names = [], [], [], [], []
        for shard_id, shard in enumerate(self._load()):
            count = int(shard["source_index"].shape[0])
            names.extend(str(name) for name in shard["scenario_id"])
            index_parts.append(shard["source_index"].clone())
            window_parts.append(shard["window_end"].clone())
            shard_ids.append(np.full(count, shard_id, dtype=np.int32))
            rows.append(np.arange(count, dtype=np.int64))
        if not index_parts:
            where = self.part_dirs[0].parent if self.part_dirs else "these parts"
            raise UserError(f"the cache at {where} holds no usable samples "
                            "(every source was skipped; see the manifest's bad_files)")
        source_index = torch.cat(index_parts)
        window_end = torch.cat(window_parts)
        order = np.lexsort((window_end.numpy(), source_index.numpy()))
        self.source_index = source_index[order]
        self.window_end = window_end[order]
        self._shard_of = np.concatenate(shard_ids)[order]
        self._row_of = np.concatenate(rows)[order]
        self.sample_ids = sample_identities(np.asarray(names, dtype=str)[order], self.source_index.numpy(),
                                            self.window_end.numpy())

    def _load(self) -> list[dict]:
        if self._shards is None:
            shards = []
            for path, layout in zip(self.files, self._layouts, strict=True):
                if path in self._preloaded:
                    shards.append(self._preloaded[path])
                    continue
                try:
                    shards.append(load_shard(path, layout, values=self._check_values))
                except DataError as error:
                    raise DataError(path, f"{error.reason}; load the split again (load_split or "
                                    "`lengthbench data prepare`) to rebuild this shard") from None
            self._shards, self._preloaded = shards, {}
        return self._shards

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_shards"] = None  # re-mapped in the receiving process
        state["_preloaded"] = {}
        state["_check_values"] = False  # checked where the split was opened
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
        part = parse_part_name(path.name)
        if part is not None and (path / MANIFEST).is_file():
            found.setdefault(part[1], []).append(part[0])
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
    job = resolve_job(dataset_name, split, data_root, None, feature_config, windows, size)
    keep = ("sources", "feature_config", "feature_version", "window_ends")
    return {"cache_key": settings_hash(job.settings), **{k: job.settings[k] for k in keep}}


def load_split(dataset_name: str, split: str, data_root: Optional[os.PathLike | str] = None,
               cache_dir: Optional[os.PathLike | str] = None, windows: str = "end", size: Optional[int] = None,
               feature_config: Optional[FeatureConfig] = None, workers: int = 1,
               log: Optional[Log] = stderr_log) -> CachedSplit:
    """The cached Samples of a split, preparing whatever is missing, stale or corrupt first.

    Parts made by ``--shard i/N`` jobs are merged when their set is complete; missing parts of a
    started set are prepared here. Items are ordered by source, then window end.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"workers must be a positive integer, got {workers!r}")
    job = resolve_job(dataset_name, split, data_root, cache_dir, feature_config, windows, size)
    count = _choose_part_count(job.key_dir)
    quiet = log or (lambda message: None)
    prepared = [prepare_checked(job, (i, count), workers, quiet) for i in range(count)]
    loaded = {path: payload for _, _, shards in prepared for path, payload in shards.items()}
    return CachedSplit([s.part_dir for s, _, _ in prepared], [m for _, m, _ in prepared], loaded)
