"""What torch's fused AdamW would save on the ``bench`` preset's Ori step (not adopted; measured).

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_optimizer.py --benchmark-enable -s -p no:cacheprovider

The trainer uses ``torch.optim.AdamW``'s default, which on CPU is a Python loop over the
parameters (198 tensors for the ``compact`` DeMo; on CUDA the default is the multi-tensor kernel).
``fused=True`` does the whole update in one kernel. Two copies of the same model on the same batch
of built-in ``sim-av2`` val scenes (zero_grad, forward, Ori's loss at the full length, backward,
clip 5.0, AdamW), batch 32, one thread, interleaved rounds of 5 steps.

Reported: the step-time ratio default / fused (informational; no target). Not adopted while the
benchmark's sweep runs: the gain is a few per cent, and the two implementations round
differently, so records of one comparison would come from two optimisers.
"""

from __future__ import annotations

import os

import torch
from _bench import interleaved, optimiser_step, report, sim_av2_val_batch, timed_only

from lengthbench.backbones import CONFIGS, build_demo
from lengthbench.core.method import truncated_loss
from lengthbench.core.protocol import AV2

BATCH = int(os.environ.get("LENGTHBENCH_BENCH_BATCH", "32"))
STEPS_PER_ROUND = 5


def _model_and_step(batch: dict, fused: bool | None):
    torch.manual_seed(0)
    model = build_demo(CONFIGS["compact"], t_fut=60).train()
    return model, optimiser_step(model, lambda: truncated_loss(model, batch, AV2.t_obs, AV2), fused=fused)


def test_fused_and_default_adamw_train_the_same_parameters(tmp_path) -> None:
    """Correctness (default suite): three steps of each from the same weights give the same losses
    and parameters within float tolerance."""
    batch = sim_av2_val_batch(tmp_path, 4)
    (model_a, step_a), (model_b, step_b) = _model_and_step(batch, None), _model_and_step(batch, True)
    losses_a = [step_a() for _ in range(3)]
    losses_b = [step_b() for _ in range(3)]
    assert torch.allclose(torch.tensor(losses_a), torch.tensor(losses_b), rtol=1e-4)
    for a, b in zip(model_a.parameters(), model_b.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_fused_adamw_step_time(benchmark, tmp_path) -> None:
    """Timed: the two steps interleaved, 9 rounds of 5 steps each."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    batch = sim_av2_val_batch(tmp_path, BATCH)
    steps = {name: _model_and_step(batch, fused)[1] for name, fused in (("default", None), ("fused", True))}
    rounds = {name: (lambda step=step: [step() for _ in range(STEPS_PER_ROUND)]) for name, step in steps.items()}
    benchmark.pedantic(rounds["default"], rounds=1, iterations=1, warmup_rounds=0)
    seconds = interleaved(rounds, rounds=9, warmup=1)
    ratio, cpu_ratio = seconds.ratio("default", "fused")
    report(benchmark, f"Ori bench step, compact DeMo, batch {BATCH}, 1 thread: default AdamW / fused AdamW", ratio,
           "report", True, cpu_ratio, seconds.ratio_spread("default", "fused"),
           **{f"{name}_s_per_step": round(seconds.wall[name] / STEPS_PER_ROUND, 4) for name in steps})
