"""The stacked baselines' training steps (FLN, CLLS, DTO's student) with the lanes encoded once per
window (``StackedViews.encode_lanes_once``) against once per stacked row, beside Ori's step.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_stacked_baselines.py --benchmark-enable -s -p no:cacheprovider

One optimiser step (zero_grad, loss, backward, clip at the preset's 5.0, AdamW) of each method's
trained module on the same batch of built-in ``sim-av2`` val scenes, interleaved: ``ori``; and for
each of ``fln`` (5 lengths), ``clls`` (its views) and ``dto`` (the student on 5 lengths; the frozen
teacher's pass included) the ``shared`` step and the ``per_row`` one (``encode_lanes_once`` returning
None, so each of the V·B rows encodes its own lanes — the code before the change). Same values
either way (``tests/test_shared_lanes.py``). ``LENGTHBENCH_BENCH_PRESET`` picks the preset
(default ``bench``: compact DeMo, batch 32).

Target: FLN's shared step at least 1.3× faster than its per-row step (what the sweep's FLN runs save).
"""

from __future__ import annotations

import os

import torch
from _bench import interleaved, optimiser_step, report, sim_av2_val_batch, timed_only

from lengthbench.backbones.multilength import StackedViews
from lengthbench.core.config import RunConfig
from lengthbench.core.method import truncated_loss
from lengthbench.core.presets import get_preset
from lengthbench.engine.runner import build_method

TARGET = 1.3
PRESET = os.environ.get("LENGTHBENCH_BENCH_PRESET", "bench")
BATCH = int(os.environ.get("LENGTHBENCH_BENCH_BATCH", "0")) or get_preset(PRESET).batch_size
STACKED = ("fln", "clls", "dto")


def _method(name: str, preset: str):
    torch.manual_seed(0)
    method = build_method(RunConfig.parse(method=name, dataset="sim-av2", preset=preset))[0]
    method.train_mode(True)
    return method


def _loss_and_module(method):
    """What one step of the method's (last) stage trains, and its loss on a batch."""
    name = type(method).__name__
    if name == "FLN":
        return method.net, method.training_losses
    if name == "DTO":
        return method.student, method.distillation_losses
    return method.backbone, method.training_losses


def _per_row(step):
    """``step`` with every stacked row encoding its own lanes."""
    shared = StackedViews.encode_lanes_once

    def call():
        StackedViews.encode_lanes_once = lambda self, encoder: None
        try:
            return step()
        finally:
            StackedViews.encode_lanes_once = shared

    return call


def _steps(batch: dict, preset: str, clip: float) -> dict:
    ori = _method("ori", preset)
    steps = {"ori": optimiser_step(ori.backbone, lambda: truncated_loss(ori.backbone, batch, ori.protocol.t_obs,
                                                                       ori.protocol), clip)}
    for name in STACKED:
        module, loss = _loss_and_module(_method(name, preset))
        shared = optimiser_step(module, lambda loss=loss: loss(batch), clip)
        steps[f"{name}_shared"], steps[f"{name}_per_row"] = shared, _per_row(shared)
    return steps


def test_every_step_runs(tmp_path) -> None:
    """Correctness (default suite): each step gives a finite loss."""
    steps = _steps(sim_av2_val_batch(tmp_path, 2), "smoke", 5.0)
    assert all(torch.isfinite(torch.tensor(step())) for step in steps.values())


def test_stacked_steps_side_by_side(benchmark, tmp_path) -> None:
    """Timed: every step interleaved, 5 rounds."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    preset = get_preset(PRESET)
    steps = _steps(sim_av2_val_batch(tmp_path, BATCH), PRESET, preset.grad_clip)
    benchmark.pedantic(steps["fln_shared"], rounds=2, iterations=1, warmup_rounds=1)
    seconds = interleaved(steps, rounds=5, warmup=1)
    ratio, cpu_ratio = seconds.ratio("fln_per_row", "fln_shared")
    parts = ", ".join(f"{name} {seconds[f'{name}_per_row']:.3f} → {seconds[f'{name}_shared']:.3f} s "
                      f"({seconds[f'{name}_shared'] / seconds['ori']:.2f}x ori)" for name in STACKED)
    report(benchmark, f"train step, {PRESET} preset ({preset.backbone_size} DeMo), batch {BATCH}: ori "
                      f"{seconds['ori']:.3f} s; per-row lanes → shared: {parts}; fln per_row / shared",
           ratio, f">= {TARGET}", ratio >= TARGET, cpu_ratio, seconds.ratio_spread("fln_per_row", "fln_shared"),
           **{f"{k}_s": round(v, 4) for k, v in seconds.wall.items()})
