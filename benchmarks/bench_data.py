"""Data-path speed: training DataLoader throughput over the cache, cache opening, sim scenes.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_data.py --benchmark-enable -s -p no:cacheprovider

Target: ≥ 2,000 samples/s per core from the cache (one process, ``num_workers=0``, shuffled,
``collate`` included); the timed test prints samples/s and its ratio to the target. The
real-scenario preprocessing benchmarks (Scene → Sample vs the av2 API's load) are in
``bench_preprocess.py``. Rounds are few so the suite stays quick.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from _bench import report, skip_unless_timing, timed_only
from torch.utils.data import DataLoader

from lengthbench.data import datasets
from lengthbench.data.cache import load_split
from lengthbench.data.features import extract_sample
from lengthbench.data.sample import TENSOR_KEYS, collate
from lengthbench.data.scene import LaneSegment, Scene, Track, TrackCategory

LOADER_SAMPLES = 512
BATCH = 32
TARGET_PER_CORE = 2000


def _toy_scene(index: int) -> Scene:
    """A busy AV2-timed scene (40 tracks, 80 lanes): the loader's speed does not depend on the
    content, and generating 512 sim scenes would take most of a minute."""
    rng = np.random.default_rng(index)
    steps = 110
    time_s = np.arange(steps)[:, None] / 10.0
    tracks = []
    for i in range(40):
        velocity = rng.normal(0, 5, size=2) if i else np.array([8.0, 0.5])
        start = rng.uniform(-60, 60, size=2) if i else np.array([-40.0, 0.0])
        valid = np.ones(steps, bool) if i % 3 == 0 else (np.arange(steps) >= rng.integers(0, 40))
        tracks.append(Track(
            track_id="focal" if i == 0 else f"t{i}", object_type="vehicle" if i % 4 else "pedestrian",
            category=TrackCategory.FOCAL_TRACK if i == 0 else TrackCategory.TRACK_FRAGMENT,
            positions=np.where(valid[:, None], start + time_s * velocity, 0.0),
            headings=np.where(valid, math.atan2(velocity[1], velocity[0]), 0.0),
            velocities=np.where(valid[:, None], np.broadcast_to(velocity, (steps, 2)), 0.0), valid=valid,
        ))
    lanes = []
    for j in range(80):
        start = rng.uniform(-150, 150, size=2)
        lanes.append(LaneSegment(id=j, centerline=start + np.cumsum(rng.normal(2, 1, size=(10, 2)), axis=0)))
    return Scene(f"toy-{index}", "toy", steps, tuple(tracks), "focal", tuple(lanes))


def _toy_split(cache, size: int):
    patch = pytest.MonkeyPatch()
    patch.setattr(datasets, "load_source", lambda source: _toy_scene(source.index))
    try:
        return load_split("sim-av2", "val", cache_dir=cache, size=size, log=None)
    finally:
        patch.undo()


@pytest.fixture(scope="module")
def cached_split(tmp_path_factory, request):
    skip_unless_timing(request.config)
    return _toy_split(tmp_path_factory.mktemp("bench-cache"), LOADER_SAMPLES)


def _epoch(dataset, batch_size: int = BATCH) -> int:
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, collate_fn=collate, num_workers=0)
    return sum(int(batch["agent_mask"].shape[0]) for batch in loader)


def test_loader_yields_every_sample_once(tmp_path) -> None:
    """Correctness (default suite): a shuffled epoch over a small cache gives each sample once, collated."""
    split = _toy_split(tmp_path, 20)
    loader = DataLoader(split, batch_size=8, shuffle=True, collate_fn=collate, num_workers=0)
    batches = list(loader)
    assert [b["agent_hist_pos"].shape[0] for b in batches] == [8, 8, 4]
    assert sorted(sid for b in batches for sid in b["scenario_id"]) == sorted(f"toy-{i}" for i in range(20))
    assert all(key in batches[0] for key in TENSOR_KEYS)
    first = next(s for s in (split[i] for i in range(len(split))) if s["scenario_id"] == batches[0]["scenario_id"][0])
    real = int(first["agent_mask"].sum())
    torch.testing.assert_close(batches[0]["agent_hist_pos"][0, :real], first["agent_hist_pos"][:real])


def test_loader_samples_per_second(benchmark, cached_split):
    """Timed: one process (one core), shuffled DataLoader epochs with ``collate``."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    count = benchmark.pedantic(_epoch, args=(cached_split,), rounds=3, iterations=1, warmup_rounds=1)
    assert count == len(cached_split)
    times = []
    for _ in range(5):
        start = time.perf_counter()
        _epoch(cached_split)
        times.append(time.perf_counter() - start)
    rate = count / sorted(times)[len(times) // 2]
    benchmark.extra_info["samples_per_s_one_core"] = round(rate)
    report(benchmark, f"cached DataLoader + collate, batch {BATCH}, 1 core: {rate:,.0f} samples/s "
                      f"(samples/s over the target)", rate / TARGET_PER_CORE,
           f">= 1 ({TARGET_PER_CORE:,} samples/s per core)",
           rate >= TARGET_PER_CORE)


def test_cache_open_time(benchmark, cached_split):
    """Opening a prepared split again: manifest check + shard digests + memory maps."""
    cache_dir = cached_split.part_dirs[0].parents[3]
    patch = pytest.MonkeyPatch()
    patch.setattr(datasets, "load_source", lambda source: _toy_scene(source.index))
    try:
        benchmark.pedantic(load_split, args=("sim-av2", "val"),
                           kwargs=dict(cache_dir=cache_dir, size=LOADER_SAMPLES, log=None), rounds=3, iterations=1)
    finally:
        patch.undo()


def test_sim_scene_to_sample(benchmark):
    """Generating one built-in scene (sim-av2) and extracting its Sample: the prepare cost per scene."""
    pytest.importorskip("lengthbench.data.sim.generate")
    spec = datasets.get_dataset("sim-av2")
    source = spec.sources("val", size=1)[0]

    def make():
        return extract_sample(datasets.load_source(source), spec.protocol, spec.feature_config)

    benchmark.pedantic(make, rounds=3, iterations=1)
