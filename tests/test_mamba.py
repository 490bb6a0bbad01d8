"""The pure-PyTorch Mamba: parameter names, init, gradients, and masking equals truncation."""

from __future__ import annotations

import math

import pytest
import torch

from lengthbench.backbones.layers.mamba import (
    Mamba,
    MambaBlock,
    _SelectiveScan,
    causal_depthwise_conv,
    has_cuda_kernel,
    run_mamba_stack,
)
from lengthbench.backbones.layers.mlp import DropPath
from lengthbench.backbones.layers.norms import LengthNorm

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
