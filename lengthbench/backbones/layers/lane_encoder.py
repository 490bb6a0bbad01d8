"""PointNet-like lane encoder (DeMo's ``LaneEmbeddingLayer``; same parameter names).

Per lane: points ``[P, 3]`` → Conv1d 3→c1 (BatchNorm, ReLU) → c1→c2 → max-pool over points →
concat (global, local) → Conv1d 2·c2→c2 (BatchNorm, ReLU) → c2→D → max-pool → one token ``[D]``.
BatchNorm is kept for checkpoint compatibility: in training mode its statistics include padded
lanes (as in DeMo), so batch composition matters in training; in eval mode each lane's token
depends on that lane only. Lanes do not depend on the observation length at all.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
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
        """Channel-last: the 1×1 convolutions run as matrix products (``F.linear`` on the Conv1d
        weights, same parameters), which on CPU is several times faster than the convolution
        kernels, backwards especially; BatchNorm over ``[R·P, C]`` has DeMo's statistics."""
        num_points = points.shape[1]
        local = self._run(self.first_conv, points)  # [R, P, c2]
        pooled = local.max(dim=1, keepdim=True).values
        feat = self._run(self.second_conv, torch.cat([pooled.expand(-1, num_points, -1), local], dim=-1))
        return feat.max(dim=1).values

    @staticmethod
    def _run(layers: nn.Sequential, x: Tensor) -> Tensor:
        """``[R, P, C] → [R, P, C']`` through (Conv1d(1×1), BatchNorm1d, ReLU, Conv1d(1×1))."""
        for layer in layers:
            if isinstance(layer, nn.Conv1d):
                x = F.linear(x, layer.weight.squeeze(-1), layer.bias)
            elif isinstance(layer, nn.BatchNorm1d):
                x = layer(x.reshape(-1, x.shape[-1])).view_as(x)
            else:
                x = layer(x)
        return x
