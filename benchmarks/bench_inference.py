"""Inference latency: TaPD (TBM → completion → OAF below t_obs) vs IT, per length.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_inference.py --benchmark-enable -s -p no:cacheprovider

The efficiency probe's own machinery (``lengthbench.reporting.efficiency.probe_methods``) on the first
``SCENES`` val scenes of ``sim-av2``, batch 1, untrained weights: every (method, length) case is
timed interleaved under ``torch.inference_mode``, FLOPs counted per scene. Per length it prints
the TaPD/IT latency ratio and FLOPs ratio. Targets: latency ratio ≤ 2.0 at the shortest length
(the paper reports 88.6 ms vs 23.4 ms, 3.8×), and latency ratio within 1.2× of the FLOPs ratio
(TaPD wastes no time beyond its arithmetic). ``LENGTHBENCH_BENCH_PRESET=paper`` times the
paper-size DeMo (default ``quick``: the small one). ``lengthbench efficiency`` measures the same
with more options (``--device cuda``, ``--batch-size``) and writes a record.
"""

from __future__ import annotations

import os

import torch
from _bench import report, timed_only

from lengthbench.core.config import RunConfig
from lengthbench.core.protocol import truncate_batch
from lengthbench.engine.runner import build_method
from lengthbench.reporting.efficiency import load_scene_set, probe_methods

PRESET = os.environ.get("LENGTHBENCH_BENCH_PRESET", "quick")
LENGTHS = (10, 20, 30, 40, 50)
SCENES = 4
REPEATS = 10
TARGET_RATIO = 2.0
TARGET_OVER_FLOPS = 1.2


def _methods(preset: str):
    methods = [build_method(RunConfig.parse(method=name, dataset="sim-av2", preset=preset))[0] for name in ("it",
                                                                                                            "tapd")]
    for method in methods:
        method.train_mode(False)
    return methods


def test_inference_modules_run_the_prediction(tmp_path) -> None:
    """Correctness (default suite): each inference module returns ``predict``'s trajectories; TaPD's
    holds the TBM below t_obs and not at it."""
    it, tapd = _methods("smoke")
    batch = load_scene_set("sim-av2", 1, cache_dir=str(tmp_path)).batches[0]
    for method in (it, tapd):
        for length in (10, 50):
            truncated = truncate_batch(batch, length, method.protocol)
            with torch.inference_mode():
                out = method.inference_module(length)(truncated)
            with torch.no_grad():
                expected = method.predict(truncated, length).traj
            assert out.shape == (1, 6, 60, 2) and bool(torch.isfinite(out).all())
            torch.testing.assert_close(out, expected)
    assert tapd.inference_module(10).tbm is tapd.tbm and tapd.inference_module(50).tbm is None


def test_inference_latency_tapd_vs_it(benchmark, tmp_path) -> None:
    """Timed: per length, TaPD/IT latency (median over scenes × repeats) and FLOPs, side by side."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    scenes = load_scene_set("sim-av2", SCENES, cache_dir=str(tmp_path))
    it, tapd = _methods(PRESET)
    rows = benchmark.pedantic(probe_methods, args=([(it, False), (tapd, False)], scenes, LENGTHS, REPEATS,
                                                   torch.device("cpu")), rounds=1, iterations=1)
    by = {(r.method, r.obs_len): r for r in rows}
    print(f"\nscenes: agents {scenes.info['agents']}, lanes {scenes.info['lanes']}; {PRESET} preset")
    for length in LENGTHS:
        a, b = by["tapd", length], by["it", length]
        print(f"  L={length}: it {b.latency_ms_median:.1f} ms (p90 {b.latency_ms_p90:.1f}), "
              f"tapd {a.latency_ms_median:.1f} ms (p90 {a.latency_ms_p90:.1f}); latency ratio "
              f"{a.latency_ms_median / b.latency_ms_median:.2f}, FLOPs ratio {a.flops / b.flops:.2f} "
              f"({b.flops / 1e9:.3f} vs {a.flops / 1e9:.3f} GFLOPs)")
    shortest = min(LENGTHS)
    a, b = by["tapd", shortest], by["it", shortest]
    ratio = a.latency_ms_median / b.latency_ms_median
    over_flops = ratio / (a.flops / b.flops)
    met = ratio <= TARGET_RATIO and 1 / TARGET_OVER_FLOPS <= over_flops <= TARGET_OVER_FLOPS
    report(benchmark, f"inference at L={shortest}: tapd/it latency (latency/FLOPs ratio {over_flops:.2f}, "
                      f"target within {TARGET_OVER_FLOPS}x)", ratio, f"<= {TARGET_RATIO}", met,
           latency_over_flops=round(over_flops, 3),
           per_length={n: {"it_ms": round(by["it", n].latency_ms_median, 2),
                           "tapd_ms": round(by["tapd", n].latency_ms_median, 2),
                           "flops_ratio": round(by["tapd", n].flops / by["it", n].flops, 3)} for n in LENGTHS})


# ---------------------------------------------------------------------------------------------
# How cost grows with scene size and with the number of lengths (a script, not a test)


def synthetic_batch(agents: int, lanes: int, t_obs: int = 50, t_fut: int = 60, points: int = 20, seed: int = 0) -> dict:
    """One scene with ``agents`` agents observed at every step and ``lanes`` full lanes (the worst
    case for a given size: nothing is masked away)."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(-t_obs + 1, t_fut + 1, dtype=torch.float32).view(1, -1, 1) / 10
    vel = torch.randn(agents, 1, 2, generator=g) * 5
    pos = torch.randn(agents, 1, 2, generator=g) * 40 + steps * vel
    pos[0] -= pos[0, t_obs - 1].clone()
    lane_points = torch.randn(lanes, 1, 2, generator=g) * 60 + torch.randn(lanes, 1, 2, generator=g) * \
        torch.arange(points, dtype=torch.float32).view(1, -1, 1)
    batch = {
        "agent_hist_pos": pos[:, :t_obs], "agent_hist_heading": torch.atan2(vel[..., 1], vel[..., 0]).expand(-1, t_obs),
        "agent_hist_vel": vel.expand(-1, t_obs, -1), "agent_hist_valid": torch.ones(agents, t_obs, dtype=torch.bool),
        "agent_fut_pos": pos[:, t_obs:], "agent_fut_valid": torch.ones(agents, t_fut, dtype=torch.bool),
        "agent_type": torch.zeros(agents, dtype=torch.long), "agent_category": torch.ones(agents, dtype=torch.long),
        "agent_mask": torch.ones(agents, dtype=torch.bool), "lane_points": lane_points,
        "lane_valid": torch.ones(lanes, points, dtype=torch.bool), "lane_mask": torch.ones(lanes, dtype=torch.bool),
        "lane_type": torch.zeros(lanes, dtype=torch.long), "lane_intersection": torch.zeros(lanes, dtype=torch.bool),
        "origin": torch.zeros(2, dtype=torch.float64), "theta": torch.zeros((), dtype=torch.float64),
    }
    out = {k: v.contiguous().unsqueeze(0) for k, v in batch.items()}
    out["scenario_id"], out["city"] = ["synthetic"], ["none"]
    return out


def sweep(preset: str, repeats: int, length: int = 10) -> None:
    """Print FLOPs and latency of IT and TaPD at ``length`` vs agents and lanes, and the FLOPs of
    TaPD's stage-1 forward vs the number of stacked lengths. Latency here is the *minimum* of the
    interleaved runs: on a shared machine it is the estimate least disturbed by other jobs."""
    from lengthbench.reporting.efficiency import count_flops, time_interleaved

    torch.set_num_threads(1)
    it, tapd = _methods(preset)
    cpu = torch.device("cpu")
    sizes = [(a, 64) for a in (8, 16, 32, 64)] + [(16, m) for m in (32, 128, 256)]
    print(f"{preset} preset, L={length}, batch 1, {torch.get_num_threads()} thread(s); latency = min of {repeats}")
    print("agents lanes | IT GFLOPs  ms | TaPD GFLOPs  ms | ratio FLOPs latency")
    for agents, lanes in sizes:
        batch = synthetic_batch(agents, lanes)
        modules = [(m.inference_module(length), truncate_batch(batch, length, m.protocol)) for m in (it, tapd)]
        flops = [count_flops(lambda m=m, b=b: m(b)).total / 1e9 for m, b in modules]
        times = time_interleaved([lambda m=m, b=b: m(b) for m, b in modules], repeats, cpu, warmup=2)
        lat = [min(t) for t in times]
        print(f"{agents:6d} {lanes:5d} | {flops[0]:9.3f} {lat[0]:5.1f} | {flops[1]:11.3f} {lat[1]:5.1f} | "
              f"{flops[1] / flops[0]:11.2f} {lat[1] / lat[0]:7.2f}")
    batch = synthetic_batch(16, 64)
    tapd.train_mode(False)  # FLOPs of the forward; dropout would not change them
    base = None
    print("stage-1 forward (OAF on V stacked lengths + PKD), 16 agents, 64 lanes:")
    for count in range(1, len(tapd.lengths) + 1):
        lengths = tapd.lengths[-count:]
        flops = count_flops(lambda lengths=lengths: tapd.oaf.forward_lengths(batch, lengths)).total / 1e9
        base = base or flops
        print(f"  V={count} lengths {lengths}: {flops:.3f} GFLOPs ({flops / base:.2f}x one length)")


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description="cost vs scene size and number of lengths")
    parser.add_argument("--preset", default=PRESET)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    sweep(args.preset, args.repeats)


if __name__ == "__main__":
    main()
