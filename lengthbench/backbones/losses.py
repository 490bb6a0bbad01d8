"""DeMo's training losses, one per function (``trainer_forecast.cal_loss``, ``LaplaceNLLLoss``).

Shapes: B samples, K modes, T future steps. ``valid`` ``[B, T]`` masks target steps; every mean
is over valid elements only, so with a fully valid focal future (AV2) each value equals DeMo's
unmasked one. A term with no valid element is 0 (and keeps the graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "mode_l2_distance",
    "best_mode",
    "masked_smooth_l1",
    "wta_smooth_l1",
    "mode_cross_entropy",
    "laplace_nll",
]


def mode_l2_distance(traj: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Sum over valid steps of the L2 error of each mode: traj ``[B,K,T,2]``, target ``[B,T,2]`` → ``[B,K]``."""
    err = torch.linalg.vector_norm(traj - target.unsqueeze(1), dim=-1)  # [B, K, T]
    if valid is not None:
        err = err * valid.unsqueeze(1).to(err.dtype)
    return err.sum(-1)


def best_mode(traj: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Index ``[B]`` of the mode with the smallest summed L2 error (winner-takes-all)."""
    return mode_l2_distance(traj, target, valid).argmin(dim=-1)


def masked_smooth_l1(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Smooth-L1 (β = 1) averaged over the coordinates of valid steps. pred, target ``[..., 2]``; valid ``[...]``."""
    if valid is None:
        return F.smooth_l1_loss(pred, target)
    weight = valid.unsqueeze(-1).to(pred.dtype).expand_as(pred)
    loss = F.smooth_l1_loss(pred, target, reduction="none")
    return (loss * weight).sum() / weight.sum().clamp(min=1.0)


def wta_smooth_l1(traj: Tensor, target: Tensor, best: Tensor, valid: Tensor | None = None) -> Tensor:
    """Smooth-L1 of the best mode only: traj ``[B,K,T,2]``, target ``[B,T,2]``, best ``[B]``."""
    chosen = traj[torch.arange(traj.shape[0], device=traj.device), best]
    return masked_smooth_l1(chosen, target, valid)


def mode_cross_entropy(logits: Tensor, best: Tensor, label_smoothing: float = 0.2) -> Tensor:
    """Cross-entropy of the mode logits ``[B,K]`` against the best mode ``[B]`` (label smoothing 0.2)."""
    return F.cross_entropy(logits, best.detach(), label_smoothing=label_smoothing)


def laplace_nll(traj: Tensor, scale: Tensor, logits: Tensor, target: Tensor, valid: Tensor | None = None,
                soft_weight: float = 0.5) -> Tensor:
    """DeMo's Laplace loss: per sample, the mean Laplace NLL of the best mode plus
    ``soft_weight`` × the soft cross-entropy with targets ``softmax(-ΣL2 / T)``; averaged over B.

    traj, scale ``[B,K,T,2]``; logits ``[B,K]``; target ``[B,T,2]``; valid ``[B,T]``.
    """
    batch, _, steps, _ = traj.shape
    dist = mode_l2_distance(traj, target, valid)  # [B, K]
    best = dist.argmin(dim=-1)
    rows = torch.arange(batch, device=traj.device)
    loc, sig = traj[rows, best], scale[rows, best]  # [B, T, 2]
    # Clamp the scale's value but not its gradient (as DeMo does with an in-place clamp under no_grad).
    sig = sig + (sig.detach().clamp(min=1e-6) - sig.detach())
    nll = torch.log(2 * sig) + (target - loc).abs() / sig  # [B, T, 2]
    if valid is None:
        nll_mean = nll.mean(dim=(1, 2))
    else:
        weight = valid.unsqueeze(-1).to(nll.dtype).expand_as(nll)
        nll_mean = (nll * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp(min=1.0)
    soft_target = F.softmax(-dist / steps, dim=-1).detach()
    soft_ce = -(soft_target * F.log_softmax(logits, dim=-1)).sum(-1)
    return (nll_mean + soft_weight * soft_ce).mean()
