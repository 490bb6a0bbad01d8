"""Mamba (selective state-space) blocks in pure PyTorch, with DeMo / VideoMamba parameter names.

``Mamba`` is the mixer (``mixer.in_proj``, ``mixer.conv1d``, ``mixer.x_proj``, ``mixer.dt_proj``,
``mixer.A_log``, ``mixer.D``, ``mixer.out_proj``; with ``bimamba=True`` also ``conv1d_b``,
``x_proj_b``, ``dt_proj_b``, ``A_b_log``, ``D_b``), ``MambaBlock`` wraps it as
add → RMSNorm → mixer (``norm.weight``) with the residual kept in fp32, and ``run_mamba_stack``
runs a list of blocks and the final fused add + norm.

The scan is the per-step recurrence ``h ← exp(Δ·A)·h + Δ·B·x``, ``y = C·h + D·x``, gated by
``SiLU(z)`` (a log-step doubling scan was tried in the DeMo study and was 2–6× slower on CPU).
``Mamba(scan="batched")`` (the default) runs it as ``scan.selective_scan_batched``: the same
recurrence with everything but one fused op per step batched over time chunks, E-innermost
layout; ``scan="reference"`` runs ``selective_scan_reference``, the original per-step loop, kept as
the reference the tests and ``benchmarks/bench_scan.py`` compare against.
When ``mamba_ssm`` is importable and the tensors are on CUDA, its ``selective_scan_fn`` kernel
replaces the loop (optional; the import is guarded).

**Masking equals truncation.** ``keep`` ``[R, L]`` marks the steps a row keeps (the newest
``obs_len`` ones). At the other steps Δ is set to 0 (so ``exp(Δ·A) = 1`` and ``Δ·B·x = 0``: the
state passes through untouched) and the convolution input is zeroed (exactly what the zero padding
of a shorter sequence would give). Kept steps therefore see exactly what they would see if the
older steps had been cut off; outputs *at* masked steps are meaningless and must be ignored.
"""

from __future__ import annotations

import math
from enum import unique
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...core.method import Choice
from .mlp import DropPath
from .norms import RMSNorm, fused_add_norm
from .scan import selective_scan_batched

__all__ = ["Mamba", "MambaBlock", "run_mamba_stack", "selective_scan", "selective_scan_reference", "SCANS",
           "causal_depthwise_conv", "has_cuda_kernel", "SSMInit", "apply_ssm_init"]


@unique
class SSMInit(Choice):
    """How a model's Mamba Δ projections (``dt_proj``) start (``DeMoConfig.ssm_init``, ``TBMConfig.ssm_init``).

    ``DEMO``: as DeMo's blanket Xavier pass leaves them (zero bias: Δ ≈ 0.69, short memory).
    ``MAMBA``: Mamba's own Δ init re-applied after that pass (``Mamba.reset_ssm_parameters``: long memory).
    """

    DEMO = "demo"
    MAMBA = "mamba"


@torch.no_grad()
def apply_ssm_init(model: nn.Module, ssm_init: SSMInit) -> None:
    """After the owner's blanket initialisation: with ``SSMInit.MAMBA`` re-apply every Mamba's Δ init."""
    if ssm_init == SSMInit.MAMBA:
        for module in model.modules():
            if isinstance(module, Mamba):
                module.reset_ssm_parameters()

try:  # optional CUDA kernel (state-spaces/mamba or the VideoMamba fork)
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan
except (ImportError, OSError):  # package missing, or its compiled CUDA extension cannot be loaded
    _cuda_selective_scan = None


def has_cuda_kernel() -> bool:
    """True when ``mamba_ssm``'s selective-scan kernel could be imported."""
    return _cuda_selective_scan is not None


class _SelectiveScan(torch.autograd.Function):
    """``h_t = exp(Δ_t A) ⊙ h_{t-1} + Δ_t u_t B_t``, ``y_t = C_t · h_t`` with a hand-written backward.

    Both directions loop over steps on ``[R, E, S]`` tiles that stay in cache; generic autograd
    over the same loop spends most of its time on full-size temporaries. The states ``h_t`` are
    kept for the backward pass (``[L, R, E, S]``).
    """

    @staticmethod
    def forward(ctx, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
        rows, length, inner = u.shape
        states = u.new_empty(length, rows, inner, A.shape[1])
        y = u.new_empty(rows, length, inner)
        h = u.new_zeros(rows, inner, A.shape[1])
        delta_u = delta * u
        for t in range(length):
            h.mul_(torch.exp(delta[:, t, :, None] * A)).addcmul_(delta_u[:, t, :, None], B[:, t, None, :])
            states[t] = h
            y[:, t] = torch.bmm(h, C[:, t, :, None]).squeeze(-1)
        ctx.save_for_backward(u, delta, A, B, C, states)
        return y

    @staticmethod
    def backward(ctx, grad_y: Tensor):
        u, delta, A, B, C, states = ctx.saved_tensors
        rows, length, inner = u.shape
        grad_y = grad_y.contiguous()
        du, ddelta = torch.empty_like(u), torch.empty_like(delta)
        dB, dC = torch.empty_like(B), torch.empty_like(C)
        dA = torch.zeros_like(A)
        dh = u.new_zeros(rows, inner, A.shape[1])  # dL/dh_t, accumulated backwards in time
        for t in range(length - 1, -1, -1):
            g_t, d_t, u_t = grad_y[:, t], delta[:, t], u[:, t]
            dh.addcmul_(g_t[:, :, None], C[:, t, None, :])
            dC[:, t] = torch.bmm(states[t].transpose(1, 2), g_t[:, :, None]).squeeze(-1)
            dh_b = torch.bmm(dh, B[:, t, :, None]).squeeze(-1)  # [R, E]
            dB[:, t] = torch.bmm(dh.transpose(1, 2), (d_t * u_t)[:, :, None]).squeeze(-1)
            du[:, t] = dh_b * d_t
            dh.mul_(torch.exp(d_t[:, :, None] * A))  # now dL/dh_{t-1} (before step t-1's own term)
            if t > 0:
                g = dh * states[t - 1]  # dL/d(Δ_t A), elementwise
                ddelta[:, t] = dh_b * u_t + (g * A).sum(-1)
                dA.add_(torch.bmm(g.permute(1, 2, 0), d_t.t()[:, :, None]).squeeze(-1))
            else:  # h_{-1} = 0: the decay does not matter at the first step
                ddelta[:, t] = dh_b * u_t
        return du, ddelta, dA, dB, dC


def selective_scan_reference(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor) -> Tensor:
    """Sequential selective scan (the semantics of ``mamba_ssm``'s ``selective_scan_ref``); the reference.

    Args:
        u: ``[R, L, E]`` input; delta: ``[R, L, E]`` step sizes (already softplus'ed and masked);
        A: ``[E, S]``; B, C: ``[R, L, S]``; D: ``[E]``.
    Returns:
        ``[R, L, E]``: ``y_t = C_t · h_t + D ⊙ u_t`` with ``h_t = exp(Δ_t A) ⊙ h_{t-1} + Δ_t u_t B_t``.
    """
    dtype = u.dtype
    args = (u.float().contiguous(), delta.float().contiguous(), A.float(), B.float().contiguous(),
            C.float().contiguous())
    with torch.autocast(device_type=u.device.type, enabled=False):  # fp32 forward and backward under AMP
        if torch.is_grad_enabled() and any(x.requires_grad for x in (u, delta, A, B, C)):
            y = _SelectiveScan.apply(*args)
        else:
            y = _scan_forward_only(*args)
        return (y + u.float() * D.float()).to(dtype)


SCANS = {"batched": selective_scan_batched, "reference": selective_scan_reference}
selective_scan = selective_scan_batched  # the default (same arguments and semantics as the reference)


def _scan_forward_only(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
    """``_SelectiveScan.forward`` without keeping the states (inference): same arithmetic, less memory."""
    rows, length, inner = u.shape
    y = u.new_empty(rows, length, inner)
    h = u.new_zeros(rows, inner, A.shape[1])
    delta_u = delta * u
    for t in range(length):
        h.mul_(torch.exp(delta[:, t, :, None] * A)).addcmul_(delta_u[:, t, :, None], B[:, t, None, :])
        y[:, t] = torch.bmm(h, C[:, t, :, None]).squeeze(-1)
    return y


def causal_depthwise_conv(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """Causal depthwise convolution along time: x ``[R, L, E]``, weight ``[E, 1, K]`` → ``[R, L, E]``.

    ``out_t = bias + Σ_k weight[:, 0, k] · x_{t-K+1+k}`` with zeros before the start (as
    ``nn.Conv1d(padding=K-1)`` keeping the first L outputs); shifted multiply-adds are much faster
    than the CPU depthwise-convolution kernels, especially backwards.
    """
    length, width = x.shape[1], weight.shape[-1]
    padded = F.pad(x, (0, 0, width - 1, 0))
    out = padded[:, width - 1:] * weight[:, 0, width - 1]
    for k in range(width - 1):
        out = torch.addcmul(out, padded[:, k: k + length], weight[:, 0, k])
    return out + bias if bias is not None else out


class Mamba(nn.Module):
    """The Mamba mixer, ``[R, L, D] -> [R, L, D]`` (optionally bidirectional: outputs summed).

    Args:
        d_model: D. d_state: S (16). d_conv: convolution width (4). expand: E = expand·D.
        dt_rank: rank of the Δ projection (``None``: ceil(D/16), 8 for D=128).
        bimamba: add a reverse-time scan with its own ``_b`` parameters (VideoMamba fork).
        use_cuda_kernel: use ``mamba_ssm``'s kernel for CUDA tensors when it is importable.
        scan: ``"batched"`` (default, ``scan.selective_scan_batched``) or ``"reference"`` (the
            per-step loop); the attribute ``scan`` may be changed after construction.
    """

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: int | None = None, bimamba: bool = False, dt_min: float = 1e-3,
                 dt_max: float = 0.1, dt_init_floor: float = 1e-4, use_cuda_kernel: bool = True,
                 scan: str = "batched") -> None:
        super().__init__()
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = expand * d_model
        self.dt_rank = dt_rank if dt_rank is not None else math.ceil(d_model / 16)
        self.bimamba = bimamba
        self.use_cuda_kernel = use_cuda_kernel
        if scan not in SCANS:
            raise ValueError(f"scan must be one of {sorted(SCANS)}, not {scan!r}")
        self.scan = scan
        self._dt_range = (dt_min, dt_max, dt_init_floor)

        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        self.conv1d = self._make_conv()
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        self.A_log = nn.Parameter(torch.empty(self.d_inner, d_state))
        self.D = nn.Parameter(torch.empty(self.d_inner))
        if bimamba:
            self.A_b_log = nn.Parameter(torch.empty(self.d_inner, d_state))
            self.conv1d_b = self._make_conv()
            self.x_proj_b = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
            self.dt_proj_b = nn.Linear(self.dt_rank, self.d_inner, bias=True)
            self.D_b = nn.Parameter(torch.empty(self.d_inner))
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)
        self.reset_ssm_parameters()

    def _make_conv(self) -> nn.Conv1d:
        return nn.Conv1d(self.d_inner, self.d_inner, self.d_conv, groups=self.d_inner,
                         padding=self.d_conv - 1, bias=True)

    @torch.no_grad()
    def reset_ssm_parameters(self) -> None:
        """Mamba's init: Δ weight U(±rank^-½), Δ bias = softplus⁻¹(log-uniform in [dt_min, dt_max]),
        A_log = log(1..S), D = 1. Call again after any blanket re-initialisation of Linear layers."""
        dt_min, dt_max, floor = self._dt_range
        suffixes = ("", "_b") if self.bimamba else ("",)
        for sfx in suffixes:
            dt_proj: nn.Linear = getattr(self, f"dt_proj{sfx}")
            bound = self.dt_rank ** -0.5
            nn.init.uniform_(dt_proj.weight, -bound, bound)
            dt = torch.exp(torch.rand(self.d_inner) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
            dt = dt.clamp(min=floor)
            dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus
            a_log = getattr(self, "A_log" if sfx == "" else "A_b_log")
            a_log.copy_(torch.log(torch.arange(1, self.d_state + 1, dtype=torch.float32)).expand(self.d_inner, -1))
            getattr(self, f"D{sfx}").fill_(1.0)

    def _direction(self, x: Tensor, z: Tensor, keep: Tensor | None, sfx: str) -> Tensor:
        """One scan direction. x, z: ``[R, L, E]`` (x already zeroed at masked steps); returns ``[R, L, E]``."""
        conv: nn.Conv1d = getattr(self, f"conv1d{sfx}")
        x = F.silu(causal_depthwise_conv(x, conv.weight, conv.bias))
        dt, B, C = torch.split(getattr(self, f"x_proj{sfx}")(x), [self.dt_rank, self.d_state, self.d_state], -1)
        A = -torch.exp(getattr(self, "A_log" if sfx == "" else "A_b_log").float())
        D = getattr(self, f"D{sfx}").float()
        delta = F.softplus(getattr(self, f"dt_proj{sfx}")(dt))
        if keep is not None:
            delta = delta * keep.unsqueeze(-1).to(delta.dtype)
        if self.use_cuda_kernel and _cuda_selective_scan is not None and x.is_cuda:
            # Under bf16 autocast x and delta come out fp32 and B, C, z bf16, which the kernel's dtype
            # checks reject: like the PyTorch scans it runs in fp32, outside autocast (untested here:
            # no GPU; benchmarks/gpu_check.py checks it where one is lent).
            with torch.autocast(device_type="cuda", enabled=False):
                y = _cuda_selective_scan(
                    x.float().transpose(1, 2).contiguous(), delta.float().transpose(1, 2).contiguous(), A,
                    B.float().transpose(1, 2).contiguous(), C.float().transpose(1, 2).contiguous(), D,
                    z=z.float().transpose(1, 2).contiguous(), delta_bias=None, delta_softplus=False,
                )
            return y.transpose(1, 2).to(x.dtype)
        return SCANS[self.scan](x, delta, A, B, C, D) * F.silu(z)

    def forward(self, hidden: Tensor, keep: Tensor | None = None) -> Tensor:
        """hidden: ``[R, L, D]``; keep: ``[R, L]`` bool (None = all steps kept). Returns ``[R, L, D]``."""
        x, z = self.in_proj(hidden).chunk(2, dim=-1)
        if keep is not None:
            x = x * keep.unsqueeze(-1).to(x.dtype)  # zero conv input: masked steps act as padding
        y = self._direction(x, z, keep, "")
        if self.bimamba:
            flip_keep = keep.flip(1) if keep is not None else None
            y = y + self._direction(x.flip(1), z.flip(1), flip_keep, "_b").flip(1)
        return self.out_proj(y)


class MambaBlock(nn.Module):
    """add → RMSNorm → Mamba; returns ``(mixer output, fp32 residual)`` (DeMo's ``create_block``)."""

    def __init__(self, d_model: int, bimamba: bool, drop_path: float = 0.0, d_state: int = 16,
                 d_conv: int = 4, expand: int = 2, dt_rank: int | None = None, eps: float = 1e-5) -> None:
        super().__init__()
        self.mixer = Mamba(d_model, d_state=d_state, d_conv=d_conv, expand=expand, dt_rank=dt_rank, bimamba=bimamba)
        self.norm = RMSNorm(d_model, eps=eps)
        self.drop_path = DropPath(drop_path)

    def forward(self, hidden: Tensor, residual: Tensor | None,
                keep: Tensor | None = None) -> tuple[Tensor, Tensor]:
        # DeMo's first block adds no drop path to the input (the residual starts as the input itself).
        hidden = hidden if residual is None else self.drop_path(hidden)
        normed, residual = fused_add_norm(hidden, residual, self.norm)
        return self.mixer(normed, keep), residual


def run_mamba_stack(blocks: Sequence[MambaBlock], hidden: Tensor, final_norm: nn.Module,
                    drop_path: nn.Module, keep: Tensor | None = None,
                    obs_len: Tensor | int | None = None, last_only: bool = False) -> Tensor:
    """Blocks, then the final fused add + norm. ``[R, L, D] -> [R, L, D]`` (``[R, D]`` if ``last_only``).

    ``last_only`` normalises only the last step (the norm is per token, so this equals norming all
    steps and taking the last). ``obs_len`` ``[R]`` selects the rows' norms when ``final_norm`` is a
    length-specific ``LengthNorm``.
    """
    residual = None
    for block in blocks:
        hidden, residual = block(hidden, residual, keep)
    hidden = drop_path(hidden)
    if last_only:
        hidden, residual = hidden[:, -1], residual[:, -1]
    out, _ = fused_add_norm(hidden, residual, final_norm, obs_len)
    return out
