"""Where the probe's focal histories come from: the feature cache, or scenes generated with mechanisms off.

- Default: the normal cached path (``lengthbench.data.cache.load_split``, preparing what is
  missing), so real AV2/AV1 files (``--data-root``) and the built-in datasets work alike; the
  data identity is the cache's ``split_identity``.
- ``--sim-off MECH[,MECH...]`` (built-in datasets only): scene i of a split is
  ``generate_scene(scene_seed(split_seed, i), config.without(*mechanisms))`` — the same seeds as
  the dataset's own scenes, so the two runs differ only in the switched-off mechanisms — and is
  turned into a Sample by the cache's feature code (``extract_sample``); nothing is written to
  the cache. The generator's switches are ``lengthbench.data.sim.config.MECHANISMS`` and
  ``SimConfig.without``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Final, Optional, Sequence

import numpy as np
import torch

from lengthbench.core.errors import UserError
from lengthbench.data.datasets import DatasetSpec, Source
from lengthbench.data.probe.features import FocalHistory

__all__ = ["ALL_MECHANISMS", "available_mechanisms", "parse_sim_off", "load_histories"]

ALL_MECHANISMS: Final = "all"  # --sim-off all: every mechanism off
_FOCAL_KEYS: Final = ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading", "agent_hist_valid", "agent_fut_pos",
                      "agent_fut_valid")
_CHUNK: Final = 64  # scenes per task of the process pool


def available_mechanisms() -> Optional[tuple[str, ...]]:
    """The generator's switchable mechanisms (``sim.config.MECHANISMS``), or None if it has none yet."""
    from lengthbench.data.sim import config as sim_config

    names = getattr(sim_config, "MECHANISMS", None)
    return tuple(names) if names is not None else None


def parse_sim_off(text: Optional[str], spec: DatasetSpec) -> tuple[str, ...]:
    """``"a,b"`` / ``"all"`` → the mechanism names, sorted in the generator's order; ``()`` for none.

    Raises:
        UserError: a real dataset, a generator without switches, an empty list or an unknown name.
    """
    if text is None:
        return ()
    if spec.kind != "sim":
        raise UserError(f"--sim-off switches generator mechanisms, which only the built-in datasets have "
                        f"(sim-av2, sim-av1); dataset {spec.name} is real data: drop --sim-off")
    known = available_mechanisms()
    if known is None:
        raise UserError("--sim-off: this generator has no switchable mechanisms yet "
                        "(lengthbench.data.sim.config.MECHANISMS is missing); update lengthbench or drop --sim-off")
    names = [part.strip() for part in text.split(",") if part.strip()]
    choices = f"choose from {', '.join(known)}, or {ALL_MECHANISMS}"
    if not names:
        raise UserError(f"--sim-off: no mechanism given; {choices}")
    if ALL_MECHANISMS in names:
        return known
    unknown = [name for name in names if name not in known]
    if unknown:
        raise UserError(f"--sim-off: unknown mechanism {unknown[0]!r}; {choices}")
    return tuple(name for name in known if name in names)


def _sim_config(spec: DatasetSpec, mechanisms: Sequence[str]):
    from lengthbench.data.sim import get_sim_config

    try:
        return get_sim_config(spec.name.removeprefix("sim-")).without(*mechanisms)
    except ValueError as error:
        raise UserError(f"--sim-off: {error}") from None


def _config_digest(config) -> str:
    text = json.dumps(dataclasses.asdict(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _focal_samples(task: tuple) -> list[dict]:
    """The focal slots of a chunk of generated scenes (top level: runs in a process pool)."""
    from lengthbench.data.features import extract_sample
    from lengthbench.data.sim import generate_scene, scene_seed

    sources, config, protocol, feature_config = task
    out = []
    for source in sources:
        sample = extract_sample(generate_scene(scene_seed(source.seed, source.index), config), protocol,
                                feature_config)
        focal = {key: sample[key][:1] for key in _FOCAL_KEYS} | {"kinematics_derived": sample["kinematics_derived"]}
        # numpy copies across the process boundary: torch would share each tensor through a file
        # descriptor (thousands of them exhaust the limit) and a [:1] view would carry its whole storage
        out.append({key: value.numpy().copy() if torch.is_tensor(value) else value for key, value in focal.items()})
    return out


def _as_tensors(focal: dict) -> dict:
    return {key: torch.from_numpy(value) if isinstance(value, np.ndarray) else value for key, value in focal.items()}


def _generated(spec: DatasetSpec, split: str, size: Optional[int], mechanisms: Sequence[str],
               workers: int) -> tuple[FocalHistory, dict]:
    from lengthbench.data.features import FEATURE_VERSION
    from lengthbench.data.sim import GENERATOR_VERSION

    config = _sim_config(spec, mechanisms)
    sources: list[Source] = spec.sources(split, None, size)
    tasks = [(tuple(sources[i:i + _CHUNK]), config, spec.protocol, spec.feature_config)
             for i in range(0, len(sources), _CHUNK)]
    if workers > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            chunks = list(pool.map(_focal_samples, tasks))
    else:
        chunks = [_focal_samples(task) for task in tasks]
    history = FocalHistory.from_samples(_as_tensors(sample) for chunk in chunks for sample in chunk)
    identity = {"kind": "sim", "seed": spec.seed(split), "count": len(sources),
                "generator": f"v{GENERATOR_VERSION}-{_config_digest(config)}", "sim_off": list(mechanisms),
                "feature_config": spec.feature_config.to_dict(), "feature_version": FEATURE_VERSION}
    return history, identity


def _cached(spec: DatasetSpec, split: str, size: Optional[int], data_root, cache_dir, workers: int,
            log: Optional[Callable[[str], None]]) -> tuple[FocalHistory, dict]:
    from lengthbench.data.cache import load_split, split_identity

    data = load_split(spec.name, split, data_root=data_root, cache_dir=cache_dir, size=size, workers=workers,
                      log=log)
    history = FocalHistory.from_samples(data[i] for i in range(len(data)))
    return history, split_identity(spec.name, split, data_root=data_root, size=size)


def load_histories(spec: DatasetSpec, split: str, size: Optional[int] = None,
                   data_root: Optional[os.PathLike | str] = None, cache_dir: Optional[os.PathLike | str] = None,
                   sim_off: Sequence[str] = (), workers: int = 1,
                   log: Optional[Callable[[str], None]] = None) -> tuple[FocalHistory, dict]:
    """The focal histories of a split (first ``size`` scenes) and what identifies them.

    Args:
        sim_off: mechanism names (``parse_sim_off``); non-empty: generate, do not read the cache.
        workers: processes to prepare the cache / generate the scenes.
    Returns:
        ``(history, identity)``; ``history`` holds every sample the cache kept (real data: the files
        that read), ``identity`` a JSON-ready dict.
    """
    if sim_off:
        return _generated(spec, split, size, sim_off, workers)
    return _cached(spec, split, size, data_root, cache_dir, workers, log)
