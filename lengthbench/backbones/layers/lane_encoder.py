"""PointNet-like lane encoder (DeMo's ``LaneEmbeddingLayer``; same parameter names).

Per lane: points ``[P, 3]`` → Conv1d 3→c1 (BatchNorm, ReLU) → c1→c2 → max-pool over points →
concat (global, local) → Conv1d 2·c2→c2 (BatchNorm, ReLU) → c2→D → max-pool → one token ``[D]``.
BatchNorm is kept for checkpoint compatibility: in training mode its statistics include padded
lanes (as in DeMo), so batch composition matters in training; in eval mode each lane's token
depends on that lane only. Lanes do not depend on the observation length at all.

**Blank lanes computed once (CPU).** A lane whose input is all zeros (a padding slot: DeMo's lane
features of an empty slot are zero points with a zero validity flag) goes through the network as
the same row as every other blank lane. On CPU, where a third of the sim datasets' lane slots
are padding and the encoder is a large part of a compact model's step, the blank lanes are encoded
as **one** representative lane whose rows count as many times as there are blank lanes in the
BatchNorm statistics (training: batch mean and biased variance for the output, unbiased variance
for the running estimate, exactly as ``nn.BatchNorm1d`` over every row) and whose output is given
to every blank lane (its gradient is their sum). So the tokens, the running statistics and the
gradients are those of the dense pass, up to float rounding (tested). On other devices the dense
pass runs: finding the blank lanes needs a host read, which costs more there than the padding.
``LaneEncoder.pack_blank`` (None: on CPU only) or a call's ``pack_blank`` overrides that choice.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["LaneEncoder", "set_blank_packing", "use_reference_norm", "weighted_batch_norm_reference"]


class LaneEncoder(nn.Module):
    """``[R, P, C_in] -> [R, D]``."""

    def __init__(self, in_channels: int = 3, out_channels: int = 128, hidden: tuple[int, int] = (128, 256)) -> None:
        super().__init__()
        c1, c2 = hidden
        self.first_conv = nn.Sequential(
            nn.Conv1d(in_channels, c1, 1), nn.BatchNorm1d(c1), nn.ReLU(inplace=True), nn.Conv1d(c1, c2, 1),
        )
        self.second_conv = nn.Sequential(
            nn.Conv1d(2 * c2, c2, 1), nn.BatchNorm1d(c2), nn.ReLU(inplace=True), nn.Conv1d(c2, out_channels, 1),
        )
        self.pack_blank: bool | None = None  # None: pack the blank lanes on CPU only

    def forward(self, points: Tensor, pack_blank: bool | None = None) -> Tensor:
        """Channel-last: the 1×1 convolutions run as matrix products (``F.linear`` on the Conv1d
        weights, same parameters), which on CPU is several times faster than the convolution
        kernels, backwards especially; BatchNorm over ``[R·P, C]`` has DeMo's statistics.

        ``pack_blank`` (default: ``self.pack_blank``, else on CPU) encodes the all-zero lanes once
        (module docstring)."""
        if pack_blank is None:
            pack_blank = self.pack_blank if self.pack_blank is not None else points.device.type == "cpu"
        if not pack_blank or points.shape[0] < 2:
            return self._encode(points, None)
        blank = ~points.flatten(1).ne(0).any(dim=1)  # [R]
        filled = (~blank).nonzero().squeeze(-1)  # the one host read
        num_blank = points.shape[0] - filled.numel()
        if num_blank < 2:  # nothing to share
            return self._encode(points, None)
        # the representative: the blank lanes' mean (zeros), so each gets 1/n of its input gradient
        blank_weight = blank.to(points.dtype).view(-1, *([1] * (points.dim() - 1))) / num_blank
        representative = (points * blank_weight).sum(dim=0, keepdim=True)
        rows = torch.cat([points.index_select(0, filled), representative])
        stats_dtype = torch.promote_types(points.dtype, torch.float32)
        weight = torch.ones(rows.shape[0], device=points.device, dtype=stats_dtype)
        weight[-1] = num_blank
        tokens = self._encode(rows, weight, total_lanes=points.shape[0])  # [F + 1, D]
        out = tokens[-1:].expand(points.shape[0], -1)  # every blank lane: the representative's token
        return out.index_copy(0, filled, tokens[:-1])

    def _encode(self, points: Tensor, lane_weight: Tensor | None, total_lanes: int = 0) -> Tensor:
        """``[R, P, C_in] → [R, D]``; ``lane_weight`` ``[R]``: how many lanes each row stands for in
        the BatchNorm statistics (None: one each), ``total_lanes`` their sum (a host int)."""
        num_points = points.shape[1]
        weights = None
        if lane_weight is not None:
            weights = (lane_weight.repeat_interleave(num_points), total_lanes * num_points)
        local = self._run(self.first_conv, points, weights)  # [R, P, c2]
        pooled = local.max(dim=1, keepdim=True).values  # [R, 1, c2]
        # Conv1d(2·c2 → c2) on concat(pooled broadcast, local), without building the concat:
        # W·[g; l] = W_g·g + W_l·l, the global part once per lane.
        mix = self.second_conv[0]
        weight = mix.weight.squeeze(-1)
        c2 = local.shape[-1]
        x = F.linear(local, weight[:, c2:], mix.bias) + F.linear(pooled, weight[:, :c2])
        feat = self._run(self.second_conv[1:], x, weights)
        return feat.max(dim=1).values

    @staticmethod
    def _run(layers: nn.Sequential, x: Tensor, weights: tuple[Tensor, int] | None) -> Tensor:
        """``[R, P, C] → [R, P, C']`` through Conv1d(1×1) / BatchNorm1d / ReLU layers; ``weights``:
        (per-row weight ``[R·P]``, their sum) for the BatchNorm statistics, or None."""
        for layer in layers:
            if isinstance(layer, nn.Conv1d):
                x = F.linear(x, layer.weight.squeeze(-1), layer.bias)
            elif isinstance(layer, nn.BatchNorm1d):
                flat = x.reshape(-1, x.shape[-1])
                flat = layer(flat) if weights is None else _weighted_batch_norm(layer, flat, *weights)
                x = flat.view_as(x)
            else:
                x = layer(x)
        return x


def set_blank_packing(root: nn.Module, enabled: bool | None) -> nn.Module:
    """Set ``pack_blank`` on every ``LaneEncoder`` under ``root`` (False: the dense pass on every
    device, e.g. to count the model's FLOPs; None: the default, CPU only). Returns ``root``."""
    for module in root.modules():
        if isinstance(module, LaneEncoder):
            module.pack_blank = enabled
    return root


def _weighted_batch_norm(norm: nn.BatchNorm1d, x: Tensor, weight: Tensor, total: int) -> Tensor:
    """``norm(x)`` as if row i of ``x`` ``[N, C]`` appeared ``weight[i]`` times in the batch
    (``total`` = their sum, a host int).

    Training (or no running statistics): batch statistics over the weighted rows, accumulated in
    float32 at least (as BatchNorm does for half inputs), by ``_WeightedBatchNorm``; the running
    estimate is updated as ``nn.BatchNorm1d`` would over the expanded batch (unbiased variance, its
    momentum or cumulative average). Otherwise: the running statistics, as ``norm`` does."""
    batch_stats = norm.training or norm.running_mean is None
    if not batch_stats:
        return norm(x)
    if total <= 1:  # as nn.BatchNorm1d: one value per channel cannot be normalised
        raise ValueError(f"Expected more than 1 value per channel when training, got input size {list(x.shape)}")
    dtype = torch.promote_types(x.dtype, torch.float32)
    x_in = x
    gamma = norm.weight.to(dtype) if norm.affine else None
    beta = norm.bias.to(dtype) if norm.affine else None
    if _REFERENCE_NORM:
        out, mean, var = weighted_batch_norm_reference(x.to(dtype), weight.to(dtype), gamma, beta, total, norm.eps)
    else:
        out, mean, var = _WeightedBatchNorm.apply(x.to(dtype), weight.to(dtype), gamma, beta, total, norm.eps)
    if norm.training and norm.track_running_stats and norm.running_mean is not None:
        with torch.no_grad():
            norm.num_batches_tracked.add_(1)
            momentum = (1.0 / float(norm.num_batches_tracked) if norm.momentum is None else norm.momentum)
            norm.running_mean.mul_(1 - momentum).add_(mean.detach(), alpha=momentum)
            unbiased = var.detach() * (total / (total - 1))
            norm.running_var.mul_(1 - momentum).add_(unbiased, alpha=momentum)
    return out.to(x_in.dtype)


_REFERENCE_NORM = False  # True: weighted_batch_norm_reference (tests and benchmarks/bench_compact_step.py)


def use_reference_norm(enabled: bool) -> None:
    """Compute the packed pass's weighted BatchNorm with ``weighted_batch_norm_reference`` (True) or
    ``_WeightedBatchNorm`` (False, the default); for the benchmark that compares the two."""
    global _REFERENCE_NORM
    _REFERENCE_NORM = bool(enabled)


def weighted_batch_norm_reference(x: Tensor, w: Tensor, gamma: Tensor | None, beta: Tensor | None, total: int,
                                  eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """``_WeightedBatchNorm`` written as plain tensor operations, autograd doing the backward (the
    implementation before December 24): (y, μ, σ²)."""
    weights = w.unsqueeze(-1)
    mean = (weights * x).sum(0) / total
    var = (weights * (x - mean).square()).sum(0) / total
    out = (x - mean) * torch.rsqrt(var + eps)
    if gamma is not None:
        out = out * gamma + beta
    return out, mean, var


class _WeightedBatchNorm(torch.autograd.Function):
    """Batch normalisation of ``x`` ``[N, C]`` whose row i counts ``w[i]`` times (``total`` = Σ w),
    forward and backward in a few whole-tensor passes.

    Forward: μ = Σ wᵢxᵢ / T, σ² = Σ wᵢ(xᵢ − μ)² / T (the weighted sums as matrix-vector products),
    x̂ = (x − μ) / √(σ² + ε), y = γ x̂ + β. Backward, for the output gradient g (a packed row's g is
    already the sum over the rows it stands for): dxᵢ = γ/√(σ² + ε) · (gᵢ − wᵢ Σg / T − wᵢ x̂ᵢ Σ(g x̂) / T),
    dγ = Σ g x̂, dβ = Σ g — the dense BatchNorm gradient summed over each row's copies. By count of
    their operations, the autograd graph of the same formula (``weighted_batch_norm_reference``)
    makes about 25 passes over ``[N, C]`` forward and backward (a compact model's lane encoder sees
    N ≈ 40,000 points per batch) and this about 11; measured, 1.04× per bench Ori step. Returns
    (y, μ, σ²); μ and σ² (biased) are for the running statistics and carry no gradient."""

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, gamma: Tensor | None, beta: Tensor | None, total: int, eps: float):
        mean = (w @ x) / total  # [C]
        xhat = x - mean
        var = (w @ xhat.square()) / total
        inv_std = torch.rsqrt(var + eps)
        xhat.mul_(inv_std)
        out = xhat if gamma is None else torch.addcmul(beta, xhat, gamma)
        ctx.save_for_backward(xhat, w, inv_std, gamma)
        ctx.total = total
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    def backward(ctx, grad_out: Tensor, _grad_mean: Tensor, _grad_var: Tensor):
        xhat, w, inv_std, gamma = ctx.saved_tensors
        sum_g = grad_out.sum(0)  # [C]: dβ
        sum_gx = (grad_out * xhat).sum(0)  # [C]: dγ
        scale = inv_std if gamma is None else gamma * inv_std
        # correction = w ⊗ (Σg / T) + (w x̂) ⊙ (Σg x̂ / T), times the scale
        correction = torch.addcmul(sum_g * (scale / ctx.total), xhat, sum_gx * (scale / ctx.total))
        correction.mul_(w.unsqueeze(1))
        grad_x = torch.mul(grad_out, scale).sub_(correction)
        grad_gamma = sum_gx if gamma is not None and ctx.needs_input_grad[2] else None
        grad_beta = sum_g if gamma is not None and ctx.needs_input_grad[3] else None
        return grad_x, None, grad_gamma, grad_beta, None, None
