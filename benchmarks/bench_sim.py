"""How fast the built-in procedural scenes are generated (a benchmark, not a test of behaviour).

    python -m pytest benchmarks/bench_sim.py            # pytest-benchmark: time per generate_scene
    python benchmarks/bench_sim.py --count 200          # ms/scene per stage + scene_summary aggregates

Each benchmark round draws a new seed, so the time is an average over layouts and agent counts.
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections import Counter

import numpy as np
import pytest

from lengthbench.data.scene import TrackCategory
from lengthbench.data.sim import SIM_AV1, SIM_AV2, generate_scene, scene_seed, scene_summary, simulate_scene
from lengthbench.data.sim import generate as sim  # the pipeline's stages are looked up here


@pytest.mark.parametrize("config", [SIM_AV2, SIM_AV1], ids=["av2-110-steps", "av1-50-steps"])
def test_generate_scene(benchmark, config):
    seeds = itertools.count()
    benchmark(lambda: generate_scene(scene_seed(0, next(seeds)), config))


def _stage_times(count: int, config) -> dict[str, float]:
    """CPU milliseconds per scene spent in each stage of the pipeline."""
    stages = ["build_road_map", "spawn_agents", "spawn_stationary", "stack_agents", "simulate", "observe_scene"]
    totals = dict.fromkeys(stages, 0.0)
    originals = {name: getattr(sim, name) for name in stages}

    def timed(name):
        def wrapper(*args, **kwargs):
            start = time.process_time()
            try:
                return originals[name](*args, **kwargs)
            finally:
                totals[name] += time.process_time() - start
        return wrapper

    try:
        for name in stages:
            setattr(sim, name, timed(name))
        start = time.process_time()
        for index in range(count):
            generate_scene(scene_seed(1, index), config)
        totals["total"] = time.process_time() - start
    finally:
        for name, original in originals.items():
            setattr(sim, name, original)
    return {name: 1000.0 * value / count for name, value in totals.items()}


def _summaries(count: int, config) -> None:
    """Per-scene aggregates (mean, p10, median, p90) and pooled track / speed statistics, as
    ``lengthbench data stats`` shows them beside the real AV2 sample."""
    keys = ("num_tracks", "num_lanes", "num_bike_lanes", "median_track_length", "focal_mean_speed", "focal_max_speed",
            "focal_accel_std")
    values = {key: [] for key in keys}
    maneuvers: Counter = Counter()
    layouts: Counter = Counter()
    categories: Counter = Counter()
    types: Counter = Counter()
    lengths, focal_speed, ego_speed = [], [], []
    for index in range(count):
        result = simulate_scene(scene_seed(2, index), config)
        summary = scene_summary(result.scene)
        for key in keys:
            values[key].append(summary[key])
        maneuvers.update(result.focal_maneuvers)
        layouts[result.layout] += 1
        for track in result.scene.tracks:
            categories[TrackCategory(track.category).name.lower()] += 1
            types[track.object_type] += 1
            lengths.append(int(track.valid.sum()))
        focal_speed.append(np.linalg.norm(result.scene.focal_track.velocities, axis=1))
        ego_speed.append(np.linalg.norm(result.scene.track(result.ego_track_id).velocities, axis=1))
    for key, column in values.items():
        column = np.asarray(column)
        print(f"  {key:22s} mean {column.mean():7.2f}  p10 {np.percentile(column, 10):7.2f}  "
              f"median {np.median(column):7.2f}  p90 {np.percentile(column, 90):7.2f}")
    focal, ego, total = np.concatenate(focal_speed), np.concatenate(ego_speed), sum(categories.values())
    print(f"  all tracks: median length {np.median(lengths):.1f} steps, covering every step "
          f"{np.mean(np.asarray(lengths) == config.num_steps):.0%}; focal speed (every step) mean {focal.mean():.2f} "
          f"median {np.median(focal):.2f}; ego speed mean {ego.mean():.2f}")
    print("  categories", {k: round(v / total, 2) for k, v in sorted(categories.items())})
    print("  types     ", {k: round(v / total, 2) for k, v in sorted(types.items())})
    print("  layouts   ", {k: round(v / count, 2) for k, v in sorted(layouts.items())})
    print("  focal does", {k: round(v / count, 2) for k, v in sorted(maneuvers.items())})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=200, help="scenes per preset (default 200)")
    args = parser.parse_args()
    for name, config in (("av2", SIM_AV2), ("av1", SIM_AV1)):
        times = _stage_times(args.count, config)
        print(f"{name}: {times['total']:.1f} ms/scene (CPU) — " +
              ", ".join(f"{k} {v:.1f}" for k, v in times.items() if k != "total"))
        _summaries(args.count, config)


if __name__ == "__main__":
    main()
