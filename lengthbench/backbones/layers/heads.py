"""Output heads of DeMo's decoder (``GMMPredictor`` / ``GMMPredictor_dense``; same parameter names).

Scales are Laplace scales ``ELU(·) + 1 + 1e-4`` (always positive).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .mlp import mlp

__all__ = ["ModeHead", "DenseModeHead", "laplace_scale"]


def laplace_scale(raw: Tensor) -> Tensor:
    """Positive Laplace scale from a raw output: ``ELU(raw) + 1 + 1e-4``."""
    return F.elu(raw, alpha=1.0) + 1.0 + 1e-4


class ModeHead(nn.Module):
    """One token per mode → whole trajectory. ``[B, K, D] -> traj [B,K,T,2], logits [B,K], scale [B,K,T,2]``."""

    def __init__(self, dim: int, t_fut: int, hidden: int = 256, score_hidden: int = 64) -> None:
        super().__init__()
        self.t_fut = t_fut
        self.gaussian = mlp(dim, hidden, 2 * t_fut)
        self.score = mlp(dim, score_hidden, 1)
        self.scale = mlp(dim, hidden, 2 * t_fut)

    def forward(self, tokens: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        batch, modes, _ = tokens.shape
        traj = self.gaussian(tokens).view(batch, modes, self.t_fut, 2)
        scale = laplace_scale(self.scale(tokens)).view(batch, modes, self.t_fut, 2)
        return traj, self.score(tokens).squeeze(-1), scale


class DenseModeHead(nn.Module):
    """One token per (mode, query) → that query's ``steps`` future steps (DeMo: one step per token).

    ``[B, K, Q, D] -> traj [B,K,Q·steps,2], logits [B,K], scale [B,K,Q·steps,2]``. The mode score
    comes from a max-pool of the mode's tokens over time.
    """

    def __init__(self, dim: int, hidden: int = 64, steps: int = 1) -> None:
        super().__init__()
        self.steps = steps
        self.gaussian = mlp(dim, hidden, 2 * steps)
        self.score = mlp(dim, hidden, 1)
        self.scale = mlp(dim, hidden, 2 * steps)

    def forward(self, tokens: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        batch, modes, queries, _ = tokens.shape
        traj = self.gaussian(tokens).view(batch, modes, queries * self.steps, 2)
        scale = laplace_scale(self.scale(tokens)).view(batch, modes, queries * self.steps, 2)
        logits = self.score(tokens.max(dim=2).values).squeeze(-1)
        return traj, logits, scale
