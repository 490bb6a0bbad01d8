"""What compact scenes would buy the ``bench`` preset's Ori step: fewer agent and lane slots, fewer lane points.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_scene_size.py --benchmark-enable -s -p no:cacheprovider

One optimiser step (as in ``bench_compact_step.py``: zero_grad, forward, Ori's loss at the full
length, backward, clip 5.0, AdamW) of the ``bench`` model (compact DeMo, one state query per 5
steps) at batch 32 on one batch of built-in ``sim-av2`` val scenes, cut to fewer slots. The
feature builder sorts agents (focal first) and lanes by distance, so keeping the first ``A`` agents
and ``L`` lanes of a batch is what ``max_agents = A`` / ``max_lanes = L`` would have kept; every
other lane point stands in for resampling to half the points (same tensor sizes, so the same cost).

Target: the cut that a 3-hour sweep would need. A sweep of the 10 methods × 3 seeds is about 80
Ori-runs (``docs/benchmark.md``); 3 hours of both cores leave about 270 core-seconds per run, i.e.
about 8 ms per update at U = 32,000 against today's 0.10–0.14 s: a step more than 10× cheaper
(10× is the target line).
The benchmark reports the smallest cut's ratio against the full scenes; it shows how far scene
size alone goes (the decoder and the agent encoder's 50-step scan do not shrink with it).
"""

from __future__ import annotations

import os

import torch
from _bench import interleaved, optimiser_step, report, sim_av2_val_batch, timed_only

from lengthbench.backbones import CONFIGS, build_demo
from lengthbench.core.method import truncated_loss
from lengthbench.core.protocol import AV2
from lengthbench.data.sample import cut_slots

TARGET = 10.0
BATCH = int(os.environ.get("LENGTHBENCH_BENCH_BATCH", "32"))
# name: (agent slots, lane slots, lane point stride); None keeps the batch's own size
CUTS = {"full": (None, None, 1), "16a_64l": (16, 64, 1), "16a_32l": (16, 32, 1), "8a_32l": (8, 32, 1),
        "8a_32l_10p": (8, 32, 2), "8a_16l_10p": (8, 16, 2)}


def cut_scenes(batch: dict, agents: int | None, lanes: int | None, point_stride: int) -> dict:
    """``batch`` cut to its first ``agents`` agent and ``lanes`` lane slots (``cut_slots``) and every
    ``point_stride``-th lane point (``lane_points`` ``[B, M, P, 2]`` → ``[B, lanes, P / stride, 2]``)."""
    out = cut_slots(batch, agents, lanes)
    for key in ("lane_points", "lane_valid"):
        out[key] = out[key][:, :, ::point_stride]
    return out


def _stepper(batch: dict):
    torch.manual_seed(0)
    model = build_demo(CONFIGS["compact"], t_fut=AV2.t_fut).train()
    return optimiser_step(model, lambda: truncated_loss(model, batch, AV2.t_obs, AV2))


def test_every_cut_trains_and_keeps_the_focal_agent(tmp_path) -> None:
    """Correctness (default suite): each cut has the sizes it names, keeps the focal agent (slot 0)
    unchanged and gives a finite loss."""
    batch = sim_av2_val_batch(tmp_path, 4)
    for agents, lanes, stride in CUTS.values():
        cut = cut_scenes(batch, agents, lanes, stride)
        if agents is not None:
            assert cut["agent_hist_pos"].shape[1] == min(agents, batch["agent_hist_pos"].shape[1])
            assert cut["lane_points"].shape[1] == min(lanes, batch["lane_points"].shape[1])
        assert cut["lane_points"].shape[2] == -(-batch["lane_points"].shape[2] // stride)
        assert torch.equal(cut["agent_hist_pos"][:, 0], batch["agent_hist_pos"][:, 0])
        assert torch.isfinite(torch.tensor(_stepper(cut)()))


def test_scene_size_side_by_side(benchmark, tmp_path) -> None:
    """Timed: every cut's step interleaved, 7 rounds."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    batch = sim_av2_val_batch(tmp_path, BATCH)
    steps = {name: _stepper(cut_scenes(batch, *cut)) for name, cut in CUTS.items()}
    benchmark.pedantic(steps["full"], rounds=2, iterations=1, warmup_rounds=1)
    seconds = interleaved(steps, rounds=7, warmup=1)
    smallest = list(CUTS)[-1]
    ratio, cpu_ratio = seconds.ratio("full", smallest)
    cuts = ", ".join(f"{name} {seconds[name]:.3f} s" for name in CUTS)
    report(benchmark, f"Ori step, bench model, batch {BATCH}, 1 thread: {cuts}; full / {smallest}",
           ratio, f">= {TARGET}", ratio >= TARGET, cpu_ratio, seconds.ratio_spread("full", smallest),
           **{f"{k}_s": round(v, 4) for k, v in seconds.wall.items()})
