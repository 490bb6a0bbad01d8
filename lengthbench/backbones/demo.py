"""DeMo (Zhang et al., NeurIPS 2024; fudan-zvg/DeMo) as a lengthbench backbone, in pure PyTorch.

Module names follow DeMo's ``ModelForecast`` (``hist_embed_mlp``, ``hist_embed_mamba``, ``norm_f``,
``lane_embed``, ``pos_embed``, ``blocks``, ``norm``, ``actor_type_embed``, ``lane_type_embed``,
``dense_predictor``, ``time_embedding_mlp``, ``time_decoder``), so an official checkpoint loads
with ``strict=True`` into the ``paper`` size (``load_demo_state_dict`` also strips ``net.`` and
spreads single norms over length-specific ones).

Length-specific norms (``DeMoConfig.norm_lengths``, TaPD's OAF): the encoder's norms become
``LengthNorm`` — ``norm_f`` (RMSNorm after the agent Mamba), ``norm1``/``norm2`` of each scene
block and the final scene ``norm``; the Mamba blocks' own pre-norms and the whole decoder stay
shared. TaPD's public code instead makes *one* LayerNorm per length serve every norm of all five
scene blocks and the final norm (``norm{L}``); we keep DeMo's separate per-block norms and make
each length-specific, so that with one length the network is exactly DeMo and a DeMo checkpoint
initialises every length's norms. (The difference is 10 extra LayerNorms per length, 2.5k
parameters each at D=128.)

Deliberate choices, documented:
* Initialisation (``DeMoConfig.ssm_init``). DeMo's ``ModelForecast.initialize_weights`` applies
  Xavier-uniform with zero bias to *every* ``nn.Linear`` of the model after the Mamba layers are
  built, so it also overwrites each Mamba's Δ projection ``dt_proj`` (encoder and decoder
  alike); A_log = log(1..S) and D = 1 stay Mamba's. This is the default, ``ssm_init="demo"``.
  ``ssm_init="mamba"`` re-applies Mamba's own Δ init afterwards (bias = softplus⁻¹ of a
  log-uniform draw in [1e-3, 0.1], weight U(±rank^-½); ``Mamba.reset_ssm_parameters``). What it
  does to the scan: each step multiplies the state by exp(Δ·A), A = −1 … −S, so a small Δ keeps
  exp(ΔA) near 1 (long memory) and a large Δ forgets within a few steps. The Δ measured at
  initialisation under each option is in ``DeMoConfig``'s docstring.
* The lane encoder keeps DeMo's BatchNorm (its statistics include padded lanes in training).
* Losses are DeMo's, with target masks applied (``lengthbench.backbones.losses``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Mapping, Sequence, get_args

import torch
from torch import Tensor, nn

from ..data.sample import AGENT_TYPE_IDS
from ..core.protocol import keep_mask, truncate
from ..core.registry import register_backbone
from . import losses
from .base import (Backbone, DecoderOutput, LaneEncoding, ObsLen, SceneEncoding, init_linear_and_norms_,
                   obs_len_tensor, sized_config)
from .layers.attention import SelfAttentionBlock
from .layers.lane_encoder import LaneEncoder
from .layers.mamba import Mamba, MambaBlock, run_mamba_stack
from .layers.mlp import DropPath, mlp
from .layers.norms import LengthNorm
from .layers.time_decoder import TimeDecoder

__all__ = ["DeMoConfig", "SSMInit", "CONFIGS", "DeMo", "DeMoSceneEncoder", "build_demo", "history_features",
           "load_demo_state_dict", "OTHER_AGENT_TYPE"]


SSMInit = Literal["demo", "mamba"]

# DeMo's combined actor type "other" (static, background, construction, riderless bicycle, unknown).
OTHER_AGENT_TYPE = AGENT_TYPE_IDS["unknown"]


@dataclass(frozen=True)
class DeMoConfig:
    """Sizes of a DeMo backbone. ``paper`` = DeMo's released model (5,902,448 parameters).

    ``norm_lengths``: the training lengths that get their own encoder norms (empty or one length =
    ordinary norms). ``hz`` sets the state queries' times t = 1/hz … T_f/hz seconds.

    ``ssm_init`` — how every Mamba's Δ projection (``dt_proj``) starts; the selective scan updates
    ``h_t = exp(Δ_t·A)·h_{t−1} + Δ_t·B_t·x_t`` with A = −1 … −S and Δ = softplus(dt_proj(·)), so
    the initial Δ sets how many steps a state remembers (about 1/(Δ·|A|)):

    * ``"demo"`` (default; DeMo's released code): Xavier-uniform weight, **zero bias**, as DeMo's
      blanket Linear init leaves it. Δ ≈ softplus(0) = 0.69 (measured in a forward pass at
      init, ``paper`` and ``small`` sizes, encoder and decoder: median 0.69, 5–95 % 0.61–0.78), so
      exp(ΔA) ≈ 0.50 per step for the slowest state (A = −1) and 1.5e-5 for A = −16: **short
      memory** at init, a state forgets within 1–2 steps (the 4-wide causal conv and learning a
      smaller Δ give the longer context).
    * ``"mamba"``: Mamba's own init re-applied after the Xavier pass — bias = softplus⁻¹ of a
      log-uniform draw in [1e-3, 0.1], weight U(±rank^-½). Δ median 0.010 (5–95 %
      0.0012–0.085), so exp(ΔA) ≈ 0.99 per step for A = −1 (time constant ≈ 100 steps, more
      than the 50-step history) and ≈ 0.85 for A = −16 (≈ 6 steps): **long memory** at init.
    """

    hidden: int = 128
    num_heads: int = 8
    mlp_ratio: float = 4.0
    qkv_bias: bool = False
    dropout: float = 0.2
    attn_dropout: float = 0.2
    drop_path: float = 0.2
    agent_blocks: int = 4
    agent_bimamba: bool = False
    scene_blocks: int = 5
    state_cross: int = 2
    state_mamba: int = 2
    mode_cross: int = 3
    mode_self: int = 3
    hybrid_cross: int = 3
    hybrid_self: int = 3
    hybrid_mode_self: int = 3
    hybrid_mamba: int = 2
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    dt_rank: int | None = None
    embed_hidden: int = 64
    lane_hidden: tuple[int, int] = (128, 256)
    head_hidden: int = 256
    dense_hidden: int = 64
    t_fut: int = 60
    num_modes: int = 6
    hz: int = 10
    num_actor_types: int = 4
    num_lane_types: int = 3
    norm_lengths: tuple[int, ...] = ()
    ssm_init: SSMInit = "demo"

    def __post_init__(self) -> None:
        if self.hidden % self.num_heads:
            raise ValueError(f"DeMoConfig: hidden {self.hidden} must be divisible by num_heads {self.num_heads}")
        for name in ("hidden", "t_fut", "num_modes", "hz", "d_state", "d_conv", "expand"):
            if getattr(self, name) < 1:
                raise ValueError(f"DeMoConfig: {name} must be positive, got {getattr(self, name)}")
        object.__setattr__(self, "norm_lengths", tuple(sorted(set(int(v) for v in self.norm_lengths))))
        if any(v < 1 for v in self.norm_lengths):
            raise ValueError(f"DeMoConfig: norm_lengths must be positive, got {self.norm_lengths}")
        if self.ssm_init not in get_args(SSMInit):
            raise ValueError(f"DeMoConfig: ssm_init must be one of {', '.join(get_args(SSMInit))}, "
                             f"got {self.ssm_init!r}")


CONFIGS: dict[str, DeMoConfig] = {
    "paper": DeMoConfig(),
    # CPU-friendly: same structure, one block where DeMo has several (two in the encoders), half the
    # width, a narrower Mamba (expand 1, 8 states: the sequential scan dominates CPU time) and no
    # attention-probability dropout (its mask over the 360 hybrid tokens is costly on CPU).
    "small": DeMoConfig(
        hidden=64, num_heads=4, attn_dropout=0.0, agent_blocks=2, scene_blocks=2, state_cross=1, state_mamba=1,
        mode_cross=1, mode_self=1, hybrid_cross=1, hybrid_self=1, hybrid_mode_self=1, hybrid_mamba=1,
        d_state=8, expand=1,
        embed_hidden=32, lane_hidden=(64, 128), head_hidden=128, dense_hidden=32,
    ),
}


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


class DeMoSceneEncoder:
    """DeMo's scene encoder, shared by the ``DeMo`` backbone and TaPD's TBM (``tapd.tbm``).

    A mixin for an ``nn.Module``: ``_build_scene_encoder`` creates DeMo's encoder modules under
    DeMo's names (agent MLP + Mamba blocks + ``norm_f``, PointNet lanes, pose and type
    embeddings, scene transformer + final ``norm``; the type embeddings are left uninitialised for
    the owner's ``reset_parameters``); ``encode_lanes``, ``_encode_agents`` and ``_encode_scene``
    run them. ``c`` needs the DeMo config's encoder fields (``hidden``, ``num_heads``,
    ``mlp_ratio``, ``qkv_bias``, ``dropout``, ``attn_dropout``, ``drop_path``, ``agent_blocks``,
    ``scene_blocks``, ``d_state``, ``d_conv``, ``expand``, ``embed_hidden``, ``lane_hidden``,
    ``num_actor_types``, ``num_lane_types``; ``dt_rank`` optional).
    """

    MAX_LENGTH_GROUPS = 8  # more distinct lengths in one batch: a single masked pass instead

    def _build_scene_encoder(self, c, lengths: Sequence[int], bimamba: bool) -> None:
        dim = c.hidden
        ssm = dict(d_state=c.d_state, d_conv=c.d_conv, expand=c.expand, dt_rank=getattr(c, "dt_rank", None))
        self.hist_embed_mlp = mlp(4, c.embed_hidden, dim)
        self.hist_embed_mamba = nn.ModuleList(
            MambaBlock(dim, bimamba=bimamba, drop_path=c.drop_path, **ssm) for _ in range(c.agent_blocks)
        )
        self.norm_f = LengthNorm(dim, lengths, kind="rms")
        self.drop_path = DropPath(c.drop_path)
        self.lane_embed = LaneEncoder(3, dim, hidden=c.lane_hidden)
        self.pos_embed = mlp(4, dim, dim)
        self.blocks = nn.ModuleList(
            SelfAttentionBlock(dim, c.num_heads, c.mlp_ratio, c.qkv_bias, c.dropout, c.attn_dropout, c.drop_path,
                               norm_lengths=lengths)
            for _ in range(c.scene_blocks)
        )
        self.norm = LengthNorm(dim, lengths, kind="layer")
        self.actor_type_embed = nn.Parameter(torch.empty(c.num_actor_types, dim))
        self.lane_type_embed = nn.Parameter(torch.empty(c.num_lane_types, dim))

    def encode_lanes(self, batch: dict) -> LaneEncoding:
        """Lane tokens ``[B, M, D]`` (PointNet feature + type + pose embedding) and mask ``[B, M]``."""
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

    def _encode_agents(self, batch: dict, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """Agent history tokens ``[B, N, D]`` (zero for agents without a kept valid step) and their mask."""
        pos, vel, valid = batch["agent_hist_pos"], batch["agent_hist_vel"], batch["agent_hist_valid"].bool()
        batch_size, agents, steps, _ = pos.shape
        # Steps older than the longest obs_len are hidden for every sample, so dropping them is exact
        # and saves scan steps; the rest is masked per sample (masking equals truncation).
        start = steps - int(lengths.max())
        pos, vel, valid = pos[:, :, start:], vel[:, :, start:], valid[:, :, start:]
        pos, valid = truncate(pos, valid, lengths)
        vel = vel * valid.unsqueeze(-1).to(vel.dtype)
        feat = history_features(pos, vel, valid)  # [B, N, T', 4]

        agent_mask = batch["agent_mask"].bool() & valid.any(dim=-1)  # [B, N]
        feat = feat.reshape(batch_size * agents, -1, 4)
        row_len_all = lengths.repeat_interleave(agents)  # [B·N]
        distinct = torch.unique(lengths).tolist()
        if len(distinct) <= self.MAX_LENGTH_GROUPS:
            # One pass per distinct length, each on its own newest steps only: with several lengths
            # in a batch (TaPD, FLN, DTO, CLLS stack them) short rows do not scan the masked steps.
            # Exact, because masking equals truncation; the tokens are scattered back in row order.
            groups = [(agent_mask.reshape(-1) & (row_len_all == n)).nonzero().squeeze(-1) for n in distinct]
            groups = [(rows, n) for rows, n in zip(groups, distinct) if rows.numel()]
            parts = [self._agent_tokens(feat[rows, -n:], row_len_all[rows], None) for rows, n in groups]
        else:  # many lengths: one masked pass over the longest window
            rows = agent_mask.reshape(-1).nonzero().squeeze(-1)
            keep = keep_mask(row_len_all[rows], feat.shape[1], device=pos.device)  # [R, T']
            groups, parts = [(rows, None)], [self._agent_tokens(feat[rows], row_len_all[rows], keep)]
        tokens = feat.new_zeros(batch_size * agents, self.actor_type_embed.shape[-1])
        for (rows, _), part in zip(groups, parts):
            tokens = tokens.index_copy(0, rows, part.to(tokens.dtype))
        return tokens.view(batch_size, agents, -1), agent_mask

    def _agent_tokens(self, feat: Tensor, row_len: Tensor, keep: Tensor | None) -> Tensor:
        """``[R, T, 4]`` step features → ``[R, D]`` last-step tokens (MLP, Mamba blocks, ``norm_f``)."""
        return run_mamba_stack(self.hist_embed_mamba, self.hist_embed_mlp(feat), self.norm_f, self.drop_path,
                               keep=keep, obs_len=row_len, last_only=True)

    def _encode_scene(self, batch: dict, lengths: Tensor, lanes: LaneEncoding | None = None) -> SceneEncoding:
        """Encode the scene from the newest ``lengths`` ``[B]`` history steps of each sample."""
        pos = batch["agent_hist_pos"]
        agents = pos.shape[1]
        history, agent_mask = self._encode_agents(batch, lengths)

        heading = batch["agent_hist_heading"][:, :, -1]  # the last step is always kept
        pose = torch.cat([pos[:, :, -1], heading.cos().unsqueeze(-1), heading.sin().unsqueeze(-1)], dim=-1)
        agent_tokens = history + self.actor_type_embed[batch["agent_type"].long()] + self.pos_embed(pose)
        lanes = self.encode_lanes(batch) if lanes is None else lanes

        tokens = torch.cat([agent_tokens, lanes.tokens], dim=1)
        padding = ~torch.cat([agent_mask, lanes.mask], dim=1)
        for block in self.blocks:
            tokens = block(tokens, key_padding_mask=padding, obs_len=lengths)
        tokens = self.norm(tokens, lengths)
        return SceneEncoding(agent_tokens=tokens[:, :agents], lane_tokens=tokens[:, agents:], agent_mask=agent_mask,
                             lane_mask=lanes.mask, obs_len=lengths, agent_history=history)


class DeMo(DeMoSceneEncoder, Backbone):
    """DeMo: Mamba agent encoder + PointNet lanes + transformer scene encoder + decoupled-query decoder."""

    def __init__(self, config: DeMoConfig) -> None:
        super().__init__()
        c = self.config = config
        self.hidden_dim, self.num_modes, self.t_fut = c.hidden, c.num_modes, c.t_fut
        dim = c.hidden
        ssm = dict(d_state=c.d_state, d_conv=c.d_conv, expand=c.expand, dt_rank=c.dt_rank)
        self._build_scene_encoder(c, c.norm_lengths, bimamba=c.agent_bimamba)
        self.dense_predictor = mlp(dim, c.head_hidden, 2 * c.t_fut)
        self.time_embedding_mlp = mlp(1, c.embed_hidden, dim)
        self.time_decoder = TimeDecoder(
            dim, c.num_heads, c.t_fut, c.num_modes, state_cross=c.state_cross, state_mamba=c.state_mamba,
            mode_cross=c.mode_cross, mode_self=c.mode_self, hybrid_cross=c.hybrid_cross,
            hybrid_self=c.hybrid_self, hybrid_mode_self=c.hybrid_mode_self, hybrid_mamba=c.hybrid_mamba,
            mlp_ratio=c.mlp_ratio, qkv_bias=c.qkv_bias, dropout=c.dropout, attn_dropout=c.attn_dropout,
            drop_path=c.drop_path,
            head_hidden=c.head_hidden, dense_hidden=c.dense_hidden, **ssm,
        )
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        nn.init.normal_(self.actor_type_embed, std=0.02)
        nn.init.normal_(self.lane_type_embed, std=0.02)
        init_linear_and_norms_(self)  # DeMo's blanket Xavier pass: every Linear, dt_proj included
        if self.config.ssm_init == "mamba":
            for module in self.modules():
                if isinstance(module, Mamba):
                    module.reset_ssm_parameters()

    def encode(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None) -> SceneEncoding:
        """Encode the scene from the newest ``obs_len`` history steps (int or LongTensor ``[B]``)."""
        pos = batch["agent_hist_pos"]
        lengths = obs_len_tensor(obs_len, pos.shape[0], pos.shape[2], pos.device)
        return self._encode_scene(batch, lengths, lanes)

    # ------------------------------------------------------------------ decoder
    def decode(self, encoding: SceneEncoding, return_attention: bool = False) -> DecoderOutput:
        scene = encoding.tokens
        batch_size, agents = encoding.agent_tokens.shape[:2]
        others = self.dense_predictor(encoding.agent_tokens[:, 1:]).view(batch_size, agents - 1, self.t_fut, 2)
        times = (torch.arange(self.t_fut, device=scene.device, dtype=scene.dtype) + 1) / self.config.hz
        queries = self.time_embedding_mlp(times.unsqueeze(-1)).unsqueeze(0).expand(batch_size, -1, -1)
        out = self.time_decoder(queries, scene, ~encoding.key_mask, return_attention=return_attention)
        return DecoderOutput(
            traj=out["traj"], logits=out["logits"], scale=out["scale"], mode_traj=out["mode_traj"],
            mode_logits=out["mode_logits"], mode_scale=out["mode_scale"], dense_traj=out["dense_traj"],
            others_traj=others, mode_tokens=out["mode_tokens"], attention=out["attention"],
        )

    # ------------------------------------------------------------------ loss
    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        """DeMo's eight loss terms (all weight 1), their sum ``"total"``, and ``"final_nll"``.

        Focal target: ``agent_fut_pos[:, 0]`` (the frame's origin is the focal agent's last observed
        position, so it is already relative), masked by ``agent_fut_valid[:, 0]``. Other agents:
        future minus their own last observed position, masked by ``agent_fut_valid``, by being a
        real agent valid at the last observed step, and — as DeMo's ``target_mask``
        (``av2_dataset.py``: ``attr[:, -1] != 3``) — by not being of the combined type "other"
        (``OTHER_AGENT_TYPE``: static, background, construction, riderless bicycle, unknown).
        DeMo's AV1 loader has no such filter; lengthbench's AV1 agents are all type 0, so it
        changes nothing there.

        ``"final_nll"`` is **not** part of ``"total"``: the Laplace NLL of the final head's best mode
        alone (``final_laplace`` without its 0.5 × soft cross-entropy), a pure regression NLL that
        can go negative — what LaKD's soft mask gates on (its L_reg).
        """
        target, valid = batch["agent_fut_pos"][:, 0], batch["agent_fut_valid"][:, 0].bool()
        best = losses.best_mode(output.mode_traj, target, valid)
        best_final = losses.best_mode(output.traj, target, valid)

        hist_pos, hist_valid = batch["agent_hist_pos"][:, 1:], batch["agent_hist_valid"][:, 1:].bool()
        others_target = batch["agent_fut_pos"][:, 1:] - hist_pos[:, :, -1:]
        others_valid = (batch["agent_fut_valid"][:, 1:].bool() & hist_valid[:, :, -1:]
                        & batch["agent_mask"][:, 1:, None].bool()
                        & (batch["agent_type"][:, 1:, None] != OTHER_AGENT_TYPE))
        terms = {
            "dense_reg": losses.masked_smooth_l1(output.dense_traj, target, valid),
            "mode_reg": losses.wta_smooth_l1(output.mode_traj, target, best, valid),
            "mode_cls": losses.mode_cross_entropy(output.mode_logits, best),
            "final_reg": losses.wta_smooth_l1(output.traj, target, best_final, valid),
            "final_cls": losses.mode_cross_entropy(output.logits, best_final),
            "others_reg": losses.masked_smooth_l1(output.others_traj, others_target, others_valid),
            "mode_laplace": losses.laplace_nll(output.mode_traj, output.mode_scale, output.mode_logits, target, valid),
            "final_laplace": losses.laplace_nll(output.traj, output.scale, output.logits, target, valid),
        }
        terms["total"] = sum(terms.values())
        with torch.no_grad():  # a diagnostic, not trained on
            terms["final_nll"] = losses.laplace_nll(output.traj, output.scale, output.logits, target, valid,
                                                    soft_weight=0.0)
        return terms


def load_demo_state_dict(backbone: DeMo, state_dict: Mapping[str, Tensor], strict: bool = True):
    """Load a DeMo checkpoint's weights (``ModelForecast`` names) into ``backbone``.

    Accepts the raw Lightning ``state_dict`` (keys ``net.*``; other keys are dropped, as DeMo's
    ``load_from_checkpoint`` does) or the bare model's. A single norm weight ``[D]`` is copied to
    every length of a length-specific ``LengthNorm`` (``[K, D]``). Returns ``load_state_dict``'s result.
    """
    if any(k.startswith("net.") for k in state_dict):
        state_dict = {k[len("net."):]: v for k, v in state_dict.items() if k.startswith("net.")}
    own = backbone.state_dict()
    mapped: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        target = own.get(key)
        if target is not None and target.dim() == value.dim() + 1 and target.shape[1:] == value.shape:
            value = value.unsqueeze(0).expand_as(target).clone()
        mapped[key] = value
    return backbone.load_state_dict(mapped, strict=strict)


@register_backbone("demo")
def build_demo(config: str | DeMoConfig = "paper", t_fut: int | None = None,
               norm_lengths: Sequence[int] | None = None) -> DeMo:
    """Build DeMo from a named size (``"paper"``, ``"small"``) or a ``DeMoConfig``.

    ``t_fut`` (60 for AV2, 30 for AV1) and ``norm_lengths`` override the config's when given.
    """
    return DeMo(sized_config(config, CONFIGS, "DeMo", t_fut=None if t_fut is None else int(t_fut),
                             norm_lengths=None if norm_lengths is None else tuple(norm_lengths)))
