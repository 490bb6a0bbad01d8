"""HiVT's input embeddings (Zhou et al., CVPR 2022), written for lengthbench.

* ``SingleInputEmbedding``: one continuous input → ``Linear → LN → ReLU → Linear → LN → ReLU →
  Linear → LN`` (HiVT embeds an agent's own per-step displacement with it).
* ``MultipleInputEmbedding``: several continuous inputs, each through ``Linear → LN → ReLU →
  Linear``; the results are summed, categorical embeddings (already looked up) are added, and the
  sum goes through ``LN → ReLU → Linear → LN`` (HiVT embeds neighbours, lane vectors and relative
  poses with it).

Also ``rotate_to_local``: express scene-frame vectors in an agent's local frame.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

__all__ = ["SingleInputEmbedding", "MultipleInputEmbedding", "rotate_to_local", "rotate_to_scene"]


def rotate_to_local(vec: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """``R(θ)ᵀ v``: a scene-frame vector ``[..., 2]`` in the frame rotated by θ (cos/sin ``[...]``)."""
    x, y = vec[..., 0], vec[..., 1]
    return torch.stack([cos * x + sin * y, cos * y - sin * x], dim=-1)


def rotate_to_scene(vec: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """``R(θ) v``: the inverse of ``rotate_to_local``."""
    x, y = vec[..., 0], vec[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


class SingleInputEmbedding(nn.Module):
    """``[..., C] -> [..., D]`` (keys ``embed.0`` … ``embed.7``)."""

    def __init__(self, in_channels: int, dim: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.Linear(in_channels, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            nn.Linear(dim, dim), nn.LayerNorm(dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.embed(x)


class MultipleInputEmbedding(nn.Module):
    """``[x_1 [..., C_1], x_2 [..., C_2], …]`` (+ categorical ``[..., D]`` terms) ``-> [..., D]``."""

    def __init__(self, in_channels: Sequence[int], dim: int) -> None:
        super().__init__()
        self.module_list = nn.ModuleList(
            nn.Sequential(nn.Linear(c, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
            for c in in_channels
        )
        self.aggr_embed = nn.Sequential(nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, dim),
                                        nn.LayerNorm(dim))

    def forward(self, continuous: Sequence[Tensor], categorical: Sequence[Tensor] = ()) -> Tensor:
        if len(continuous) != len(self.module_list):
            raise ValueError(f"MultipleInputEmbedding expects {len(self.module_list)} inputs, got {len(continuous)}")
        out = self.module_list[0](continuous[0])
        for module, x in zip(self.module_list[1:], continuous[1:], strict=True):
            out = out + module(x)
        for extra in categorical:
            out = out + extra
        return self.aggr_embed(out)
