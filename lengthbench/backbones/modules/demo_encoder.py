"""DeMo's scene encoder as a module: agent Mamba + PointNet lanes + scene transformer.

Composed by the ``DeMo`` backbone (``lengthbench.backbones.demo``) and by TaPD's TBM
(``tapd.tbm``), each with its own ``DeMoEncoderConfig``. Submodule names are DeMo's
``ModelForecast`` names (``hist_embed_mlp``, ``hist_embed_mamba``, ``norm_f``, ``drop_path``,
``lane_embed``, ``pos_embed``, ``blocks``, ``norm``, ``actor_type_embed``, ``lane_type_embed``).

Two lengths per sample: ``lengths`` says which history steps are seen (masking equals truncation:
a sample's output equals the output on its history cut to its newest ``lengths`` steps), and
``norm_len`` (default: ``lengths``) says which length's norms normalise it — the length-specific
``LengthNorm``s (``norm_f``, every scene block's ``norm1``/``norm2``, the final ``norm``) pick the
trained length nearest to it. TaPD normalises a TBM-completed full history with the norms of the
length that was observed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from ...core.protocol import keep_mask, truncate
from ..base import LaneEncoding, SceneEncoding, resolve_lengths, shared_lanes
from ..layers.attention import SelfAttentionBlock
from ..layers.lane_encoder import LaneEncoder
from ..layers.mamba import MambaBlock, run_mamba_stack
from ..layers.mlp import DropPath, mlp
from ..layers.norms import LengthNorm, NormKind

__all__ = ["EncoderSizes", "DeMoEncoderConfig", "DeMoSceneEncoder", "history_features"]


@dataclass(frozen=True)
class EncoderSizes:
    """The sizes of a DeMo-style scene encoder, shared by DeMo and TaPD's TBM (DeMo's paper values).

    Model configs extend it (``DeMoConfig``, ``tapd.tbm.TBMConfig``) rather than nest it, so their
    fields — and so the config hashes of runs — stay flat. ``norm_lengths``: the training lengths
    that get their own encoder norms (sorted; empty or one length = ordinary norms).
    """

    hidden: int = 128
    num_heads: int = 8
    mlp_ratio: float = 4.0
    qkv_bias: bool = False
    dropout: float = 0.2
    attn_dropout: float = 0.2
    drop_path: float = 0.2
    agent_blocks: int = 4
    scene_blocks: int = 5
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    embed_hidden: int = 64
    lane_hidden: tuple[int, int] = (128, 256)
    num_actor_types: int = 4
    num_lane_types: int = 3
    norm_lengths: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.hidden % self.num_heads:
            raise ValueError(f"{name}: hidden {self.hidden} must be divisible by num_heads {self.num_heads}")
        object.__setattr__(self, "norm_lengths", tuple(sorted(set(int(v) for v in self.norm_lengths))))
        if any(v < 1 for v in self.norm_lengths):
            raise ValueError(f"{name}: norm_lengths must be positive, got {self.norm_lengths}")

    def encoder_config(self) -> "DeMoEncoderConfig":
        """The scene encoder's config: these sizes (and the encoder options this config has)."""
        names = [f.name for f in dataclasses.fields(DeMoEncoderConfig)]
        return DeMoEncoderConfig(**{name: getattr(self, name) for name in names if hasattr(self, name)})


@dataclass(frozen=True)
class DeMoEncoderConfig(EncoderSizes):
    """``EncoderSizes`` plus the encoder's options: ``agent_bimamba``, a bidirectional agent Mamba
    (DeMo's option; the TBM's is unidirectional), and the Mamba ``dt_rank`` (None: Mamba's default)."""

    agent_bimamba: bool = False
    dt_rank: Optional[int] = None


def history_features(pos: Tensor, vel: Tensor, valid: Tensor) -> Tensor:
    """DeMo's per-step agent input ``[dx, dy, d|v|, valid]``: ``[B, N, T, 4]``.

    pos, vel ``[B, N, T, 2]`` and valid ``[B, N, T]`` are already truncated (hidden steps zero and
    invalid). A difference is zero when either endpoint is invalid; the first step's is zero.
    """
    pair = valid[..., 1:] & valid[..., :-1]  # [B, N, T-1]
    speed = torch.linalg.vector_norm(vel, dim=-1) * valid.to(vel.dtype)
    dpos = (pos[..., 1:, :] - pos[..., :-1, :]) * pair.unsqueeze(-1).to(pos.dtype)
    dspeed = (speed[..., 1:] - speed[..., :-1]) * pair.to(pos.dtype)
    dpos = torch.cat([torch.zeros_like(pos[..., :1, :]), dpos], dim=-2)
    dspeed = torch.cat([torch.zeros_like(speed[..., :1]), dspeed], dim=-1)
    return torch.cat([dpos, dspeed.unsqueeze(-1), valid.unsqueeze(-1).to(pos.dtype)], dim=-1)


class DeMoSceneEncoder(nn.Module):
    """``forward(batch, lengths, lanes=None, norm_len=None) -> SceneEncoding``.

    The type embeddings are created uninitialised: the owner initialises the whole model in its
    own order (``reset_type_embeddings`` draws them), so that a seed gives the weights it gave
    when the encoder was part of the owner.

    The config is kept as ``encoder_config`` (not ``config``): it is derived from the owner's
    config, which alone describes the model in a run's config hash.
    """

    MAX_LENGTH_GROUPS = 8  # more distinct lengths in one batch: a single masked pass instead

    def __init__(self, config: DeMoEncoderConfig) -> None:
        super().__init__()
        c = self.encoder_config = config
        dim, lengths = c.hidden, c.norm_lengths
        ssm = dict(d_state=c.d_state, d_conv=c.d_conv, expand=c.expand, dt_rank=c.dt_rank)
        self.hist_embed_mlp = mlp(4, c.embed_hidden, dim)
        self.hist_embed_mamba = nn.ModuleList(
            MambaBlock(dim, bimamba=c.agent_bimamba, drop_path=c.drop_path, **ssm) for _ in range(c.agent_blocks)
        )
        self.norm_f = LengthNorm(dim, lengths, kind=NormKind.RMS)
        self.drop_path = DropPath(c.drop_path)
        self.lane_embed = LaneEncoder(3, dim, hidden=c.lane_hidden)
        self.pos_embed = mlp(4, dim, dim)
        self.blocks = nn.ModuleList(
            SelfAttentionBlock(dim, c.num_heads, c.mlp_ratio, c.qkv_bias, c.dropout, c.attn_dropout, c.drop_path,
                               norm_lengths=lengths)
            for _ in range(c.scene_blocks)
        )
        self.norm = LengthNorm(dim, lengths, kind=NormKind.LAYER)
        self.actor_type_embed = nn.Parameter(torch.empty(c.num_actor_types, dim))
        self.lane_type_embed = nn.Parameter(torch.empty(c.num_lane_types, dim))

    @torch.no_grad()
    def reset_type_embeddings(self) -> None:
        """DeMo's init of the agent and lane type embeddings: N(0, 0.02), agents first."""
        nn.init.normal_(self.actor_type_embed, std=0.02)
        nn.init.normal_(self.lane_type_embed, std=0.02)

    def encode_lanes(self, batch: dict) -> LaneEncoding:
        """Lane tokens ``[B, M, D]`` (PointNet feature + type + pose embedding) and mask ``[B, M]``;
        shared by every length of an evaluation batch (``backbones.base.shared_lanes``)."""
        return shared_lanes(self, batch, self._encode_lanes)

    def _encode_lanes(self, batch: dict) -> LaneEncoding:
        points, valid = batch["lane_points"], batch["lane_valid"]  # [B, M, P, 2], [B, M, P]
        batch_size, lanes, num_points, _ = points.shape
        mid = num_points // 2
        center = points[:, :, mid - 1: mid + 1].mean(dim=2)  # DeMo: mean of points 9 and 10 (P = 20)
        direction = points[:, :, mid] - points[:, :, mid - 1]
        angle = torch.atan2(direction[..., 1], direction[..., 0])
        # As in DeMo: invalid points are zeroed *before* centring (they become -center) and flagged 0.
        local = points * valid.unsqueeze(-1).to(points.dtype) - center.unsqueeze(2)
        local = torch.cat([local, valid.unsqueeze(-1).to(points.dtype)], dim=-1)
        feat = self.lane_embed(local.view(batch_size * lanes, num_points, 3)).view(batch_size, lanes, -1)
        pose = torch.cat([center, angle.cos().unsqueeze(-1), angle.sin().unsqueeze(-1)], dim=-1)
        tokens = feat + self.lane_type_embed[batch["lane_type"].long()] + self.pos_embed(pose)
        mask = batch["lane_mask"].bool() & valid.any(dim=-1)
        return LaneEncoding(tokens=tokens, mask=mask)

    def forward(self, batch: dict, lengths: Tensor, lanes: LaneEncoding | None = None,
                norm_len: Tensor | None = None, host_lengths: Sequence[int] | None = None) -> SceneEncoding:
        """Encode the scene from the newest ``lengths`` ``[B]`` history steps of each sample,
        normalised with the norms of ``norm_len`` ``[B]`` (default: ``lengths``). ``host_lengths``:
        the same lengths as host ints, checked (``backbones.base.resolve_lengths``); without them
        they are read from ``lengths`` (one host read) and checked here."""
        norm_len = lengths if norm_len is None else norm_len
        pos = batch["agent_hist_pos"]
        agents = pos.shape[1]
        if host_lengths is None:
            lengths, host_lengths = resolve_lengths(lengths, pos.shape[0], pos.shape[2], pos.device)
        history, agent_mask = self.encode_agents(batch, lengths, norm_len, host_lengths)

        heading = batch["agent_hist_heading"][:, :, -1]  # the last step is always kept
        pose = torch.cat([pos[:, :, -1], heading.cos().unsqueeze(-1), heading.sin().unsqueeze(-1)], dim=-1)
        agent_tokens = history + self.actor_type_embed[batch["agent_type"].long()] + self.pos_embed(pose)
        lanes = self.encode_lanes(batch) if lanes is None else lanes

        tokens = torch.cat([agent_tokens, lanes.tokens], dim=1)
        padding = ~torch.cat([agent_mask, lanes.mask], dim=1)
        for block in self.blocks:
            tokens = block(tokens, key_padding_mask=padding, obs_len=norm_len)
        tokens = self.norm(tokens, norm_len)
        return SceneEncoding(agent_tokens=tokens[:, :agents], lane_tokens=tokens[:, agents:], agent_mask=agent_mask,
                             lane_mask=lanes.mask, obs_len=lengths, agent_history=history)

    def encode_agents(self, batch: dict, lengths: Tensor, norm_len: Tensor,
                      host_lengths: Sequence[int]) -> tuple[Tensor, Tensor]:
        """Agent history tokens ``[B, N, D]`` (zero for agents without a kept valid step) and their mask.

        ``host_lengths`` (checked host ints of ``lengths``) decide the trimming and the length
        groups on the host, so the pass reads the device once: the number of real agents per group."""
        pos, vel, valid = batch["agent_hist_pos"], batch["agent_hist_vel"], batch["agent_hist_valid"].bool()
        batch_size, agents, steps, _ = pos.shape
        # Steps older than the longest obs_len are hidden for every sample, so dropping them is exact
        # and saves scan steps; the rest is masked per sample (masking equals truncation).
        start = steps - max(host_lengths)
        pos, vel, valid = pos[:, :, start:], vel[:, :, start:], valid[:, :, start:]
        pos, valid = truncate(pos, valid, lengths, checked=True)
        vel = vel * valid.unsqueeze(-1).to(vel.dtype)
        feat = history_features(pos, vel, valid)  # [B, N, T', 4]

        agent_mask = batch["agent_mask"].bool() & valid.any(dim=-1)  # [B, N]
        feat = feat.reshape(batch_size * agents, -1, 4)
        row_norm_all = norm_len.repeat_interleave(agents)
        distinct = sorted(set(host_lengths))
        if len(distinct) <= self.MAX_LENGTH_GROUPS:
            # One pass per distinct length, each on its own newest steps only: with several lengths
            # in a batch (TaPD, FLN, DTO, CLLS stack them) short rows do not scan the masked steps.
            # Exact, because masking equals truncation; the tokens are scattered back in row order.
            groups = [(rows, n) for rows, n in zip(_rows_by_group(agent_mask, host_lengths, distinct), distinct,
                                                   strict=True) if rows.numel()]
            parts = [self._agent_tokens(feat[rows, -n:], row_norm_all[rows], None) for rows, n in groups]
        else:  # many lengths: one masked pass over the longest window
            rows = agent_mask.reshape(-1).nonzero().squeeze(-1)
            row_len_all = lengths.repeat_interleave(agents)  # [B·N]
            keep = keep_mask(row_len_all[rows], feat.shape[1], device=pos.device)  # [R, T']
            groups, parts = [(rows, None)], [self._agent_tokens(feat[rows], row_norm_all[rows], keep)]
        tokens = feat.new_zeros(batch_size * agents, self.actor_type_embed.shape[-1])
        for (rows, _), part in zip(groups, parts, strict=True):
            tokens = tokens.index_copy(0, rows, part.to(tokens.dtype))
        return tokens.view(batch_size, agents, -1), agent_mask

    def _agent_tokens(self, feat: Tensor, row_norm: Tensor, keep: Tensor | None) -> Tensor:
        """``[R, T, 4]`` step features → ``[R, D]`` last-step tokens (MLP, Mamba blocks, ``norm_f``
        with the norms of ``row_norm`` ``[R]``)."""
        return run_mamba_stack(self.hist_embed_mamba, self.hist_embed_mlp(feat), self.norm_f, self.drop_path,
                               keep=keep, obs_len=row_norm, last_only=True)


def _rows_by_group(agent_mask: Tensor, host_lengths: Sequence[int], distinct: Sequence[int]) -> list[Tensor]:
    """The flat rows (``b·N + i``) of the real agents of each length in ``distinct``, ascending.

    agent_mask ``[B, N]``; ``host_lengths`` one host int per sample. One host read (the group
    sizes) instead of one ``nonzero`` per group: rows are sorted by group (padding last, stable,
    so each group's rows stay ascending) and the sorted order is cut at the group sizes."""
    batch_size, agents = agent_mask.shape
    group_of = {n: g for g, n in enumerate(distinct)}
    sample_group = torch.tensor([group_of[n] for n in host_lengths], dtype=torch.long)
    row_group = sample_group.to(agent_mask.device, non_blocking=True).repeat_interleave(agents)  # [B·N]
    key = torch.where(agent_mask.reshape(-1), row_group, len(distinct))  # padding: a group of its own
    order = torch.argsort(key, stable=True)
    # (not bincount: on CUDA it reads the maximum back first)
    counts = torch.zeros(len(distinct) + 1, dtype=torch.long, device=key.device)
    counts = counts.scatter_add_(0, key, torch.ones_like(key))
    sizes = counts[:-1].tolist()  # the one host read
    return list(order[:sum(sizes)].split(sizes))

