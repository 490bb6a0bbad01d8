"""Pre-norm transformer blocks (DeMo's ``Block`` and ``Cross_Block``; same parameter names).

Both use ``nn.MultiheadAttention`` (keys ``attn.in_proj_weight``, ``attn.in_proj_bias``,
``attn.out_proj.*``) and a ``Mlp`` (``mlp.fc1``, ``mlp.fc2``); norms are ``norm1`` and ``norm2``.
The norms are ``LengthNorm``: with one length (the decoder's case) they are ordinary LayerNorms;
with several (the scene encoder under OAF-style training) each sample uses its length's norm.
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from .mlp import DropPath, Mlp
from .norms import LengthNorm

__all__ = ["SelfAttentionBlock", "CrossAttentionBlock"]


class _AttentionBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = False,
                 dropout: float = 0.2, attn_dropout: float = 0.2, drop_path: float = 0.2,
                 norm_lengths: Sequence[int] = ()) -> None:
        super().__init__()
        self.norm1 = LengthNorm(dim, norm_lengths)
        # DeMo passes qkv_bias as add_bias_kv (learned extra key/value), not as a projection bias.
        self.attn = nn.MultiheadAttention(dim, num_heads, dropout=attn_dropout, add_bias_kv=qkv_bias,
                                          batch_first=True)
        self.drop_path1 = DropPath(drop_path)
        self.norm2 = LengthNorm(dim, norm_lengths)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dropout)
        self.drop_path2 = DropPath(drop_path)

    def _attend(self, query: Tensor, kv: Tensor, key_padding_mask: Tensor | None,
                need_weights: bool) -> tuple[Tensor, Tensor | None]:
        out, weights = self.attn(query, kv, kv, key_padding_mask=key_padding_mask, need_weights=need_weights,
                                 average_attn_weights=False)
        return out, weights

    def _finish(self, src: Tensor, attended: Tensor, obs_len: Tensor | int | None) -> Tensor:
        src = src + self.drop_path1(attended)
        return src + self.drop_path2(self.mlp(self.norm2(src, obs_len)))


class SelfAttentionBlock(_AttentionBlock):
    """``x + MHA(norm1 x)`` then ``+ MLP(norm2 ·)``. x: ``[B, S, D]``; key_padding_mask: ``[B, S]`` True = ignore."""

    def forward(self, src: Tensor, key_padding_mask: Tensor | None = None, obs_len: Tensor | int | None = None,
                need_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        normed = self.norm1(src, obs_len)
        attended, weights = self._attend(normed, normed, key_padding_mask, need_weights)
        out = self._finish(src, attended, obs_len)
        return (out, weights) if need_weights else out


class CrossAttentionBlock(_AttentionBlock):
    """Queries ``[B, Q, D]`` attend to ``kv`` ``[B, S, D]``; ``norm1`` normalises both (as in DeMo).

    With ``need_weights`` also returns the attention weights ``[B, heads, Q, S]``.
    """

    def forward(self, src: Tensor, kv: Tensor, key_padding_mask: Tensor | None = None,
                obs_len: Tensor | int | None = None, need_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        attended, weights = self._attend(self.norm1(src, obs_len), self.norm1(kv, obs_len), key_padding_mask,
                                         need_weights)
        out = self._finish(src, attended, obs_len)
        return (out, weights) if need_weights else out
