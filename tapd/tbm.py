"""TBM, the Temporal Backfilling Module (TaPD paper, "Temporal Backfilling Module", Stage 2).

An encoder–decoder independent of the OAF that, from a short history ``X^τ`` (τ < H) and the
map, predicts K hypotheses of the **missing prefix of every agent**.

What follows the paper:

* Same parameter-sharing principle as the OAF: one shared core for all short lengths, with
  length-specific norms (``LengthNorm``) in the encoder — after the agent Mamba (RMS) and in
  every scene-attention block and the final scene norm — and a decoder shared across lengths.
* Encoder = agent Mamba encoder (temporal encoding) + PointNet lane encoder + scene transformer
  (inter-agent interaction and map–trajectory fusion), built from the backbone's layers
  (``lengthbench.backbones.layers``), with DeMo's per-step input ``[dx, dy, d|v|, valid]``.
* Loss = Σ_{τ<H} (L_reg^τ + L_cls^τ): winner-take-all Smooth-L1 of the best hypothesis against
  the true missing segment + cross-entropy of the hypothesis scores against the best one
  (label smoothing 0.2, as the backbone's mode loss), so the reconstruction loss is "aligned
  with OAF's supervision" as the paper asks.

Choices where the paper is silent (all documented here):

* **One decoder for every τ.** The decoder predicts the whole ``T_h − 1`` steps back from each
  agent's **oldest observed step** ``o`` (its *anchor*), as offsets relative to the anchor's
  position, in reversed time (offset ``j`` is step ``o − 1 − j``). For a given τ only the first
  ``o`` offsets are used (masked to the missing part), so one head serves all lengths (the
  public code has one decoder per missing length). Because the offsets are relative to the
  anchor, the completed history is continuous at the junction by construction.
* Decoder: per agent, K mode queries = agent token + a learned mode embedding, one
  self-attention block across the K modes of that agent (diversity), then an MLP to the
  ``2·(T_h − 1)`` offsets and an MLP to the score. Vectorised over agents and modes.
* Supervised agents: every real agent observed in the kept window (``agent_mask``), at every
  hidden step where its true past is valid — also agents that first appear after the window's
  oldest step (their own earlier steps are the missing part). Completion only fills agents
  observed at the oldest kept step (``tapd.completion``); the extra supervision is kept because
  the paper reconstructs "the missing past of all agents" and it costs nothing at inference. The
  focal agent (the AOI, the one scored) also gets
  its own copy of both terms with weight ``focal_weight`` (default 1), mirroring how DeMo's loss
  and the public TBM supervise the focal agent separately from the others.
* Within one τ, the regression term is the mean over valid (agent, step, coordinate) elements
  and the classification term the mean over supervised agents; lengths are summed (paper) or
  averaged (``length_reduction``).
* Sizes (width, heads, block counts, dropout) are DeMo's for the run's size: the OAF's own
  config when the OAF is DeMo, else DeMo's config of the same preset size (``for_backbone``), so
  the TBM is a DeMo-sized encoder with a light decoder on every backbone (the paper builds the
  TBM from the same encoder family as its DeMo OAF).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lengthbench.backbones.base import LaneEncoding, ObsLen, init_linear_and_norms_, resolve_lengths
from lengthbench.backbones.layers.attention import SelfAttentionBlock
from lengthbench.backbones.layers.mamba import SSMInit, apply_ssm_init
from lengthbench.backbones.layers.mlp import mlp
from lengthbench.backbones.modules.demo_encoder import DeMoSceneEncoder, EncoderSizes
from lengthbench.backbones.multilength import unstack
from lengthbench.core.protocol import keep_mask

from .modes import LengthReduction

__all__ = ["TBMConfig", "TBMOutput", "TBM", "prefix_targets", "tbm_loss", "offsets_to_window"]


@dataclass(frozen=True)
class TBMConfig(EncoderSizes):
    """Sizes of the TBM: its scene encoder's (``EncoderSizes``, DeMo's fields; ``norm_lengths`` = the
    short training lengths, each with its own encoder norms) and its decoder's. ``t_hist`` = T_h
    (the standard history length)."""

    t_hist: int = 50
    mode_blocks: int = 1
    head_hidden: int = 256
    num_modes: int = 6
    ssm_init: SSMInit = SSMInit.DEMO  # as DeMoConfig.ssm_init: DeMo's/TaPD's Xavier Δ (short memory) or Mamba's

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "ssm_init", SSMInit.parse(self.ssm_init, "TBMConfig: ssm_init"))
        if self.t_hist < 2:
            raise ValueError(f"TBMConfig: t_hist must be at least 2, got {self.t_hist}")

    @classmethod
    def for_backbone(cls, backbone: nn.Module, size: str, **overrides) -> "TBMConfig":
        """The TBM's sizes for an OAF ``backbone`` of preset size ``size``.

        The TBM is a DeMo-style encoder whatever the OAF's backbone, so its sizes come from a DeMo
        config: the backbone's own when it is DeMo, else DeMo's config of the same size name
        (``small``/``paper``; DeMo's paper sizes for a size DeMo does not have)."""
        from lengthbench.backbones.demo import CONFIGS, DeMoConfig

        source = getattr(backbone, "config", None)
        if not isinstance(source, DeMoConfig):
            source = CONFIGS.get(size, CONFIGS["paper"])
        values = {f.name: getattr(source, f.name) for f in dataclasses.fields(EncoderSizes) if f.name != "norm_lengths"}
        values.update(head_hidden=source.head_hidden, ssm_init=source.ssm_init, **overrides)
        return cls(**values)

    @property
    def prefix_steps(self) -> int:
        """S = T_h − 1: the most steps that can be missing before an agent's oldest observed step."""
        return self.t_hist - 1


@dataclass
class TBMOutput:
    """The TBM's hypotheses for every agent (B samples, N agents, K modes, S = T_h − 1).

    Attributes:
        offsets: ``[B, N, K, S, 2]`` position of step ``anchor − 1 − j`` minus the anchor position.
        logits: ``[B, N, K]`` hypothesis scores.
        anchor: ``[B, N]`` long, each agent's oldest observed step in the kept window.
        anchor_pos: ``[B, N, 2]`` its position there.
        agent_mask: ``[B, N]`` bool, real agents with at least one observed kept step.
        obs_len: ``[B]`` long.
    """

    offsets: Tensor
    logits: Tensor
    anchor: Tensor
    anchor_pos: Tensor
    agent_mask: Tensor
    obs_len: Tensor

    @property
    def prob(self) -> Tensor:
        """``[B, N, K]`` hypothesis probabilities."""
        return self.logits.float().softmax(dim=-1)


class PrefixDecoder(nn.Module):
    """Per agent: K mode queries → self-attention across modes → offsets ``[S, 2]`` and a score."""

    def __init__(self, c: TBMConfig) -> None:
        super().__init__()
        self.steps, self.num_modes = c.prefix_steps, c.num_modes
        self.mode_embed = nn.Embedding(c.num_modes, c.hidden)
        self.mode_blocks = nn.ModuleList(
            SelfAttentionBlock(c.hidden, c.num_heads, c.mlp_ratio, c.qkv_bias, c.dropout, c.attn_dropout, c.drop_path)
            for _ in range(c.mode_blocks))
        self.norm = nn.LayerNorm(c.hidden)
        self.traj = mlp(c.hidden, c.head_hidden, 2 * c.prefix_steps)
        self.score = mlp(c.hidden, c.head_hidden // 4, 1)

    def forward(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """tokens ``[B, N, D]`` → offsets ``[B, N, K, S, 2]``, logits ``[B, N, K]``."""
        size, agents, dim = tokens.shape
        queries = tokens.reshape(size * agents, 1, dim) + self.mode_embed.weight.unsqueeze(0)  # [B·N, K, D]
        for block in self.mode_blocks:
            queries = block(queries)
        queries = self.norm(queries).view(size, agents, self.num_modes, dim)
        offsets = self.traj(queries).view(size, agents, self.num_modes, self.steps, 2)
        return offsets, self.score(queries).squeeze(-1)


class TBM(nn.Module):
    """Encoder (DeMo's scene encoder with the short lengths' norms, unidirectional agent Mamba:
    agent tokens ``[B, N, D]``) + prefix decoder. ``forward(batch, obs_len)`` on a batch truncated
    to ``obs_len``."""

    def __init__(self, config: TBMConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DeMoSceneEncoder(config.encoder_config())
        self.decoder = PrefixDecoder(config)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """DeMo's initialisation (Xavier Linear with zero bias, ``dt_proj`` included; unit norms), as
        TaPD's public TBM does; with ``ssm_init="mamba"`` Mamba's own Δ init is re-applied."""
        init_linear_and_norms_(self)
        apply_ssm_init(self, self.config.ssm_init)
        self.encoder.reset_type_embeddings()

    def encode_lanes(self, batch: dict) -> LaneEncoding:
        return self.encoder.encode_lanes(batch)

    def forward(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None) -> TBMOutput:
        pos, valid = batch["agent_hist_pos"], batch["agent_hist_valid"].bool()
        size, _, steps, _ = pos.shape
        lengths, host = resolve_lengths(obs_len, size, steps, pos.device)
        encoding = self.encoder(batch, lengths, lanes, host_lengths=host)
        agent_mask = encoding.agent_mask
        offsets, logits = self.decoder(encoding.agent_tokens)
        kept = valid & keep_mask(lengths, steps, device=pos.device)[:, None, :]
        anchor = kept.to(torch.int8).argmax(dim=-1)  # first observed kept step (0 when none)
        anchor_pos = pos.gather(2, anchor[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
        return TBMOutput(offsets=offsets, logits=logits, anchor=anchor, anchor_pos=anchor_pos,
                         agent_mask=agent_mask, obs_len=lengths)


def offsets_to_window(offsets: Tensor, anchor: Tensor, anchor_pos: Tensor, steps: int) -> tuple[Tensor, Tensor]:
    """Place reversed-time offsets on the history window.

    Args:
        offsets: ``[B, N, K, S, 2]``; anchor: ``[B, N]`` long; anchor_pos: ``[B, N, 2]``; steps: T_h.
    Returns:
        positions ``[B, N, K, T_h, 2]`` (``anchor_pos + offsets[anchor − 1 − t]`` for ``t < anchor``,
        ``anchor_pos`` elsewhere) and ``[B, N, T_h]`` bool, True where ``t < anchor``.
    """
    size, agents, modes, span, _ = offsets.shape
    t = torch.arange(steps, device=offsets.device)
    back = anchor.unsqueeze(-1) - 1 - t  # [B, N, T]
    in_prefix = back >= 0
    index = back.clamp(0, span - 1)[:, :, None, :, None].expand(-1, -1, modes, -1, 2)
    picked = offsets.gather(3, index) * in_prefix[:, :, None, :, None].to(offsets.dtype)
    return anchor_pos[:, :, None, None, :] + picked, in_prefix


def prefix_targets(full_batch: dict, output: TBMOutput) -> tuple[Tensor, Tensor]:
    """True missing segments in the decoder's parameterisation.

    Args:
        full_batch: the **untruncated** batch (same rows as the TBM's input).
        output: the TBM's output (for the anchors and the agent mask).
    Returns:
        targets ``[B, N, S, 2]`` (true position at ``anchor − 1 − j`` minus the anchor position)
        and valid ``[B, N, S]`` (that step exists, is truly observed, and the agent is real and observed).
    """
    pos, valid = full_batch["agent_hist_pos"], full_batch["agent_hist_valid"].bool()
    span = output.offsets.shape[3]
    j = torch.arange(span, device=pos.device)
    back = output.anchor.unsqueeze(-1) - 1 - j  # [B, N, S]
    exists = back >= 0
    index = back.clamp(min=0)
    true_pos = pos.gather(2, index.unsqueeze(-1).expand(-1, -1, -1, 2))
    true_valid = valid.gather(2, index) & exists & output.agent_mask.unsqueeze(-1)
    return true_pos - output.anchor_pos.unsqueeze(2), true_valid


def _per_length_mean(values: Tensor, weight: Tensor, num_lengths: int) -> Tensor:
    """Weighted mean of ``values`` within each length block: ``[L·B, …] → [L]``."""
    v = unstack(values * weight, num_lengths).reshape(num_lengths, -1).sum(-1)
    w = unstack(weight, num_lengths).reshape(num_lengths, -1).sum(-1)
    return v / w.clamp(min=1.0)


def tbm_loss(output: TBMOutput, targets: Tensor, valid: Tensor, num_lengths: int,
             reduction: LengthReduction | str = LengthReduction.SUM, focal_weight: float = 1.0,
             label_smoothing: float = 0.2) -> dict[str, Tensor]:
    """WTA Smooth-L1 + hypothesis cross-entropy per length, reduced over lengths.

    Args:
        output: TBM output on ``L·B`` length-major rows; targets ``[L·B, N, S, 2]``; valid ``[L·B, N, S]``.
        reduction: ``"sum"`` (the paper's Σ_τ) or ``"mean"`` over the L lengths.
    Returns:
        ``reg``, ``cls``, ``focal_reg``, ``focal_cls`` (reduced over lengths) and their weighted sum ``total``.
    """
    offsets, logits = output.offsets, output.logits
    w = valid.unsqueeze(2).to(offsets.dtype)  # [R, N, 1, S]
    dist = (torch.linalg.vector_norm(offsets - targets.unsqueeze(2), dim=-1) * w).sum(-1)  # [R, N, K]
    best = dist.argmin(dim=-1)  # [R, N]
    chosen = offsets.gather(2, best[:, :, None, None, None].expand(-1, -1, 1, *offsets.shape[3:])).squeeze(2)
    reg = F.smooth_l1_loss(chosen, targets, reduction="none")  # [R, N, S, 2]
    reg_w = valid.unsqueeze(-1).expand_as(reg).to(reg.dtype)
    supervised = valid.any(dim=-1).to(offsets.dtype)  # [R, N]
    cls = F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), best.reshape(-1),
                          label_smoothing=label_smoothing, reduction="none").view_as(supervised)
    terms = {
        "reg": _per_length_mean(reg, reg_w, num_lengths),
        "cls": _per_length_mean(cls, supervised, num_lengths),
        "focal_reg": _per_length_mean(reg[:, :1], reg_w[:, :1], num_lengths),
        "focal_cls": _per_length_mean(cls[:, :1], supervised[:, :1], num_lengths),
    }
    reduce = LengthReduction.parse(reduction, "tbm_loss reduction").reduce
    reduced = {k: reduce(v) for k, v in terms.items()}
    reduced["total"] = reduced["reg"] + reduced["cls"] + focal_weight * (reduced["focal_reg"] + reduced["focal_cls"])
    return reduced
