"""The ``bench`` preset's Ori step: what one state query per 5 steps and the blank-lane packing buy.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_compact_step.py --benchmark-enable -s -p no:cacheprovider

One optimiser step (zero_grad, forward, Ori's loss at the full length, backward, clip 5.0, AdamW)
of the ``compact`` DeMo at batch 32 on the same batch of built-in ``sim-av2`` val scenes, three
models side by side (interleaved rounds):

- ``per_step``: the first compact model, one state query per future step (6 × 60 hybrid tokens),
  the lane encoder's dense pass;
- ``per_5_dense``: ``steps_per_query=5`` (6 × 12 hybrid tokens), dense lanes;
- ``per_5_packed``: the ``bench`` model as it trains on CPU, blank lanes encoded once;
- ``per_5_packed_ref_norm``: the same with the packed pass's weighted BatchNorm as plain autograd
  operations (``lane_encoder.weighted_batch_norm_reference``, the code before December 24) instead
  of ``_WeightedBatchNorm``'s hand-written backward.

Target: the ``bench`` model's step at least 1.5× faster than the first compact model's (the
sweep's cost is proportional to it); the fused norm's gain over its reference is reported.
"""

from __future__ import annotations

import dataclasses
import os

import torch
from _bench import interleaved, optimiser_step, report, sim_av2_val_batch, timed_only

from lengthbench.backbones import CONFIGS, build_demo
from lengthbench.backbones.layers.lane_encoder import set_blank_packing, use_reference_norm
from lengthbench.core.method import truncated_loss
from lengthbench.core.protocol import AV2

TARGET = 1.5
BATCH = int(os.environ.get("LENGTHBENCH_BENCH_BATCH", "32"))
CASES = {"per_step": (1, False), "per_5_dense": (5, False), "per_5_packed": (5, None),
         "per_5_packed_ref_norm": (5, None, True)}


def _stepper(batch: dict, steps_per_query: int, pack: bool | None, reference_norm: bool = False):
    torch.manual_seed(0)
    model = build_demo(dataclasses.replace(CONFIGS["compact"], steps_per_query=steps_per_query), t_fut=60)
    set_blank_packing(model.train(), pack)
    step = optimiser_step(model, lambda: truncated_loss(model, batch, AV2.t_obs, AV2))

    def run() -> float:
        use_reference_norm(reference_norm)
        try:
            return step()
        finally:
            use_reference_norm(False)

    return run


def test_the_three_steps_run_and_packing_leaves_the_first_loss_alone(tmp_path) -> None:
    """Correctness (default suite): each step gives a finite loss; with the same weights the packed
    and the dense step of the ``bench`` model give the same first loss (float tolerance)."""
    batch = sim_av2_val_batch(tmp_path, 4)
    losses = {name: _stepper(batch, *case)() for name, case in CASES.items()}
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.values())
    assert abs(losses["per_5_packed"] - losses["per_5_dense"]) <= 1e-4 * abs(losses["per_5_dense"])
    assert abs(losses["per_5_packed_ref_norm"] - losses["per_5_packed"]) <= 1e-5 * abs(losses["per_5_packed"])


def test_compact_step_side_by_side(benchmark, tmp_path) -> None:
    """Timed: the three steps interleaved, 7 rounds."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    batch = sim_av2_val_batch(tmp_path, BATCH)
    steps = {name: _stepper(batch, *case) for name, case in CASES.items()}
    benchmark.pedantic(steps["per_5_packed"], rounds=2, iterations=1, warmup_rounds=1)
    seconds = interleaved(steps, rounds=7, warmup=1)
    ratio, cpu_ratio = seconds.ratio("per_step", "per_5_packed")
    norm_ratio, norm_cpu = seconds.ratio("per_5_packed_ref_norm", "per_5_packed")
    low, high = seconds.ratio_spread("per_5_packed_ref_norm", "per_5_packed")
    print(f"\nweighted BatchNorm: reference (autograd) {seconds['per_5_packed_ref_norm']:.3f} s, "
          f"_WeightedBatchNorm {seconds['per_5_packed']:.3f} s per step: ratio {norm_ratio:.2f} "
          f"(rounds {low:.2f}–{high:.2f}), CPU-time ratio {norm_cpu:.2f}")
    report(benchmark, f"Ori step, compact DeMo, batch {BATCH}, 1 thread: one query per step (dense lanes) "
                      f"{seconds['per_step']:.3f} s, one per 5 steps {seconds['per_5_dense']:.3f} s (dense lanes), "
                      f"{seconds['per_5_packed']:.3f} s (blank lanes packed); per_step / per_5_packed",
           ratio, f">= {TARGET}", ratio >= TARGET, cpu_ratio, seconds.ratio_spread("per_step", "per_5_packed"),
           **{f"{k}_s": round(v, 4) for k, v in seconds.wall.items()})
