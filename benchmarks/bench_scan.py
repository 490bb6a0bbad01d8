"""The selective scan: the batched scan (``scan.selective_scan_batched``, the default) vs the reference loop.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_scan.py --benchmark-enable -s -p no:cacheprovider

Two timed comparisons, each side by side (interleaved rounds):

- **scan alone**, forward + backward (values and all six gradients), at the shapes one Ori
  training step of the ``quick`` preset runs (small DeMo, batch 16: E = 64, S = 8; rows × steps
  154 × 50 lane rows, 96 × 60 and 16 × 60 agent rows), summed over the three;
- **one Ori training step** (``bench_train_step``'s step: zero_grad, forward, loss, backward,
  clipping, AdamW) with every Mamba set to ``scan="reference"`` vs ``scan="batched"``, same
  weights and batch.

Target: the batched scan faster than the reference (ratio > 1) with the same values; the
correctness test in the default suite checks values and gradients at tiny sizes.

The timed scan includes the batched scan's checkpointing (its forward keeps ≈ √L states, its
backward recomputes the rest; ``scan.py``): one step's peak memory is ``peak_memory.py``'s.
"""

from __future__ import annotations

import os

import torch
from _bench import interleaved, matmul_call, report, timed_only, train_step_flops

from lengthbench.backbones.layers import scan as scan_module
from lengthbench.backbones.layers.mamba import Mamba, selective_scan_reference
from lengthbench.backbones.layers.scan import selective_scan_batched

STEP_SHAPES = ((154, 50), (96, 60), (16, 60))  # (rows, steps) of the quick preset's Ori step, batch 16
INNER, D_STATE = 64, 8
PRESET = os.environ.get("LENGTHBENCH_BENCH_PRESET", "quick")


def _inputs(rows: int, length: int, inner: int, d_state: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    u = torch.randn(rows, length, inner, generator=gen)
    delta = torch.rand(rows, length, inner, generator=gen)
    delta[: rows // 2, : length // 3] = 0  # masked oldest steps on half the rows
    A = -torch.exp(torch.randn(inner, d_state, generator=gen))
    B, C = torch.randn(rows, length, d_state, generator=gen), torch.randn(rows, length, d_state, generator=gen)
    D = torch.randn(inner, generator=gen)
    return [x.requires_grad_() for x in (u, delta, A, B, C, D)]


def _fwd_bwd(scan, cases):
    def run():
        out = []
        for args, grad_y in cases:
            y = scan(*args)
            out.append((y.detach(), torch.autograd.grad(y, args, grad_y)))
        return out
    return run


def _cases(shapes, inner, d_state):
    return [(_inputs(r, n, inner, d_state, seed=i),
             torch.randn(r, n, inner, generator=torch.Generator().manual_seed(i))) for i, (r, n) in enumerate(shapes)]


def test_batched_scan_equals_the_reference() -> None:
    """Correctness (default suite): values and gradients equal the reference at tiny sizes."""
    cases = _cases(((3, 9), (2, 4)), 6, 4)
    for (y_ref, g_ref), (y, g) in zip(_fwd_bwd(selective_scan_reference, cases)(),
                                      _fwd_bwd(selective_scan_batched, cases)()):
        torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(g, g_ref):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_batched_scan_equals_the_reference_across_checkpoint_segments(monkeypatch) -> None:
    """Correctness (default suite): the same in 1-step chunks, so the forward keeps several segment end
    states and the backward recomputes several segments."""
    monkeypatch.setattr(scan_module, "_chunk_steps", lambda *shape: 1)
    cases = _cases(((3, 10), (2, 17)), 6, 4)
    assert scan_module._segment_steps(17, 1) < 17
    for (y_ref, g_ref), (y, g) in zip(_fwd_bwd(selective_scan_reference, cases)(),
                                      _fwd_bwd(selective_scan_batched, cases)()):
        torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(g, g_ref):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def _set_scan(module: torch.nn.Module, name: str) -> None:
    for m in module.modules():
        if isinstance(m, Mamba):
            m.scan = name


def test_scan_and_ori_step_batched_vs_reference(benchmark, tmp_path) -> None:
    """Timed: the scan alone (fwd + bwd) and one Ori training step, reference vs batched."""
    timed_only(benchmark)
    import bench_train_step as bts

    from lengthbench.core.config import RunConfig
    from lengthbench.core.method import truncated_loss
    from lengthbench.core.presets import get_preset
    from lengthbench.engine.runner import build_method

    torch.set_num_threads(1)
    torch.manual_seed(0)
    cases = _cases(STEP_SHAPES, INNER, D_STATE)
    scan = interleaved({"reference": _fwd_bwd(selective_scan_reference, cases),
                        "batched": _fwd_bwd(selective_scan_batched, cases)}, rounds=7, warmup=1)
    scan_ratio, scan_cpu = scan.ratio("reference", "batched")

    preset = get_preset(PRESET)
    ori = build_method(RunConfig.parse(method="ori", dataset="sim-av2", preset=PRESET))[0]
    ori.train_mode(True)
    batch = bts._batch(tmp_path, bts.BATCH)
    inner = bts._stepper(ori.backbone, lambda: truncated_loss(ori.backbone, batch, ori.protocol.t_obs, ori.protocol),
                         preset.grad_clip)

    def step_with(name):
        def run():
            _set_scan(ori.backbone, name)
            return inner()
        return run

    flops = train_step_flops(lambda: truncated_loss(ori.backbone, batch, ori.protocol.t_obs, ori.protocol))
    matmul, matmul_flops = matmul_call()
    repeat_mm = lambda: [matmul() for _ in range(20)]  # noqa: E731 (≈ 0.1 s: one timing comparable to a step's)
    steps = interleaved({"reference": step_with("reference"), "batched": step_with("batched"), "matmul": repeat_mm},
                        rounds=5, warmup=1)
    _set_scan(ori.backbone, "batched")
    step_ratio, step_cpu = steps.ratio("reference", "batched")
    mm_rate = 20 * matmul_flops / steps["matmul"]
    step_rate = flops / steps["batched"]
    benchmark.pedantic(step_with("batched"), rounds=1, iterations=1)
    report(benchmark, "selective scan fwd+bwd (quick-preset Ori step shapes): "
                      f"reference {scan['reference'] * 1e3:.1f} ms, "
                      f"batched {scan['batched'] * 1e3:.1f} ms ({scan_ratio:.2f}x, CPU time {scan_cpu:.2f}x); "
                      f"Ori step, {PRESET} preset, batch {bts.BATCH}: reference scan {steps['reference']:.3f} s, "
                      f"batched {steps['batched']:.3f} s; {flops / 1e9:.2f} GFLOP (matrix products, fwd + bwd) "
                      f"per step = {step_rate / 1e9:.2f} GFLOP/s, {step_rate / mm_rate:.2f} of this thread's fp32 "
                      f"512³ matmul rate ({mm_rate / 1e9:.1f} GFLOP/s, goal 0.35); step speed-up",
           step_ratio, "> 1", step_ratio > 1 and scan_ratio > 1, step_cpu,
           scan_ratio=round(scan_ratio, 3), scan_cpu_ratio=round(scan_cpu, 3),
           scan_reference_ms=round(scan["reference"] * 1e3, 2), scan_batched_ms=round(scan["batched"] * 1e3, 2),
           step_reference_s=round(steps["reference"], 3), step_batched_s=round(steps["batched"], 3),
           step_gflop=round(flops / 1e9, 3), step_gflops_per_s=round(step_rate / 1e9, 2),
           matmul_gflops_per_s=round(mm_rate / 1e9, 2), fraction_of_matmul_rate=round(step_rate / mm_rate, 3))
