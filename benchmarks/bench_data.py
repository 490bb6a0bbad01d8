"""Data-path speed: DataLoader throughput over the cache, Scene → Sample time per scenario.

Run ``python -m pytest benchmarks/bench_data.py --benchmark-only`` (``-s`` shows the samples/s
lines). Targets: ≥ 2,000 samples/s per core from the cache; extraction well under the av2 API's
own load of a scenario (parquet + map JSON). Rounds are few so the suite stays quick in CI.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from lengthbench.data import datasets
from lengthbench.data.cache import load_split
from lengthbench.data.features import FeatureConfig, extract_sample, sample_windows
from lengthbench.data.sample import collate
from lengthbench.data.scene import LaneSegment, Scene, Track, TrackCategory
from lengthbench.protocol import AV2

LOADER_SAMPLES = 512
BATCH = 32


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


@pytest.fixture(scope="module")
def cached_split(tmp_path_factory):
    cache = tmp_path_factory.mktemp("bench-cache")
    patch = pytest.MonkeyPatch()
    patch.setattr(datasets, "load_source", lambda source: _toy_scene(source.index))
    try:
        yield load_split("sim-av2", "val", cache_dir=cache, size=LOADER_SAMPLES, log=None)
    finally:
        patch.undo()


def _epoch(dataset) -> int:
    loader = DataLoader(dataset, batch_size=BATCH, shuffle=True, collate_fn=collate, num_workers=0)
    return sum(int(batch["agent_mask"].shape[0]) for batch in loader)


def test_loader_samples_per_second(benchmark, cached_split):
    """One process (one core): shuffled DataLoader epoch with ``collate``."""
    torch.set_num_threads(1)
    count = benchmark.pedantic(_epoch, args=(cached_split,), rounds=3, iterations=1, warmup_rounds=1)
    start = time.perf_counter()
    _epoch(cached_split)
    rate = count / (time.perf_counter() - start)
    benchmark.extra_info["samples_per_s_one_core"] = round(rate)
    print(f"\nDataLoader + collate, batch {BATCH}, 1 core: {rate:,.0f} samples/s")
    assert count == len(cached_split)


def _av2_sample_dir() -> Path:
    env = os.environ.get("LENGTHBENCH_AV2_SAMPLE")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "shared/data/av2-sample"
    dirs = sorted(p for p in root.glob("*/*") if p.is_dir()) if root.is_dir() else []
    if not dirs:
        pytest.skip(f"real AV2 sample not found at {root} (set LENGTHBENCH_AV2_SAMPLE)")
    return dirs[0]


@pytest.fixture(scope="module")
def real_scene():
    av2_reader = pytest.importorskip("lengthbench.data.av2")
    return av2_reader.read_av2_scene(_av2_sample_dir())


CONFIG = FeatureConfig(max_agents=64, max_lanes=256)


def test_extract_sample_real(benchmark, real_scene):
    """Scene → Sample (window ending at 50) on the real AV2 scenario."""
    benchmark.pedantic(extract_sample, args=(real_scene, AV2, CONFIG), rounds=50, iterations=1, warmup_rounds=2)
    start = time.perf_counter()
    for _ in range(20):
        extract_sample(real_scene, AV2, CONFIG)
    milliseconds = 1e3 * (time.perf_counter() - start) / 20
    benchmark.extra_info["ms_per_scenario"] = round(milliseconds, 3)
    print(f"\nScene → Sample on the real AV2 scenario: {milliseconds:.2f} ms")


def test_extract_all_ends_real(benchmark, real_scene):
    """Scene → 5 Samples (windows ending at 10..50) on the real AV2 scenario."""
    benchmark.pedantic(sample_windows, args=(real_scene, AV2, CONFIG, "all-ends"), rounds=20, iterations=1)


def test_av2_api_load_real(benchmark):
    """The av2 API's own load of the same scenario (parquet + map JSON), for comparison."""
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    folder = _av2_sample_dir()

    def load():
        load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
        ArgoverseStaticMap.from_json(folder / f"log_map_archive_{folder.name}.json")

    benchmark.pedantic(load, rounds=10, iterations=1, warmup_rounds=1)


def test_read_av2_scene_real(benchmark):
    """lengthbench's reader (av2 API + conversion to Scene) on the same scenario."""
    av2_reader = pytest.importorskip("lengthbench.data.av2")
    benchmark.pedantic(av2_reader.read_av2_scene, args=(_av2_sample_dir(),), rounds=10, iterations=1)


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
    pytest.importorskip("lengthbench.data.sim")
    spec = datasets.get_dataset("sim-av2")
    source = spec.sources("val", size=1)[0]

    def make():
        return extract_sample(datasets.load_source(source), spec.protocol, spec.feature_config)

    benchmark.pedantic(make, rounds=3, iterations=1)
