"""HiVT's temporal transformer over one agent's history, with masked steps as exact no-ops.

Per agent row: the per-step tokens ``[R, T, D]`` (from the agent–agent encoder), a learnable
[CLS] token appended after the newest step, a learned positional embedding, ``num_layers``
pre-norm transformer layers with a causal mask (step s sees steps ≤ s; [CLS] sees every step),
then a final norm; the output is the [CLS] token ``[R, D]``.

Differences from HiVT that make masking equal truncation (HiVT instead replaces padded steps by a
learnable padding token that the other steps *do* attend to, and indexes positions by absolute
step):

* Masked steps are **keys nobody attends to**: the attention mask removes them from every valid
  query's keys (bool mask → −∞ → weight exactly 0). A masked step's own query may only attend to
  itself, so no softmax row is empty (no NaN, finite gradients); its output is never read.
* Positions are indexed by **age** (0 = the newest step): step ``s`` of ``T`` gets row
  ``t_hist − T + s`` of the ``[t_hist + 1, D]`` table (HiVT's layout: the newest step is row
  ``t_hist − 1``, [CLS] row ``t_hist``), so a history cut to its newest steps sees the same
  positional embeddings.
* ``norm1``/``norm2`` of every layer and the final norm are ``LengthNorm`` (one per training
  length under OAF/FLN; ordinary LayerNorms with one length).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .norms import LengthNorm

__all__ = ["TemporalEncoderLayer", "TemporalEncoder", "temporal_attention_mask"]


def temporal_attention_mask(valid: Tensor) -> Tensor:
    """``[R, T+1, T+1]`` bool, True where attention is **not** allowed.

    ``valid`` ``[R, T]``: the kept, observed steps. Query s may attend to key k iff k ≤ s and k is
    valid (the [CLS] key at T is always valid), or k = s.
    """
    rows, steps = valid.shape
    keys = torch.cat([valid, valid.new_ones(rows, 1)], dim=1)  # [R, T+1]
    causal = torch.ones(steps + 1, steps + 1, dtype=torch.bool, device=valid.device).tril()
    allowed = causal.unsqueeze(0) & keys.unsqueeze(1)
    allowed = allowed | torch.eye(steps + 1, dtype=torch.bool, device=valid.device).unsqueeze(0)
    return ~allowed


class TemporalEncoderLayer(nn.Module):
    """``x + MHA(norm1 x)`` then ``+ FFN(norm2 ·)`` (D → 4D → D, ReLU), HiVT's parameter names."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.1, norm_lengths: Sequence[int] = ()) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(dim, 4 * dim)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(4 * dim, dim)
        self.norm1 = LengthNorm(dim, norm_lengths)
        self.norm2 = LengthNorm(dim, norm_lengths)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x: Tensor, attn_mask: Tensor, obs_len: Tensor | int | None = None) -> Tensor:
        h = self.norm1(x, obs_len)
        x = x + self.dropout1(self.self_attn(h, h, h, attn_mask=attn_mask, need_weights=False)[0])
        h = self.norm2(x, obs_len)
        return x + self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(h)))))


class TemporalEncoder(nn.Module):
    """``[R, T, D]`` step tokens + ``[R, T]`` validity → ``[R, D]`` [CLS] output (see the module docstring).

    ``length_positions`` (with several ``norm_lengths``): one positional table per training length,
    ``pos_embed`` ``[L, t_hist + 1, D]``, each row taking the table of its nearest trained length
    (the norms' rule); otherwise one shared table ``[t_hist + 1, D]``."""

    def __init__(self, dim: int, num_heads: int, t_hist: int, num_layers: int = 4, dropout: float = 0.1,
                 norm_lengths: Sequence[int] = (), length_positions: bool = False) -> None:
        super().__init__()
        self.num_heads, self.t_hist = num_heads, t_hist
        self.layers = nn.ModuleList(TemporalEncoderLayer(dim, num_heads, dropout, norm_lengths)
                                    for _ in range(num_layers))
        self.norm = LengthNorm(dim, norm_lengths)
        self.cls_token = nn.Parameter(torch.empty(1, 1, dim))
        tables = len(self.norm.lengths) if length_positions and self.norm.is_length_specific else 0
        self.pos_embed = nn.Parameter(torch.empty(*((tables,) if tables else ()), t_hist + 1, dim))

    def forward(self, x: Tensor, valid: Tensor, obs_len: Tensor | int | None = None) -> Tensor:
        rows, steps, _ = x.shape
        if steps > self.t_hist:
            raise ValueError(f"HiVT's temporal encoder was built for at most {self.t_hist} history steps, got {steps}; "
                             "build the backbone with a larger t_hist")
        if self.pos_embed.dim() == 3:  # a table per trained length: [R, T + 1, D]
            positions = self.pos_embed[self.norm.index(obs_len, rows), self.t_hist - steps:]
        else:
            positions = self.pos_embed[self.t_hist - steps:]  # [T + 1, D]: the steps' rows, then [CLS]
        x = torch.cat([x, self.cls_token.expand(rows, -1, -1)], dim=1) + positions
        mask = temporal_attention_mask(valid).repeat_interleave(self.num_heads, dim=0)  # [R·H, T+1, T+1]
        for layer in self.layers:
            x = layer(x, mask, obs_len)
        return self.norm(x[:, -1], obs_len)
