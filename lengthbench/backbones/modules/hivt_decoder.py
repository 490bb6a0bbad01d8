"""HiVT's MLP decoder (``lengthbench.backbones.hivt``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

if TYPE_CHECKING:  # the config lives with the model that glues these parts
    from ..hivt import HiVTConfig

__all__ = ["MLPDecoder"]


class MLPDecoder(nn.Module):
    """HiVT's MLP decoder: ``local [R, D]``, ``global [R, K, D]`` → loc, scale ``[R, K, T_f, 2]``, pi ``[R, K]``."""

    def __init__(self, c: HiVTConfig) -> None:
        super().__init__()
        dim, self.t_fut, self.min_scale, self.loc_scale = c.hidden, c.t_fut, c.min_scale, c.loc_scale
        self.aggr_embed = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True))
        self.loc = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                 nn.Linear(dim, 2 * c.t_fut))
        self.scale = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                   nn.Linear(dim, 2 * c.t_fut))
        self.pi = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, 1))

    def forward(self, local: Tensor, global_embed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        local = local.unsqueeze(-2).expand_as(global_embed)
        pi = self.pi(torch.cat([local, global_embed], dim=-1)).squeeze(-1)
        out = self.aggr_embed(torch.cat([global_embed, local], dim=-1))
        loc = self.loc(out).unflatten(-1, (self.t_fut, 2))
        if self.loc_scale != 1.0:
            loc = loc * self.loc_scale
        scale = F.elu(self.scale(out), alpha=1.0).unflatten(-1, (self.t_fut, 2)) + 1.0 + self.min_scale
        return loc, scale, pi
