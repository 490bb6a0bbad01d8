"""HiVT's encoder parts: each agent's local frame, the local encoder (agent–agent per step →
temporal transformer → agent–lane) and the global interactor. ``lengthbench.backbones.hivt``
glues them; see its docstring for what follows HiVT and what was chosen here.

Every ``row_len``/``obs_len`` argument here routes the length-specific norms only (the masks say
what is seen).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from ..base import LaneEncoding
from ..layers.hivt_attention import GatedGraphAttention, edges_from_mask
from ..layers.hivt_embedding import MultipleInputEmbedding, SingleInputEmbedding, rotate_to_local
from ..layers.hivt_temporal import TemporalEncoder
from ..layers.norms import LengthNorm

if TYPE_CHECKING:  # the config lives with the model that glues these parts
    from ..hivt import HiVTConfig

__all__ = ["agent_frames", "LocalEncoder", "GlobalInteractor"]


def agent_frames(pos: Tensor, heading: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each agent's local frame from its newest observed step.

    pos ``[B, N, T, 2]``, heading ``[B, N, T]``, valid ``[B, N, T]`` (already truncated). Returns the
    position at the current (last) step ``[B, N, 2]`` (zero if unobserved there), and cos, sin
    ``[B, N]`` of the heading at the newest observed step (angle 0 for an agent never observed).
    """
    steps = valid.shape[-1]
    order = torch.arange(steps, device=valid.device)
    newest = torch.where(valid, order, -1).amax(dim=-1).clamp(min=0)  # [B, N]
    theta = heading.gather(-1, newest.unsqueeze(-1)).squeeze(-1) * valid.any(dim=-1).to(heading.dtype)
    return pos[:, :, -1], torch.cos(theta), torch.sin(theta)


class LocalEncoder(nn.Module):
    """Agent–agent per step → temporal transformer → agent–lane. See the module docstring."""

    def __init__(self, c: HiVTConfig) -> None:
        super().__init__()
        dim, lengths = c.hidden, c.norm_lengths
        self.t_hist, self.radius = c.t_hist, c.local_radius
        # agent–agent, per step (HiVT's AAEncoder): shared norms
        self.center_embed = SingleInputEmbedding(2, dim)
        self.nbr_embed = MultipleInputEmbedding([2, 2], dim)
        self.bos_token = nn.Parameter(torch.empty(c.t_hist, dim))
        self.aa_layer = GatedGraphAttention(dim, c.num_heads, c.dropout)
        # temporal
        self.temporal_encoder = TemporalEncoder(dim, c.num_heads, c.t_hist, c.num_temporal_layers, c.dropout, lengths,
                                                length_positions=c.length_positions)
        # agent–lane (HiVT's ALEncoder)
        self.lane_embed = MultipleInputEmbedding([2, 2], dim)
        self.al_layer = GatedGraphAttention(dim, c.num_heads, c.dropout, norm_lengths=lengths)

    def agent_agent_mask(self, pos: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """The per-step graph: ``[B, T, i, j]`` True where j sends to i (both observed at the step,
        within the radius, i ≠ j), and the offsets ``[B, T, i, j, 2]`` = pos_j − pos_i."""
        agents = pos.shape[1]
        pos_t = pos.transpose(1, 2)  # [B, T, N, 2]
        valid_t = valid.transpose(1, 2)  # [B, T, N]
        rel = pos_t.unsqueeze(2) - pos_t.unsqueeze(3)  # [B, T, i, j, 2]: pos_j - pos_i
        near = torch.linalg.vector_norm(rel, dim=-1) < self.radius
        not_self = ~torch.eye(agents, dtype=torch.bool, device=pos.device)
        return valid_t.unsqueeze(3) & valid_t.unsqueeze(2) & near & not_self, rel

    def agent_agent(self, pos: Tensor, disp: Tensor, valid: Tensor, bos: Tensor, cos: Tensor, sin: Tensor,
                    graph: tuple) -> Tensor:
        """Per-step interaction. pos, disp ``[B, N, T, 2]``; valid, bos ``[B, N, T]``; cos, sin ``[B, N]``.
        ``graph``: ``(nodes, mask, rel, edge_index)`` — the ``nonzero`` of ``valid`` ((b, i, s) of
        observed steps), the ``agent_agent_mask`` and its ``nonzero`` (the caller finds all of a
        pass's graphs at once, ``nonzero_many``). Returns ``[B, N, T, D]`` step tokens (zero at
        unobserved steps)."""
        size, agents, steps, _ = pos.shape
        dim = self.bos_token.shape[-1]
        nodes, mask, rel, index = graph
        node_id = torch.full(valid.shape, -1, dtype=torch.long, device=pos.device)
        node_id[nodes] = torch.arange(nodes[0].numel(), device=pos.device)
        b, i, s = nodes
        center = self.center_embed(rotate_to_local(disp[nodes], cos[b, i], sin[b, i]))
        ages_row = self.t_hist - steps + s
        center = torch.where(bos[nodes].unsqueeze(-1), self.bos_token[ages_row], center)  # [C, D]

        ids = node_id.transpose(1, 2)  # [B, T, N]
        edges = edges_from_mask(mask, query=ids.unsqueeze(3), key=ids.unsqueeze(2), index=index)
        eb, es, ei, ej = edges.index
        ci, si = cos[eb, ei], sin[eb, ei]
        feat = self.nbr_embed([rotate_to_local(disp[eb, ej, es], ci, si), rotate_to_local(rel[eb, es, ei, ej], ci, si)])
        out, _ = self.aa_layer(center, edges, feat)
        tokens = out.new_zeros(size, agents, steps, dim)
        tokens[nodes] = out
        return tokens

    def agent_lane_mask(self, batch: dict, lanes: LaneEncoding, position: Tensor,
                        queries: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The agent–lane graph: ``[B, N, V]`` True where lane vector v is within the radius of an
        agent observed now (``queries`` ``[B, N]``), and the vectors' starts and offsets ``[B, V, 2]``."""
        points, point_valid = batch["lane_points"], batch["lane_valid"].bool()
        start = points[:, :, :-1]  # [B, M, P-1, 2]
        vectors = points[:, :, 1:] - start
        vec_valid = point_valid[:, :, :-1] & point_valid[:, :, 1:] & lanes.mask.unsqueeze(-1)
        start, vectors, vec_valid = start.flatten(1, 2), vectors.flatten(1, 2), vec_valid.flatten(1, 2)  # [B, V, …]
        dist = torch.cdist(position, start)  # [B, N, V]
        return queries.unsqueeze(-1) & vec_valid.unsqueeze(1) & (dist < self.radius), start, vectors

    def agent_lane(self, local: Tensor, batch: dict, lanes: LaneEncoding, position: Tensor, cos: Tensor,
                   sin: Tensor, row_len: Tensor, graph: tuple) -> tuple[Tensor, tuple]:
        """Agents observed now attend to lane vectors within the radius. ``graph``: ``(mask,
        start, vectors, edge_index)`` from ``agent_lane_mask`` and its ``nonzero``. Returns the
        updated ``[B, N, D]`` and the attention edges (lane columns)."""
        size, agents, dim = local.shape
        num_points = batch["lane_points"].shape[2]
        mask, start, vectors, index = graph
        rows = torch.arange(size * agents, device=mask.device).view(size, agents, 1)
        edges = edges_from_mask(mask, query=rows, index=index)  # key: the lane vector's index
        eb, ei, ev = edges.index
        ci, si = cos[eb, ei], sin[eb, ei]
        lane_of = torch.div(ev, num_points - 1, rounding_mode="floor")
        feat = self.lane_embed([rotate_to_local(vectors[eb, ev], ci, si),
                                rotate_to_local(start[eb, ev] - position[eb, ei], ci, si)],
                               [lanes.tokens[eb, lane_of]])
        out, alpha = self.al_layer(local.reshape(size * agents, dim), edges, feat, row_len)
        return out.view(size, agents, dim), (eb, ei, agents + lane_of, alpha, True)


class GlobalInteractor(nn.Module):
    """Agents observed at the current step attend to each other with relative-pose embeddings."""

    def __init__(self, c: HiVTConfig) -> None:
        super().__init__()
        self.rel_embed = MultipleInputEmbedding([2, 2], c.hidden)
        self.global_interactor_layers = nn.ModuleList(
            GatedGraphAttention(c.hidden, c.num_heads, c.dropout, node_kv=True, norm_lengths=c.norm_lengths)
            for _ in range(c.num_global_layers))
        self.norm = LengthNorm(c.hidden, c.norm_lengths)

    @staticmethod
    def edge_mask(nodes: Tensor) -> Tensor:
        """``[B, i, j]`` True where agent j sends to agent i: both observed now (``nodes`` ``[B, N]``), i ≠ j."""
        not_self = ~torch.eye(nodes.shape[1], dtype=torch.bool, device=nodes.device)
        return nodes.unsqueeze(2) & nodes.unsqueeze(1) & not_self

    def forward(self, x: Tensor, position: Tensor, cos: Tensor, sin: Tensor, theta: Tensor, nodes: Tensor,
                row_len: Tensor, edge_index: tuple) -> tuple[Tensor, list[tuple]]:
        """``edge_index``: the ``nonzero`` of ``edge_mask(nodes)`` (found by the caller)."""
        size, agents, dim = x.shape
        mask = self.edge_mask(nodes)  # [B, i, j]
        rows = torch.arange(size * agents, device=x.device).view(size, agents)
        edges = edges_from_mask(mask, query=rows.unsqueeze(2), key=rows.unsqueeze(1), index=edge_index)
        eb, ei, ej = edges.index
        ci, si = cos[eb, ei], sin[eb, ei]
        rel_theta = theta[eb, ej] - theta[eb, ei]
        rel = self.rel_embed([rotate_to_local(position[eb, ej] - position[eb, ei], ci, si),
                              torch.stack([torch.cos(rel_theta), torch.sin(rel_theta)], dim=-1)])
        out = x.reshape(size * agents, dim)
        attention = []
        for layer in self.global_interactor_layers:
            out, alpha = layer(out, edges, rel, row_len)
            attention.append((eb, ei, ej, alpha, False))
        return self.norm(out, row_len).view(size, agents, dim), attention
