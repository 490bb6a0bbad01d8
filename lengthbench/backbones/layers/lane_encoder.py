"""PointNet-like lane encoder (DeMo's ``LaneEmbeddingLayer``; same parameter names).

Per lane: points ``[P, 3]`` → Conv1d 3→c1 (BatchNorm, ReLU) → c1→c2 → max-pool over points →
concat (global, local) → Conv1d 2·c2→c2 (BatchNorm, ReLU) → c2→D → max-pool → one token ``[D]``.
BatchNorm is kept for checkpoint compatibility: in training mode its statistics include padded
lanes (as in DeMo), so batch composition matters in training; in eval mode each lane's token
depends on that lane only. Lanes do not depend on the observation length at all.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["LaneEncoder"]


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

    def forward(self, points: Tensor) -> Tensor:
        num_points = points.shape[1]
        local = self.first_conv(points.transpose(1, 2))  # [R, c2, P]
        pooled = local.max(dim=2, keepdim=True).values
        feat = self.second_conv(torch.cat([pooled.expand(-1, -1, num_points), local], dim=1))
        return feat.max(dim=2).values
