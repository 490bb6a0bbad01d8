"""Preprocessing: Scene → Sample per scenario vs the av2 API's own load of that scenario.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_preprocess.py --benchmark-enable -s -p no:cacheprovider

On the real AV2 scenario (``../shared/data/av2-sample``; skipped when absent), side by side:

- ``av2 load``: ``load_argoverse_scenario_parquet`` + ``ArgoverseStaticMap.from_json``, what any
  AV2 pipeline pays;
- ``read``: ``lengthbench.data.av2.read_av2_scene`` (that load + conversion to ``Scene``);
- ``extract``: ``extract_sample`` (Scene → Sample, the window ending at ``t_obs``).

Target: feature extraction adds at most the load time again, ``(read + extract) / av2 load ≤ 2``
(DeMo's extractor needs about 0.1–0.16 s per scenario per core, the av2 load about 0.03 s).
"""

from __future__ import annotations

import numpy as np
import pytest
from _bench import av2_sample_dir, interleaved, report, timed_only

from lengthbench.core.protocol import AV2
from lengthbench.data.features import FeatureConfig, extract_sample, sample_windows

CONFIG = FeatureConfig(max_agents=64, max_lanes=256)  # the real-AV2 feature config
TARGET = 2.0


@pytest.fixture(scope="module")
def scenario_dir():
    return av2_sample_dir()


@pytest.fixture(scope="module")
def real_scene(scenario_dir):
    av2_reader = pytest.importorskip("lengthbench.data.av2")
    return av2_reader.read_av2_scene(scenario_dir)


def _av2_load(folder) -> None:
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
    ArgoverseStaticMap.from_json(folder / f"log_map_archive_{folder.name}.json")


def test_real_scenario_to_sample(real_scene) -> None:
    """Correctness (default suite): focal in slot 0 at the origin, real agents and lanes, deterministic."""
    sample = extract_sample(real_scene, AV2, CONFIG)
    assert sample["agent_hist_pos"].shape == (CONFIG.max_agents, AV2.t_obs, 2)
    assert sample["lane_points"].shape[:2] == (CONFIG.max_lanes, 20)
    assert bool(sample["agent_hist_valid"][0, -1]) and float(sample["agent_hist_pos"][0, -1].abs().max()) < 1e-4
    assert int(sample["agent_mask"].sum()) > 1 and int(sample["lane_mask"].sum()) > 0
    again = extract_sample(real_scene, AV2, CONFIG)
    for key, value in sample.items():
        if hasattr(value, "numpy"):
            np.testing.assert_array_equal(value.numpy(), again[key].numpy(), err_msg=key)


def test_preprocess_vs_av2_load(benchmark, scenario_dir, real_scene) -> None:
    """Timed: av2 load, lengthbench read, extract_sample, side by side on the real scenario."""
    timed_only(benchmark)
    from lengthbench.data.av2 import read_av2_scene

    benchmark.pedantic(extract_sample, args=(real_scene, AV2, CONFIG), rounds=30, iterations=1, warmup_rounds=2)
    seconds = interleaved({"av2_load": lambda: _av2_load(scenario_dir),
                           "read": lambda: read_av2_scene(scenario_dir),
                           "extract": lambda: extract_sample(real_scene, AV2, CONFIG)}, rounds=15, warmup=2)
    ms = {k: 1e3 * v for k, v in seconds.wall.items()}
    ratio = (seconds["read"] + seconds["extract"]) / seconds["av2_load"]
    cpu = seconds.cpu
    cpu_ratio = (cpu["read"] + cpu["extract"]) / cpu["av2_load"]
    report(benchmark, f"real AV2 scenario: av2 load {ms['av2_load']:.1f} ms, lengthbench read {ms['read']:.1f} ms "
                      f"(+{ms['read'] - ms['av2_load']:.1f} ms conversion), extract_sample {ms['extract']:.2f} ms; "
                      f"(read + extract) / av2 load",
           ratio, f"<= {TARGET:.0f}", ratio <= TARGET, cpu_ratio, **{f"{k}_ms": round(v, 2) for k, v in ms.items()},
           extract_over_load=round(seconds["extract"] / seconds["av2_load"], 3))


def test_extract_all_ends_real(benchmark, real_scene) -> None:
    """Scene → 5 Samples (windows ending at 10..50, ``--windows all-ends``) on the real scenario."""
    samples = benchmark.pedantic(sample_windows, args=(real_scene, AV2, CONFIG, "all-ends"), rounds=10, iterations=1)
    assert len(samples) == len(AV2.lengths)
