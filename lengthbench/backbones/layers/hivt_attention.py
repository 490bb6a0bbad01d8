"""HiVT's graph attention layer over edge lists, in plain tensors (no torch_geometric).

A graph is given as a boolean adjacency mask (dense, e.g. ``[B, N, N]`` "agent j is a neighbour
of agent i within the radius"); ``edges_from_mask`` turns it into edge lists with
``torch.nonzero`` so that messages are computed only for the real edges (HiVT's message passing),
while the graph itself is defined by masks. Per-query softmax and sums are segment operations
(``segment_softmax``, ``index_add``): a query with no edge aggregates exactly zero, a masked
key contributes exactly nothing.

``GatedGraphAttention`` is HiVT's interaction layer (the agent–agent, agent–lane and global
interaction layers share it):

    h   = norm1(x)
    α   = softmax over the query's edges of  q(h_i) · k(e_ij) / √d        (per head)
    m   = Σ_j α_ij v(e_ij)                                                  (heads concatenated)
    g   = σ(W_ih m + W_hh h_i)
    x   = x + dropout(out_proj(m + g ⊙ (W_self h_i − m)))
    x   = x + FFN(norm2(x))                                                 (D → 4D → D, ReLU)

With ``node_kv=True`` (global interaction) keys and values are ``k_node(h_j) + k_edge(e_ij)``
and ``v_node(h_j) + v_edge(e_ij)``; otherwise ``k(e_ij)``, ``v(e_ij)`` from a per-edge
embedding. ``norm1``/``norm2`` are ``LengthNorm`` (length-specific when ``norm_lengths`` has
several lengths; then ``obs_len`` gives each query row its length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor, nn

from .norms import LengthNorm

__all__ = ["Edges", "edges_from_mask", "nonzero_many", "segment_softmax", "segment_sum", "GatedGraphAttention",
           "dense_attention"]


@dataclass
class Edges:
    """Edge lists of a graph: ``index`` is the tuple of ``torch.nonzero(mask, as_tuple=True)``
    (one ``[E]`` long tensor per mask dimension); ``query``/``key`` ``[E]`` are flat row ids of
    the edge's query and key (how they index node tensors is the caller's choice)."""

    index: tuple[Tensor, ...]
    query: Tensor
    key: Tensor

    @property
    def count(self) -> int:
        return int(self.query.numel())


def nonzero_many(masks: Sequence[Tensor]) -> list[tuple[Tensor, ...]]:
    """``torch.nonzero(mask, as_tuple=True)`` of every mask, with one host read in all.

    Each ``nonzero`` must learn its output size from the device; here the sizes of all masks
    come back in one read, and the indices of all of them from one ``nonzero_static`` of the
    concatenated masks (its size given, so no further read), each mask's flat indices then
    unravelled into its own shape — the same indices in the same (row-major) order."""
    if not masks:
        return []
    counts = torch.stack([m.reshape(-1).sum() for m in masks]).tolist()  # the one host read
    flat = torch.cat([m.reshape(-1) for m in masks])
    found = torch.nonzero_static(flat, size=int(sum(counts))).squeeze(1)
    result, start = [], 0
    for mask, part in zip(masks, found.split([int(c) for c in counts]), strict=True):
        result.append(tuple(torch.unravel_index(part - start, mask.shape)))
        start += mask.numel()
    return result


def edges_from_mask(mask: Tensor, query: Tensor | None = None, key: Tensor | None = None,
                    index: tuple[Tensor, ...] | None = None) -> Edges:
    """Edges of a boolean adjacency ``mask`` (any shape). ``query``/``key``: integer tensors of
    ``mask``'s shape (or broadcastable) holding the flat row id of each entry's query/key.
    ``index``: the mask's ``nonzero`` when already found (``nonzero_many``)."""
    index = torch.nonzero(mask, as_tuple=True) if index is None else index
    q = query.expand_as(mask)[index] if query is not None else index[0]
    k = key.expand_as(mask)[index] if key is not None else index[-1]
    return Edges(index=index, query=q, key=k)


def segment_softmax(scores: Tensor, index: Tensor, size: int) -> Tensor:
    """Softmax of ``scores`` ``[E, H]`` over the edges that share a segment ``index`` ``[E]``
    (``size`` segments). Computed in float32; segments without edges simply do not appear."""
    s = scores.float()
    heads = s.shape[-1]
    maxes = s.new_full((size, heads), float("-inf"))
    maxes = maxes.scatter_reduce(0, index[:, None].expand(-1, heads), s.detach(), reduce="amax", include_self=True)
    exp = (s - maxes[index]).exp()
    denom = s.new_zeros(size, heads).index_add(0, index, exp)
    return (exp / denom[index]).to(scores.dtype)


def segment_sum(values: Tensor, index: Tensor, size: int) -> Tensor:
    """``Σ`` of ``values`` ``[E, …]`` per segment ``index`` ``[E]`` → ``[size, …]`` (zero for empty segments)."""
    return values.new_zeros((size,) + tuple(values.shape[1:])).index_add(0, index, values)


class GatedGraphAttention(nn.Module):
    """See the module docstring. ``x`` ``[Q, D]`` query rows; returns ``(x', α [E, H])``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.1, node_kv: bool = False,
                 norm_lengths: Sequence[int] = ()) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"GatedGraphAttention: dim {dim} must be divisible by num_heads {num_heads}")
        self.dim, self.num_heads, self.node_kv = dim, num_heads, node_kv
        self.lin_q = nn.Linear(dim, dim)
        if node_kv:
            self.lin_k_node = nn.Linear(dim, dim)
            self.lin_k_edge = nn.Linear(dim, dim)
            self.lin_v_node = nn.Linear(dim, dim)
            self.lin_v_edge = nn.Linear(dim, dim)
        else:
            self.lin_k = nn.Linear(dim, dim)
            self.lin_v = nn.Linear(dim, dim)
        self.lin_self = nn.Linear(dim, dim)
        self.attn_drop = nn.Dropout(dropout)
        self.lin_ih = nn.Linear(dim, dim)
        self.lin_hh = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(dropout)
        self.norm1 = LengthNorm(dim, norm_lengths)
        self.norm2 = LengthNorm(dim, norm_lengths)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(4 * dim, dim), nn.Dropout(dropout))

    def forward(self, x: Tensor, edges: Edges, edge_feat: Tensor, obs_len: Tensor | int | None = None
                ) -> tuple[Tensor, Tensor]:
        """x ``[Q, D]``; ``edges.query``/``edges.key`` index rows of ``x``; edge_feat ``[E, D]``;
        obs_len: ``[Q]`` (or an int) for length-specific norms."""
        rows, heads, head_dim = x.shape[0], self.num_heads, self.dim // self.num_heads
        h = self.norm1(x, obs_len)
        query = self.lin_q(h)[edges.query].view(-1, heads, head_dim)
        if self.node_kv:
            key = self.lin_k_node(h)[edges.key] + self.lin_k_edge(edge_feat)
            value = self.lin_v_node(h)[edges.key] + self.lin_v_edge(edge_feat)
        else:
            key, value = self.lin_k(edge_feat), self.lin_v(edge_feat)
        key, value = key.view(-1, heads, head_dim), value.view(-1, heads, head_dim)
        alpha = segment_softmax((query * key).sum(-1) / math.sqrt(head_dim), edges.query, rows)  # [E, H]
        messages = value * self.attn_drop(alpha).unsqueeze(-1)
        aggregated = segment_sum(messages, edges.query, rows).view(rows, self.dim)
        gate = torch.sigmoid(self.lin_ih(aggregated) + self.lin_hh(h))
        update = aggregated + gate * (self.lin_self(h) - aggregated)
        x = x + self.proj_drop(self.out_proj(update))
        x = x + self.mlp(self.norm2(x, obs_len))
        return x, alpha


def dense_attention(alpha: Tensor, batch: Tensor, query: Tensor, key: Tensor, shape: tuple[int, int, int],
                    accumulate: bool = False) -> Tensor:
    """Scatter edge weights ``alpha`` ``[E, H]`` into a dense ``[B, H, Q, S]`` map (``shape`` = (B, Q, S)).

    ``batch``/``query``/``key`` ``[E]`` give each edge's sample, query slot and key column; with
    ``accumulate`` several edges may share a cell (their weights add up). Gradients flow to ``alpha``.
    """
    size, queries, keys = shape
    heads = alpha.shape[-1]
    dense = alpha.new_zeros(size, queries, keys, heads)
    dense = dense.index_put((batch, query, key), alpha, accumulate=accumulate)
    return dense.permute(0, 3, 1, 2)
