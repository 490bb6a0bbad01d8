"""HiVT (Zhou et al., "HiVT: Hierarchical Vector Transformer for Multi-Agent Motion Prediction",
CVPR 2022; ZikangZhou/HiVT) as a lengthbench backbone, in pure PyTorch (no torch_geometric).

Structure (module names in brackets; HiVT's where it has one):

* **Local encoder** (``local_encoder``), in rotation-invariant local frames: every agent's frame
  is its position and heading at the current (last observed) step.
  - agent–agent (``center_embed``, ``nbr_embed``, ``bos_token``, ``aa_layer``; HiVT's AAEncoder):
    at every history step, each observed agent (centre) attends to the agents observed at that
    step within ``local_radius`` (50 m): centre token = embedding of its own displacement in its
    frame (a learnable ``bos_token`` at its first observed step); neighbour token = embedding of
    [the neighbour's displacement, the neighbour's position relative to the centre], both rotated
    into the centre's frame. One gated attention layer (see ``layers/hivt_attention.py``).
  - ``temporal_encoder``: per agent, a transformer over its history steps with a learnable [CLS]
    token, learned positional embedding and a causal mask; the [CLS] output is the agent's token.
  - agent–lane (``lane_embed``, ``al_layer``; the lanes' ``lane_type_embed`` and
    ``is_intersection_embed`` sit on the backbone; HiVT's ALEncoder): each agent observed at the
    current step attends to the lane vectors (segments between consecutive centerline points)
    whose start lies within ``local_radius``: key = embedding of [the lane vector, its start
    relative to the agent] in the agent's frame + the lane's categorical embeddings.
* **Global interaction** (``global_interactor``): agents observed at the current step attend to each
  other (all pairs, no radius) with a relative-pose embedding (relative position in the query's
  frame, cos/sin of the relative heading) added to keys and values; 3 layers, a final norm, then
  ``multihead_proj`` (D → K·D) giving one token per mode.
* **Decoder** (``decoder``, HiVT's MLP decoder): per agent and mode, locations ``[T_f, 2]`` and
  Laplace scales (``ELU + 1 + 1e-3``) from ``[global_k, local]``, and a mode logit from
  ``[local, global_k]``; everything in the agent's own frame, relative to its current position.
* **Loss**, HiVT's form for the focal agent: Laplace NLL of the winner-take-all mode (smallest
  summed L2 over valid steps), averaged over the valid (step, coordinate) elements of the batch,
  plus the soft-target cross-entropy with targets ``softmax(−ΣL2 / #valid steps)`` over modes.
* Sizes: ``paper`` = HiVT-64 (hidden 64, 8 heads, 4 temporal and 3 global layers, dropout 0.1,
  radius 50 m, 6 modes), ``paper128`` = HiVT-128, ``small`` = hidden 32, 4 heads, 2 temporal and
  2 global layers and ``loc_scale`` 10 (CPU-friendly; see below). Initialisation as HiVT:
  Xavier-uniform Linear weights, zero biases, unit norms, attention input projections
  U(±√(6/2D)), tokens N(0, 0.02).

Mapping onto the lengthbench contract:

* ``SceneEncoding.agent_tokens`` = the global interactor's output after its final norm (before
  ``multihead_proj``): the analogue of DeMo's tokens after the scene encoder; what PKD, FLN, DTO,
  LaKD and CLLS use. ``agent_history`` = the local encoder's output (HiVT's ``local_embed``,
  zero for masked agents); the decoder reads both, as HiVT does. ``lane_tokens`` = each lane's
  categorical embedding (the only part of HiVT's lane features that does not depend on the agent;
  ``encode_lanes``), so a ``LaneEncoding`` can be shared across lengths.
* ``DecoderOutput``: ``traj``/``scale``/``logits`` = the focal agent's K modes (locations rotated
  back to the scene frame; scales stay in the focal's frame, which is the scene frame in
  lengthbench's agent-centric batches); ``mode_*`` = the same tensors (HiVT has one head);
  ``dense_traj`` = the focal's most probable mode; ``others_traj`` = every other agent's most
  probable mode relative to its current position, in the scene frame; ``mode_tokens`` = the focal's
  K mode tokens. ``attention`` (when asked) = HiVT's interaction attention weights as
  ``[B, heads, N, N + M]`` maps over the scene tokens (agents then lanes): first the agent–lane
  layer (each agent's weights over lane vectors summed per lane), then each global layer (over
  agents); rows of agents that do not query are zero. HiVT's decoder is an MLP, so these are the
  attention maps the model has (DTO distils them).

Choices where HiVT does not fit the agent-centric batch or where its paper/code is silent:

* **Masking equals truncation.** HiVT replaces padded steps by a learnable padding token that the
  valid steps attend to, and indexes positions and BOS tokens by absolute step. Here masked steps
  are removed from every valid query's keys (exact no-ops), positions and BOS tokens are indexed
  by age (``t_hist`` rows; the newest step uses HiVT's last step row), and steps older than the
  longest ``obs_len`` of the batch are dropped before any computation (they are hidden for every
  sample). HiVT's ``padding_token`` therefore does not exist (−20·D parameters on AV1).
* **Agent frames** use the dataset heading at the agent's newest observed step (HiVT derives the
  heading from the last two observed positions and makes no prediction for agents seen at fewer
  than two steps; with ``obs_len = 1`` that would leave nothing to predict).
* **Lane categorical features**: lengthbench lanes carry a type (vehicle/bike/bus) and an
  intersection flag, not AV1's turn direction and traffic control, so the embeddings are
  ``lane_type_embed`` [3, D] and ``is_intersection_embed`` [2, D] (HiVT: 2 + 3 + 2 rows). Lane
  vectors are the segments of the batch's resampled centerlines (P − 1 per lane, both endpoints
  valid), not AV1's raw centerline segments.
* **Positional table size**: ``t_hist`` rows + [CLS]; methods build HiVT with the protocol's
  ``t_obs`` (``core.method.build_backbone``): 50 on AV2, 20 on AV1, HiVT's exact table.
* **Other agents.** HiVT trains every agent with its loss. The backbone contract's
  ``DecoderOutput`` carries a single trajectory per other agent, so only the focal agent gets
  HiVT's multi-modal loss; other agents' most probable mode is trained with a smooth-L1 term
  (``others_reg``, weight ``others_weight``; DeMo's ``others_reg`` with the same targets and
  validity masks). Unlike DeMo's, it keeps agents of type "other" (static, background, …): HiVT's
  code supervises every agent with an observed future (``reg_mask = ~padding_mask[:, 20:]``, no
  type filter; AV1 has no types, and lengthbench's AV1 agents are all type 0).
  Loss keys follow the harness's vocabulary: ``final_laplace`` (HiVT's ``reg_loss``),
  ``final_cls`` (HiVT's ``cls_loss``), ``others_reg``, ``total``.
* **Length-specific norms** (``norm_lengths``): the norms of the temporal transformer (every
  layer's ``norm1``/``norm2`` and its final norm), of the agent–lane layer and of the global
  interactor (layers and final norm) — the parts whose inputs summarise the history. The per-step
  agent–agent layer (it sees one step at a time), the embeddings and the decoder keep shared norms.
* Agents that are real but not observed at the current step (absent from lengthbench's own data;
  they occur in random test batches) take part in the agent–agent layer at their observed steps,
  but, as in HiVT, have no lane or global edges.
* **``loc_scale``** (``small`` only; ``paper`` sizes keep HiVT's 1): the location head's output
  is multiplied by 10 m. HiVT's heads regress metres from LayerNorm'ed features, so the last
  Linear's weights and bias must grow to ~10x their initial size, and AdamW grows them by about
  ``lr`` per step: fine over HiVT's ~400k steps, but in the CPU presets (a few hundred steps) the
  predicted trajectories stay far too short (measured on sim-av1, ``small``: fitting 256 scenes,
  minADE_6 5.4 m after 300 steps without the factor, 1.6 m after 200 steps with it, constant
  velocity 1.7 m; Ori with the ``quick`` preset, minADE_6/minFDE_6 at 20 steps: 4.63/11.52 m
  without, 1.13/2.62 m with, constant velocity 1.97/4.85 m, DeMo ``small`` 1.17/2.28 m). A fixed
  factor leaves the function class unchanged and only speeds up the start. The Laplace scales
  are not rescaled.
* The graph is defined by dense masks (radius, validity); messages are computed only on the
  mask's edges (``torch.nonzero``), per-query softmax and sums are segment operations. The
  pass's five graphs are fixed by the input, so ``encode`` finds them together (``nonzero_many``:
  one host read for all their sizes, bit-identical edges).
  ``HiVT.trim_hidden_steps = False`` keeps every hidden step in the tensors (for testing that the
  masks alone hide them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.protocol import truncate
from ..core.registry import register_backbone
from . import losses
from .base import (
    Backbone,
    DecoderOutput,
    LaneEncoding,
    ObsLen,
    SceneEncoding,
    init_linear_and_norms_,
    norm_len_tensor,
    resolve_lengths,
    sized_config,
)
from .layers.hivt_attention import dense_attention, nonzero_many
from .layers.hivt_embedding import rotate_to_local, rotate_to_scene
from .modules.hivt_decoder import MLPDecoder
from .modules.hivt_encoder import GlobalInteractor, LocalEncoder, agent_frames

__all__ = ["HiVTConfig", "CONFIGS", "HiVT", "HiVTEncoding", "build_hivt", "agent_frames"]


@dataclass(frozen=True)
class HiVTConfig:
    """Sizes of a HiVT backbone. ``paper`` = HiVT-64, ``paper128`` = HiVT-128.

    ``t_hist``: the most history steps the positional table covers. ``norm_lengths``: training
    lengths that get their own norms (empty or one length = ordinary norms). ``length_positions``:
    each of those lengths also gets its own positional table in the temporal transformer (FLN's
    "independent positional encoding"; HiVT and TaPD share one). ``loc_scale``: the decoder's
    location outputs are in units of ``loc_scale`` metres (HiVT: 1; see the module docstring).
    """

    hidden: int = 64
    num_heads: int = 8
    dropout: float = 0.1
    num_temporal_layers: int = 4
    num_global_layers: int = 3
    local_radius: float = 50.0
    t_hist: int = 50
    t_fut: int = 60
    num_modes: int = 6
    min_scale: float = 1e-3
    loc_scale: float = 1.0
    num_lane_types: int = 3
    others_weight: float = 1.0
    norm_lengths: tuple[int, ...] = ()
    length_positions: bool = False

    def __post_init__(self) -> None:
        if self.hidden % self.num_heads:
            raise ValueError(f"HiVTConfig: hidden {self.hidden} must be divisible by num_heads {self.num_heads}")
        for name in ("hidden", "num_heads", "t_hist", "t_fut", "num_modes", "num_lane_types"):
            if getattr(self, name) < 1:
                raise ValueError(f"HiVTConfig: {name} must be positive, got {getattr(self, name)}")
        if self.num_temporal_layers < 1 or self.num_global_layers < 0:
            raise ValueError("HiVTConfig: need at least one temporal layer and a non-negative number of global layers")
        if not self.local_radius > 0 or not self.loc_scale > 0:
            raise ValueError(f"HiVTConfig: local_radius and loc_scale must be positive, got "
                             f"{self.local_radius} and {self.loc_scale}")
        object.__setattr__(self, "norm_lengths", tuple(sorted(set(int(v) for v in self.norm_lengths))))
        if any(v < 1 for v in self.norm_lengths):
            raise ValueError(f"HiVTConfig: norm_lengths must be positive, got {self.norm_lengths}")


CONFIGS: dict[str, HiVTConfig] = {
    "paper": HiVTConfig(),
    "paper128": HiVTConfig(hidden=128),
    # CPU-friendly: half HiVT-64's width, fewer layers, and locations in units of 10 m (few optimiser
    # steps in the CPU presets; see the module docstring).
    "small": HiVTConfig(hidden=32, num_heads=4, num_temporal_layers=2, num_global_layers=2, loc_scale=10.0),
    # The ``bench`` preset's size (DeMo's ``compact`` counterpart): a quarter of HiVT-64's width,
    # one temporal and one global layer, no dropout.
    "compact": HiVTConfig(hidden=16, num_heads=2, dropout=0.0, num_temporal_layers=1, num_global_layers=1,
                          loc_scale=10.0),
}


@dataclass
class HiVTEncoding(SceneEncoding):
    """A ``SceneEncoding`` plus what HiVT's decoder needs (``dataclasses.replace`` keeps it).

    Attributes:
        frame_position: ``[B, N, 2]`` each agent's frame origin (its position at the current step).
        frame_heading: ``[B, N]`` each agent's frame angle.
        attention_edges: the interaction layers' edge weights, for ``decode(return_attention=True)``:
            a list of ``(sample [E], query slot [E], key column [E], α [E, H], accumulate)``.
    """

    frame_position: Tensor | None = None
    frame_heading: Tensor | None = None
    attention_edges: list | None = None


class HiVT(Backbone):
    """HiVT: local encoder + global interactor + MLP decoder (see the module docstring)."""

    trim_hidden_steps: bool = True  # drop steps hidden for every sample before computing (exact)

    def __init__(self, config: HiVTConfig) -> None:
        super().__init__()
        c = self.config = config
        self.hidden_dim, self.num_modes, self.t_fut = c.hidden, c.num_modes, c.t_fut
        self.local_encoder = LocalEncoder(c)
        self.is_intersection_embed = nn.Parameter(torch.empty(2, c.hidden))
        self.lane_type_embed = nn.Parameter(torch.empty(c.num_lane_types, c.hidden))
        self.global_interactor = GlobalInteractor(c)
        self.multihead_proj = nn.Linear(c.hidden, c.num_modes * c.hidden)
        self.decoder = MLPDecoder(c)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """HiVT's initialisation."""
        init_linear_and_norms_(self)
        for module in self.modules():
            if isinstance(module, nn.MultiheadAttention):
                bound = math.sqrt(6.0 / (2 * module.embed_dim))
                nn.init.uniform_(module.in_proj_weight, -bound, bound)
                nn.init.zeros_(module.in_proj_bias)
                nn.init.xavier_uniform_(module.out_proj.weight)
                nn.init.zeros_(module.out_proj.bias)
        temporal = self.local_encoder.temporal_encoder
        for token in (self.local_encoder.bos_token, temporal.cls_token, temporal.pos_embed,
                      self.is_intersection_embed, self.lane_type_embed):
            nn.init.normal_(token, mean=0.0, std=0.02)

    # ------------------------------------------------------------------ encoder
    def encode_lanes(self, batch: dict) -> LaneEncoding:
        """Per lane its categorical embedding ``[B, M, D]`` (type + intersection) and mask ``[B, M]``
        (a real lane with at least one valid vector)."""
        valid = batch["lane_valid"].bool()
        tokens = (self.lane_type_embed[batch["lane_type"].long()]
                  + self.is_intersection_embed[batch["lane_intersection"].long()])
        mask = batch["lane_mask"].bool() & (valid[:, :, 1:] & valid[:, :, :-1]).any(dim=-1)
        return LaneEncoding(tokens=tokens, mask=mask)

    def encode(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None,
               norm_len: ObsLen | None = None) -> HiVTEncoding:
        """Encode the scene from the newest ``obs_len`` history steps (int or LongTensor ``[B]``),
        normalised with the norms of ``norm_len`` (default: ``obs_len``)."""
        pos, valid = batch["agent_hist_pos"], batch["agent_hist_valid"].bool()
        size, agents, steps, _ = pos.shape
        lengths, host = resolve_lengths(obs_len, size, steps, pos.device)
        norms = lengths if norm_len is None else norm_len_tensor(norm_len, size, pos.device)
        start = steps - max(host) if self.trim_hidden_steps else 0
        pos, valid = truncate(pos[:, :, start:], valid[:, :, start:], lengths, checked=True)
        valid = valid & batch["agent_mask"].bool().unsqueeze(-1)
        heading = batch["agent_hist_heading"][:, :, start:] * valid.to(pos.dtype)

        agent_mask = valid.any(dim=-1)  # real agents with a kept observed step
        now = valid[:, :, -1]  # observed at the current step: lane and global edges
        position, cos, sin = agent_frames(pos, heading, valid)
        theta = torch.atan2(sin, cos)
        pair = (valid[:, :, 1:] & valid[:, :, :-1]).unsqueeze(-1).to(pos.dtype)
        disp = torch.cat([torch.zeros_like(pos[:, :, :1]), (pos[:, :, 1:] - pos[:, :, :-1]) * pair], dim=2)
        bos = valid & ~torch.cat([torch.zeros_like(valid[:, :, :1]), valid[:, :, :-1]], dim=2)

        enc = self.local_encoder
        lanes = self.encode_lanes(batch) if lanes is None else lanes
        # Every sparse graph of the pass is fixed by the input alone: found together, with one host
        # read for all their sizes (``nonzero_many``), not one per graph.
        aa_mask, rel = enc.agent_agent_mask(pos, valid)
        al_mask, lane_start, lane_vectors = enc.agent_lane_mask(batch, lanes, position, now)
        nodes, aa_index, al_index, global_index, (rows,) = nonzero_many(
            [valid, aa_mask, al_mask, self.global_interactor.edge_mask(now), agent_mask.reshape(-1)])
        steps_tokens = enc.agent_agent(pos, disp, valid, bos, cos, sin,
                                       graph=(nodes, aa_mask, rel, aa_index))  # [B, N, T', D]
        row_norm = norms.repeat_interleave(agents)  # [B·N]: which norms each agent row uses
        cls = enc.temporal_encoder(steps_tokens.flatten(0, 1)[rows], valid.flatten(0, 1)[rows], row_norm[rows])
        history = cls.new_zeros(size * agents, cls.shape[-1]).index_copy(0, rows, cls).view(size, agents, -1)

        local, lane_attention = enc.agent_lane(history, batch, lanes, position, cos, sin, row_norm,
                                               graph=(al_mask, lane_start, lane_vectors, al_index))
        local = local * agent_mask.unsqueeze(-1).to(local.dtype)
        tokens, global_attention = self.global_interactor(local, position, cos, sin, theta, now, row_norm,
                                                          edge_index=global_index)
        return HiVTEncoding(agent_tokens=tokens, lane_tokens=lanes.tokens, agent_mask=agent_mask,
                            lane_mask=lanes.mask, obs_len=lengths, agent_history=local, frame_position=position,
                            frame_heading=theta, attention_edges=[lane_attention] + global_attention)

    # ------------------------------------------------------------------ decoder
    def decode(self, encoding: SceneEncoding, return_attention: bool = False) -> DecoderOutput:
        if not isinstance(encoding, HiVTEncoding) or encoding.agent_history is None:
            raise TypeError("HiVT.decode needs the HiVTEncoding that HiVT.encode returns")
        tokens = encoding.agent_tokens
        size, agents, dim = tokens.shape
        modes = self.num_modes
        global_embed = self.multihead_proj(tokens).view(size, agents, modes, dim)
        loc, scale, pi = self.decoder(encoding.agent_history, global_embed)  # agent frames, [B, N, K, …]
        cos, sin = torch.cos(encoding.frame_heading), torch.sin(encoding.frame_heading)
        focal_cos, focal_sin = cos[:, 0, None, None], sin[:, 0, None, None]
        traj = rotate_to_scene(loc[:, 0], focal_cos, focal_sin) + encoding.frame_position[:, 0, None, None]
        best = pi.argmax(dim=-1)  # [B, N]
        top = loc.gather(2, best[:, :, None, None, None].expand(-1, -1, 1, self.t_fut, 2)).squeeze(2)  # [B, N, T, 2]
        top = rotate_to_scene(top, cos[..., None], sin[..., None])
        attention = self._attention_maps(encoding) if return_attention else None
        return DecoderOutput(traj=traj, logits=pi[:, 0], scale=scale[:, 0], mode_traj=traj, mode_logits=pi[:, 0],
                             mode_scale=scale[:, 0], dense_traj=top[:, 0] + encoding.frame_position[:, 0, None],
                             others_traj=top[:, 1:], mode_tokens=global_embed[:, 0], attention=attention)

    @staticmethod
    def _attention_maps(encoding: HiVTEncoding) -> list[Tensor]:
        size, agents = encoding.agent_mask.shape
        shape = (size, agents, agents + encoding.lane_mask.shape[1])
        return [dense_attention(alpha, b, q, k, shape, accumulate=acc)
                for b, q, k, alpha, acc in encoding.attention_edges or []]

    # ------------------------------------------------------------------ loss
    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        """HiVT's loss for the focal agent plus ``others_weight`` × the other agents' smooth-L1.

        ``final_laplace``: Laplace NLL of the focal's best mode (smallest ΣL2 over valid steps) in the
        focal's frame, averaged over the valid (sample, step, coordinate) elements; ``final_cls``:
        soft-target cross-entropy (targets ``softmax(−ΣL2 / #valid)``), averaged over samples with a
        valid step; ``others_reg``: smooth-L1 of the other agents' most probable mode against their
        future relative to their current position (valid there, real, future step observed; every
        agent type, as in HiVT's code — DeMo's backbone instead drops type "other").
        """
        pos, valid = batch["agent_hist_pos"], batch["agent_hist_valid"].bool()
        heading = batch["agent_hist_heading"] * valid.to(pos.dtype)
        position, cos, sin = agent_frames(pos[:, :1], heading[:, :1], valid[:, :1])
        c, s, origin = cos[:, 0, None], sin[:, 0, None], position[:, 0, None]
        target = rotate_to_local(batch["agent_fut_pos"][:, 0] - origin, c, s)  # [B, T, 2]
        fut_valid = batch["agent_fut_valid"][:, 0].bool()
        loc = rotate_to_local(output.traj - origin[:, None], c[:, None], s[:, None])  # [B, K, T, 2]

        l2 = losses.mode_l2_distance(loc, target, fut_valid)  # [B, K]
        best = l2.argmin(dim=-1)
        rows = torch.arange(loc.shape[0], device=loc.device)
        mu, sigma = loc[rows, best], output.scale[rows, best]
        sigma = sigma + (sigma.detach().clamp(min=1e-6) - sigma.detach())  # clamp the value, not the gradient
        nll = torch.log(2 * sigma) + (target - mu).abs() / sigma  # [B, T, 2]
        weight = fut_valid.unsqueeze(-1).to(nll.dtype).expand_as(nll)
        reg = (nll * weight).sum() / weight.sum().clamp(min=1.0)
        steps = fut_valid.sum(dim=-1)
        has = (steps > 0).to(l2.dtype)
        soft = F.softmax(-l2 / steps.clamp(min=1).unsqueeze(-1).to(l2.dtype), dim=-1).detach()
        ce = -(soft * F.log_softmax(output.logits.float(), dim=-1)).sum(-1)
        cls = (ce * has).sum() / has.sum().clamp(min=1.0)

        others_target = batch["agent_fut_pos"][:, 1:] - pos[:, 1:, -1:]
        others_valid = (batch["agent_fut_valid"][:, 1:].bool() & valid[:, 1:, -1:]
                        & batch["agent_mask"][:, 1:, None].bool())
        others = losses.masked_smooth_l1(output.others_traj, others_target, others_valid)
        terms = {"final_laplace": reg, "final_cls": cls, "others_reg": others}
        terms["total"] = reg + cls + float(self.config.others_weight) * others
        return terms


@register_backbone("hivt")
def build_hivt(config: str | HiVTConfig = "paper", t_fut: int | None = None,
               norm_lengths: Sequence[int] | None = None, t_hist: int | None = None,
               length_positions: bool | None = None) -> HiVT:
    """Build HiVT from a named size (``"paper"`` = HiVT-64, ``"paper128"``, ``"small"``) or a ``HiVTConfig``.

    ``t_fut`` (60 for AV2, 30 for AV1), ``norm_lengths``, ``t_hist`` and ``length_positions``
    override the config's when given.
    """
    return HiVT(sized_config(config, CONFIGS, "HiVT", t_fut=None if t_fut is None else int(t_fut),
                             norm_lengths=None if norm_lengths is None else tuple(norm_lengths),
                             t_hist=None if t_hist is None else int(t_hist),
                             length_positions=None if length_positions is None else bool(length_positions)))
