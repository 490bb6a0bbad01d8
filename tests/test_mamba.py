"""The pure-PyTorch Mamba: parameter names, init, gradients, and masking equals truncation."""

from __future__ import annotations

import math

import pytest
import torch

from lengthbench.backbones.layers import scan as scan_module
from lengthbench.backbones.layers.mamba import (
    SCANS,
    Mamba,
    MambaBlock,
    _SelectiveScan,
    causal_depthwise_conv,
    has_cuda_kernel,
    run_mamba_stack,
    selective_scan,
    selective_scan_reference,
)
from lengthbench.backbones.layers.mlp import DropPath
from lengthbench.backbones.layers.norms import LengthNorm
from lengthbench.backbones.layers.scan import BatchedSelectiveScan, selective_scan_batched

UNI_KEYS = {
    "mixer.in_proj.weight", "mixer.conv1d.weight", "mixer.conv1d.bias", "mixer.x_proj.weight",
    "mixer.dt_proj.weight", "mixer.dt_proj.bias", "mixer.A_log", "mixer.D", "mixer.out_proj.weight", "norm.weight",
}
BI_KEYS = UNI_KEYS | {
    "mixer.A_b_log", "mixer.conv1d_b.weight", "mixer.conv1d_b.bias", "mixer.x_proj_b.weight",
    "mixer.dt_proj_b.weight", "mixer.dt_proj_b.bias", "mixer.D_b",
}


@pytest.mark.parametrize("bimamba, keys, count", [(False, UNI_KEYS, 116_608), (True, BI_KEYS, 134_784)],
                         ids=["unidirectional", "bidirectional"])
def test_parameter_names_and_count_match_demo(bimamba, keys, count):
    block = MambaBlock(128, bimamba=bimamba)
    assert set(block.state_dict()) == keys
    assert sum(p.numel() for p in block.parameters()) == count  # DeMo: 466,432 / 4 and 134,784
    assert block.mixer.dt_rank == 8 and block.mixer.x_proj.weight.shape == (40, 256)


def test_init_follows_mamba():
    mixer = Mamba(32, d_state=16, bimamba=True)
    expected = torch.log(torch.arange(1, 17, dtype=torch.float32)).expand(64, -1)
    for sfx in ("", "_b"):
        assert torch.equal(getattr(mixer, "A_log" if not sfx else "A_b_log"), expected)
        assert torch.equal(getattr(mixer, f"D{sfx}"), torch.ones(64))
        dt = torch.nn.functional.softplus(getattr(mixer, f"dt_proj{sfx}").bias)
        assert dt.min() >= 1e-4 - 1e-7 and dt.max() <= 0.1 + 1e-6


def test_scan_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(0)
    R, L, E, S = 2, 6, 3, 4
    args = [torch.randn(R, L, E, generator=g, dtype=torch.double), torch.rand(R, L, E, generator=g, dtype=torch.double),
            -torch.rand(E, S, generator=g, dtype=torch.double), torch.randn(R, L, S, generator=g, dtype=torch.double),
            torch.randn(R, L, S, generator=g, dtype=torch.double)]
    assert torch.autograd.gradcheck(_SelectiveScan.apply, [a.requires_grad_() for a in args])


def test_scan_matches_closed_form():
    """For one step-size and state the recurrence has the closed form Σ_s exp(ΔA(t-s)) Δ u_s B_s C_t."""
    R, L, E = 1, 5, 1
    u, B, C = torch.randn(R, L, E), torch.randn(R, L, 1), torch.randn(R, L, 1)
    delta, A = torch.full((R, L, E), 0.3), torch.tensor([[-0.7]])
    y = _SelectiveScan.apply(u, delta, A, B, C)
    for t in range(L):
        ref = sum(math.exp(0.3 * -0.7 * (t - s)) * 0.3 * u[0, s, 0] * B[0, s, 0] for s in range(t + 1)) * C[0, t, 0]
        assert y[0, t, 0].item() == pytest.approx(float(ref), abs=1e-5)


def test_causal_conv_matches_conv1d():
    conv = torch.nn.Conv1d(6, 6, 4, groups=6, padding=3)
    x = torch.randn(2, 9, 6)
    ref = conv(x.transpose(1, 2))[..., :9].transpose(1, 2)
    torch.testing.assert_close(causal_depthwise_conv(x, conv.weight, conv.bias), ref)


@pytest.mark.parametrize("bimamba", [False, True], ids=["uni", "bi"])
@pytest.mark.parametrize("kept", [1, 2, 5, 13, 20])
def test_masked_steps_are_exact_no_ops(bimamba, kept):
    torch.manual_seed(0)
    mixer = Mamba(16, d_state=8, bimamba=bimamba)
    x = torch.randn(3, 20, 16)
    keep = torch.zeros(3, 20, dtype=torch.bool)
    keep[:, -kept:] = True
    masked = mixer(x, keep)[:, -kept:]
    truncated = mixer(x[:, -kept:])
    torch.testing.assert_close(masked, truncated, atol=1e-5, rtol=1e-5)


def test_masked_steps_get_no_gradient_from_kept_outputs():
    torch.manual_seed(0)
    mixer = Mamba(16, d_state=8, bimamba=True)
    x = torch.randn(2, 12, 16, requires_grad=True)
    keep = torch.arange(12).view(1, -1) >= torch.tensor([[7], [3]])
    out = mixer(x, keep)
    (out * keep.unsqueeze(-1)).sum().backward()
    assert torch.count_nonzero(x.grad[~keep]) == 0
    assert torch.count_nonzero(x.grad[keep]) > 0


def test_stack_with_per_row_lengths_equals_separate_truncated_rows():
    torch.manual_seed(0)
    blocks = torch.nn.ModuleList(MambaBlock(16, bimamba=False, d_state=8) for _ in range(3))
    norm = LengthNorm(16, (10, 20), kind="rms")
    with torch.no_grad():
        norm.weight.copy_(torch.randn(2, 16))
    lengths = torch.tensor([1, 9, 20, 14])
    x = torch.randn(4, 20, 16)
    keep = torch.arange(20).view(1, -1) >= (20 - lengths).view(-1, 1)
    out = run_mamba_stack(blocks, x, norm, DropPath(0.0), keep=keep, obs_len=lengths, last_only=True)
    for i, length in enumerate(lengths.tolist()):
        ref = run_mamba_stack(blocks, x[i:i + 1, -length:], norm, DropPath(0.0), obs_len=torch.tensor([length]),
                              last_only=True)
        torch.testing.assert_close(out[i:i + 1], ref, atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not (has_cuda_kernel() and torch.cuda.is_available()), reason="needs mamba_ssm and CUDA")
def test_cuda_kernel_matches_pure_pytorch():
    torch.manual_seed(0)
    mixer = Mamba(32, bimamba=True).cuda()
    x = torch.randn(4, 20, 32, device="cuda")
    keep = (torch.arange(20, device="cuda").view(1, -1) >= torch.tensor([[0], [5], [10], [19]], device="cuda"))
    fast = mixer(x, keep)
    mixer.use_cuda_kernel = False
    slow = mixer(x, keep)
    torch.testing.assert_close(fast[keep], slow[keep], atol=1e-4, rtol=1e-4)


def test_inference_scan_equals_the_training_scan() -> None:
    from lengthbench.backbones.layers.mamba import selective_scan

    gen = torch.Generator().manual_seed(3)
    u, delta = torch.randn(6, 9, 4, generator=gen), torch.rand(6, 9, 4, generator=gen)
    A = (-torch.rand(4, 3, generator=gen)).requires_grad_(True)
    B, C, D = torch.randn(6, 9, 3, generator=gen), torch.randn(6, 9, 3, generator=gen), torch.randn(4, generator=gen)
    trained = selective_scan(u, delta, A, B, C, D)
    assert trained.requires_grad
    with torch.no_grad():
        assert torch.equal(selective_scan(u, delta, A, B, C, D), trained.detach())


# --- the batched scan (scan.py) against the reference loop --------------------------------------


def _scan_inputs(rows, length, inner, d_state, masked=0, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    u = torch.randn(rows, length, inner, generator=gen, dtype=dtype)
    delta = torch.rand(rows, length, inner, generator=gen, dtype=dtype) * 2
    if masked:
        delta[:, :masked] = 0  # the masked oldest steps, as Mamba._direction sets them
    A = -torch.exp(torch.randn(inner, d_state, generator=gen, dtype=dtype))
    B = torch.randn(rows, length, d_state, generator=gen, dtype=dtype)
    C = torch.randn(rows, length, d_state, generator=gen, dtype=dtype)
    D = torch.randn(inner, generator=gen, dtype=dtype)
    return [x.requires_grad_() for x in (u, delta, A, B, C, D)]


@pytest.fixture(params=[None, 1, 3], ids=["default-chunks", "1-step-chunks", "3-step-chunks"])
def chunk_steps(request, monkeypatch):
    """The batched scan in time chunks of 1 / 3 steps, or its default (one chunk at small sizes)."""
    if request.param is not None:
        monkeypatch.setattr(scan_module, "_chunk_steps", lambda *shape: request.param)
    return request.param


@pytest.mark.parametrize("rows, length, inner, d_state, masked",
                         [(1, 1, 3, 2, 0), (3, 2, 4, 3, 1), (4, 7, 6, 4, 0), (5, 13, 8, 16, 5), (2, 50, 16, 8, 40)])
def test_batched_scan_values_and_gradients_equal_the_reference(chunk_steps, rows, length, inner, d_state, masked):
    args = _scan_inputs(rows, length, inner, d_state, masked)
    grad_y = torch.randn(rows, length, inner, generator=torch.Generator().manual_seed(1))
    y_ref = selective_scan_reference(*args)
    g_ref = torch.autograd.grad(y_ref, args, grad_y)
    y = selective_scan_batched(*args)
    g = torch.autograd.grad(y, args, grad_y)
    assert y.dtype == y_ref.dtype == torch.float32
    torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
    for name, a, b in zip(("u", "delta", "A", "B", "C", "D"), g, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * max(1.0, float(b.abs().max())), msg=name)


def test_batched_scan_gradients_match_finite_differences(chunk_steps):
    args = [a.detach().double().requires_grad_() for a in _scan_inputs(2, 6, 3, 4, masked=1)[:5]]
    assert torch.autograd.gradcheck(BatchedSelectiveScan.apply, args)


def test_batched_scan_masked_steps_are_exact_no_ops(chunk_steps):
    """Δ = 0 at the oldest steps: the kept steps' outputs and gradients are bit-for-bit those of the
    truncated sequence, and the masked inputs get exactly zero gradient from the kept outputs."""
    rows, length, inner, d_state, masked = 3, 12, 5, 4, 7
    u, delta, A, B, C, D = _scan_inputs(rows, length, inner, d_state, masked)
    y = selective_scan_batched(u, delta, A, B, C, D)[:, masked:]
    cut = [x[:, masked:].detach().requires_grad_() for x in (u, delta, B, C)]
    y_cut = selective_scan_batched(cut[0], cut[1], A, cut[2], cut[3], D)
    assert torch.equal(y, y_cut)
    grad_y = torch.randn(rows, length - masked, inner)
    gu, gB = torch.autograd.grad(y, (u, B), grad_y)
    gu_cut, gB_cut = torch.autograd.grad(y_cut, (cut[0], cut[2]), grad_y)
    assert torch.equal(gu[:, masked:], gu_cut) and torch.equal(gB[:, masked:], gB_cut)
    assert torch.count_nonzero(gu[:, :masked]) == 0 and torch.count_nonzero(gB[:, :masked]) == 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_batched_scan_keeps_the_reference_dtype_behaviour(dtype):
    args = [a.detach().to(dtype) for a in _scan_inputs(2, 5, 4, 3)]
    ref, new = selective_scan_reference(*args), selective_scan_batched(*args)
    assert new.dtype == ref.dtype == dtype
    torch.testing.assert_close(new.double(), ref.double(), rtol=1e-2 if dtype == torch.bfloat16 else 1e-5,
                               atol=1e-2 if dtype == torch.bfloat16 else 1e-5)


@pytest.mark.parametrize("bimamba", [False, True], ids=["uni", "bi"])
def test_mamba_batched_and_reference_scans_agree(bimamba):
    torch.manual_seed(0)
    mixer = Mamba(16, d_state=8, bimamba=bimamba)
    assert mixer.scan == "batched" and selective_scan is SCANS["batched"]
    x = torch.randn(3, 20, 16, requires_grad=True)
    keep = torch.arange(20).view(1, -1) >= torch.tensor([[0], [9], [17]])
    outs = []
    for name in ("batched", "reference"):
        mixer.scan = name
        mixer.zero_grad()
        out = mixer(x, keep)
        (out * keep.unsqueeze(-1)).square().sum().backward()
        outs.append((out[keep], x.grad.clone(), [p.grad.clone() for p in mixer.parameters()]))
        x.grad = None
    torch.testing.assert_close(outs[0][0], outs[1][0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(outs[0][1], outs[1][1], rtol=1e-5, atol=1e-5)
    for a, b in zip(outs[0][2], outs[1][2]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="scan must be one of"):
        Mamba(16, scan="fast")
