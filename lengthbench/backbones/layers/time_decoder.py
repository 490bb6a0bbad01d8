"""DeMo's decoder with decoupled queries (``TimeDecoder``; same parameter names).

1. *State queries* ``[B, Q, D]`` (DeMo: one per future step, Q = T) → cross-attention to the scene →
   bidirectional Mamba over time → RMSNorm → ``dense_predict``: one trajectory ``[B, T, 2]``.
2. *Mode queries* ``[B, K, D]`` (learned embeddings + the focal scene token) → cross-attention →
   self-attention → ``predictor``: trajectories, logits and Laplace scales per mode.
3. *Hybrid* tokens ``[B, K·Q, D]`` (mode + state for every pair) → cross-attention → self-attention
   over all K·Q → self-attention across the K modes at each query → bidirectional Mamba over time per
   mode → RMSNorm → ``predictor_dense``: the final trajectories, logits and scales.

``steps_per_query`` (s, DeMo: 1) lets each state query stand for s consecutive future steps (Q = T/s):
``dense_predict`` and ``predictor_dense`` then output s steps per token. This is not in DeMo; it
exists for the ``compact`` size, whose step the K·T hybrid tokens would otherwise dominate.

All norms here are shared across observation lengths.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .attention import CrossAttentionBlock, SelfAttentionBlock
from .heads import DenseModeHead, ModeHead
from .mamba import MambaBlock, run_mamba_stack
from .mlp import DropPath
from .norms import RMSNorm

__all__ = ["TimeDecoder"]


class TimeDecoder(nn.Module):
    """See the module docstring. Block counts and sizes are explicit so small variants can be built."""

    def __init__(self, dim: int, num_heads: int, t_fut: int, num_modes: int = 6, *, state_cross: int = 2,
                 state_mamba: int = 2, mode_cross: int = 3, mode_self: int = 3, hybrid_cross: int = 3,
                 hybrid_self: int = 3, hybrid_mode_self: int = 3, hybrid_mamba: int = 2,
                 mlp_ratio: float = 4.0, qkv_bias: bool = False, dropout: float = 0.2, attn_dropout: float = 0.2,
                 drop_path: float = 0.2,
                 head_hidden: int = 256, dense_hidden: int = 64, d_state: int = 16, d_conv: int = 4,
                 expand: int = 2, dt_rank: int | None = None, steps_per_query: int = 1) -> None:
        super().__init__()
        if steps_per_query < 1 or t_fut % steps_per_query:
            raise ValueError(f"TimeDecoder: steps_per_query={steps_per_query} must divide t_fut={t_fut}; "
                             "choose a divisor of it")
        self.steps_per_query = steps_per_query
        attn = dict(dim=dim, num_heads=num_heads, mlp_ratio=mlp_ratio, qkv_bias=qkv_bias, dropout=dropout,
                    attn_dropout=attn_dropout, drop_path=drop_path)
        ssm = dict(d_state=d_state, d_conv=d_conv, expand=expand, dt_rank=dt_rank, drop_path=drop_path)

        # state queries
        self.cross_block_time = nn.ModuleList(CrossAttentionBlock(**attn) for _ in range(state_cross))
        self.timequery_embed_mamba = nn.ModuleList(MambaBlock(dim, bimamba=True, **ssm) for _ in range(state_mamba))
        self.timequery_norm_f = RMSNorm(dim)
        self.timequery_drop_path = DropPath(drop_path)
        self.dense_predict = nn.Sequential(
            nn.Linear(dim, head_hidden), nn.GELU(), nn.LayerNorm(head_hidden), nn.Linear(head_hidden, dim),
            nn.GELU(), nn.Linear(dim, dense_hidden), nn.GELU(), nn.Linear(dense_hidden, 2 * steps_per_query),
        )
        # mode queries
        self.self_block_mode = nn.ModuleList(SelfAttentionBlock(**attn) for _ in range(mode_self))
        self.cross_block_mode = nn.ModuleList(CrossAttentionBlock(**attn) for _ in range(mode_cross))
        self.multi_modal_query_embedding = nn.Embedding(num_modes, dim)
        self.register_buffer("modal", torch.arange(num_modes).long())  # persistent: DeMo checkpoints hold it
        self.predictor = ModeHead(dim, t_fut, hidden=head_hidden, score_hidden=dense_hidden)
        # hybrid queries
        self.self_block_dense = nn.ModuleList(SelfAttentionBlock(**attn) for _ in range(hybrid_self))
        self.cross_block_dense = nn.ModuleList(CrossAttentionBlock(**attn) for _ in range(hybrid_cross))
        self.self_block_different_mode = nn.ModuleList(SelfAttentionBlock(**attn) for _ in range(hybrid_mode_self))
        self.dense_embed_mamba = nn.ModuleList(MambaBlock(dim, bimamba=True, **ssm) for _ in range(hybrid_mamba))
        self.dense_norm_f = RMSNorm(dim)
        self.dense_drop_path = DropPath(drop_path)
        self.predictor_dense = DenseModeHead(dim, hidden=dense_hidden, steps=steps_per_query)

    @staticmethod
    def _cross(blocks: nn.ModuleList, queries: Tensor, scene: Tensor, pad: Tensor,
               attention: list[Tensor] | None) -> Tensor:
        for block in blocks:
            if attention is None:
                queries = block(queries, scene, key_padding_mask=pad)
            else:
                queries, weights = block(queries, scene, key_padding_mask=pad, need_weights=True)
                attention.append(weights)
        return queries

    def forward(self, state_queries: Tensor, scene: Tensor, key_padding_mask: Tensor,
                return_attention: bool = False) -> dict[str, Tensor | list[Tensor] | None]:
        """state_queries ``[B, Q, D]`` (Q = T / steps_per_query); scene ``[B, S, D]`` with the focal agent at index 0;
        key_padding_mask ``[B, S]`` (True = padding). Returns a dict of the decoder's outputs."""
        attention: list[Tensor] | None = [] if return_attention else None

        state = self._cross(self.cross_block_time, state_queries, scene, key_padding_mask, attention)
        state = run_mamba_stack(self.timequery_embed_mamba, state, self.timequery_norm_f, self.timequery_drop_path)
        dense_traj = self.dense_predict(state).view(state.shape[0], -1, 2)  # [B, T, 2]

        mode = scene[:, :1] + self.multi_modal_query_embedding(self.modal)  # [B, K, D]
        mode = self._cross(self.cross_block_mode, mode, scene, key_padding_mask, attention)
        for block in self.self_block_mode:
            mode = block(mode)
        mode_traj, mode_logits, mode_scale = self.predictor(mode)

        batch, modes, dim = mode.shape
        steps = state.shape[1]
        hybrid = (mode[:, :, None] + state[:, None]).reshape(batch, modes * steps, dim)
        hybrid = self._cross(self.cross_block_dense, hybrid, scene, key_padding_mask, attention)
        for block in self.self_block_dense:
            hybrid = block(hybrid)
        # across modes at each step: [B*T, K, D]
        hybrid = hybrid.view(batch, modes, steps, dim).transpose(1, 2).reshape(batch * steps, modes, dim)
        for block in self.self_block_different_mode:
            hybrid = block(hybrid)
        # over time per mode: [B*K, T, D]
        hybrid = hybrid.view(batch, steps, modes, dim).transpose(1, 2).reshape(batch * modes, steps, dim)
        hybrid = run_mamba_stack(self.dense_embed_mamba, hybrid, self.dense_norm_f, self.dense_drop_path)
        hybrid = hybrid.view(batch, modes, steps, dim)
        traj, logits, scale = self.predictor_dense(hybrid)

        return {
            "traj": traj, "logits": logits, "scale": scale,
            "mode_traj": mode_traj, "mode_logits": mode_logits, "mode_scale": mode_scale,
            "dense_traj": dense_traj, "mode_tokens": mode, "state_tokens": state,
            "attention": attention,
        }
