"""Training step: TaPD stage 1 (all lengths in one stacked pass, shared lane encoding) vs Ori.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_train_step.py --benchmark-enable -s -p no:cacheprovider

One optimiser step (zero_grad, forward, loss, backward, gradient clipping at the preset's 5.0,
AdamW step) on the same batch of built-in ``sim-av2`` scenes with the same backbone size, side
by side:

- ``ori``: the backbone's loss at ``t_obs`` (``Ori``);
- ``tapd``: ``TaPD.stage1_loss``: the OAF on the 5 lengths × B windows stacked in one pass, the lane
  encoding computed once and shared, + PKD;
- ``naive``: the same 5 prediction losses as 5 separate backbone passes (no PKD), what stacking saves.

Target: tapd / ori ≤ 3 per batch (issue 15; an earlier issue's was 3.5; the naive cost is 5 passes).
``LENGTHBENCH_BENCH_PRESET`` picks the preset (default ``quick``: small DeMo, batch 16) and
``LENGTHBENCH_BENCH_BATCH`` overrides its batch size.
"""

from __future__ import annotations

import os

import torch
from _bench import interleaved, optimiser_step, report, sim_av2_val_batch, timed_only

from lengthbench.core.config import RunConfig
from lengthbench.core.method import truncated_loss
from lengthbench.core.presets import get_preset
from lengthbench.engine.runner import build_method
from tapd.schedule import alpha_schedule

TARGET = 3.0
PRESET = os.environ.get("LENGTHBENCH_BENCH_PRESET", "quick")
BATCH = int(os.environ.get("LENGTHBENCH_BENCH_BATCH", "0")) or get_preset(PRESET).batch_size


def _methods(preset: str):
    ori = build_method(RunConfig.parse(method="ori", dataset="sim-av2", preset=preset))[0]
    tapd = build_method(RunConfig.parse(method="tapd", dataset="sim-av2", preset=preset))[0]
    tapd._alpha = alpha_schedule(tapd.options["alpha_schedule"], get_preset(preset).epochs)  # set by fit()
    for method in (ori, tapd):
        method.train_mode(True)
    return ori, tapd


def _steps(ori, tapd, batch: dict, clip: float) -> dict:
    protocol = ori.protocol
    naive_lengths = tapd.lengths

    def naive():
        losses = [truncated_loss(tapd.oaf.backbone, batch, n, protocol)["total"] for n in naive_lengths]
        return {"total": torch.stack(losses).sum()}

    def ori_loss() -> dict:
        return truncated_loss(ori.backbone, batch, protocol.t_obs, protocol)

    return {"ori": optimiser_step(ori.backbone, ori_loss, clip),
            "tapd": optimiser_step(tapd.oaf, lambda: tapd.stage1_loss(batch, epoch=1, step=0), clip),
            "naive": optimiser_step(tapd.oaf, naive, clip)}


def test_train_steps_run_and_share_the_lane_encoding(tmp_path) -> None:
    """Correctness (default suite): each step gives a finite loss and moves the weights; TaPD's
    stage-1 step encodes the lanes once, for the B windows (not the 5·B stacked rows)."""
    torch.manual_seed(0)
    ori, tapd = _methods("smoke")
    batch = sim_av2_val_batch(tmp_path, 2)
    calls = []
    original = tapd.oaf.backbone.encode_lanes

    def counting(b):
        calls.append(int(b["lane_points"].shape[0]))
        return original(b)

    tapd.oaf.backbone.encode_lanes = counting
    try:
        steps = _steps(ori, tapd, batch, clip=5.0)
        for name in ("ori", "tapd"):
            module = ori.backbone if name == "ori" else tapd.oaf
            before = [p.detach().clone() for p in module.parameters()]
            calls.clear()
            assert torch.isfinite(torch.tensor(steps[name]()))
            assert any(not torch.equal(a, p) for a, p in zip(before, module.parameters()))
            if name == "tapd":
                assert calls == [2]  # once, on the 2 un-repeated windows
    finally:
        del tapd.oaf.backbone.encode_lanes


def test_train_step_tapd_vs_ori(benchmark, tmp_path) -> None:
    """Timed: TaPD stage 1 vs Ori (and the naive 5 passes) per batch, side by side."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    preset = get_preset(PRESET)
    ori, tapd = _methods(PRESET)
    batch = sim_av2_val_batch(tmp_path, BATCH)
    steps = _steps(ori, tapd, batch, preset.grad_clip)
    benchmark.pedantic(steps["tapd"], rounds=2, iterations=1, warmup_rounds=1)
    seconds = interleaved(steps, rounds=5, warmup=1)
    ratio, cpu_ratio = seconds.ratio("tapd", "ori")
    report(benchmark, f"train step, {PRESET} preset ({preset.backbone_size} DeMo), batch {BATCH}: "
                      f"ori {seconds['ori']:.2f} s, tapd stage 1 ({len(tapd.lengths)} lengths stacked) "
                      f"{seconds['tapd']:.2f} s, naive {len(tapd.lengths)} passes {seconds['naive']:.2f} s "
                      f"({seconds['naive'] / seconds['ori']:.2f}x ori); tapd/ori",
           ratio, f"<= {TARGET}", ratio <= TARGET, cpu_ratio, seconds.ratio_spread("tapd", "ori"),
           **{f"{k}_s": round(v, 3) for k, v in seconds.wall.items()},
           naive_over_ori=round(seconds["naive"] / seconds["ori"], 3))
