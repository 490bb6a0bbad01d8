"""FLN: one network for all observation lengths (Xu & Fu, "Adapting to Length Shift: FlexiLength Network
for Trajectory Prediction", CVPR 2024), on the shared backbone.

What follows the paper: one network is trained on every training length at once; each length has
its own normalisation layers (FLA, length-specific norms) and its own "positional" parameters; a
temporal distillation (FLC) transfers knowledge from the longest input to the shorter ones, long →
short only; at inference the sub-network of the nearest trained length serves (specs/baselines.md §2).

Choices where the paper is silent or does not apply ([P] in the spec):

* Lengths: the run's training lengths (the protocol's by default: 10…50 on AV2, 5…20 on AV1),
  not the paper's three (S/M/L). Every copy of a sample ends at the same time (same agents, same
  frame), batched in one forward pass with a per-sample ``obs_len`` (masking equals truncation); the
  lanes, which do not depend on the length, are encoded once per window and shared by its copies.
* Length-specific norms: ``build_backbone(context, norm_lengths=train_lengths)`` (DeMo's encoder
  norms become ``LengthNorm``: ``norm_f``, the scene blocks' ``norm1``/``norm2`` and the final
  ``norm``; the decoder stays shared).
* Independent PE (option ``length_embedding``, default on): on **HiVT**, which has a positional
  table (its temporal transformer's), every training length gets its own table
  (``HiVTConfig.length_positions``, routed like the norms), as FLN's FLA does on HiVT; nothing else
  is added. **DeMo** has no positional encoding, so a learned per-length embedding (``nn.Embedding``
  over length indices, init N(0, 0.02) like DeMo's type embeddings) is the stand-in. The backbone
  contract has no hook before the scene transformer, so the embedding is added to the real agents'
  tokens **after** the scene encoder, before the decoder (the mode queries start from the focal
  token, so it reaches every head).
* Norms that stay shared: DeMo's Mamba blocks' own pre-norms (``backbones.demo``) and the decoder's;
  on HiVT the per-step agent–agent layer, the embeddings and the decoder (``backbones.hivt``).
* Loss (specs/baselines.md §2, FLC): ``L = Σ_L L_backbone(L) + λ·Σ_{L<L_max} [MSE(H_L, sg H_max)
  + KL(sg π_max ‖ π_L)]``, λ = 1 (option ``lambda_distill``). Both sums run over the training
  lengths, they are **not** averaged: with V lengths the supervised part is V times one length's
  loss (V× Ori's scale, at the same learning rate). ``L_backbone(L)`` is the backbone's own loss
  on the rows of length L (every returned backbone term is likewise the sum of its per-length
  values). H = the scene-encoder agent tokens (before the length embedding), the MSE over the
  agents real in both copies; π = the final mode probabilities.
* Routing: ``LengthNorm`` picks the nearest trained length (ties go to the longer one); the
  embedding uses the same rule (``nearest_length_index``).

Budget: one stage (``main``) updating the one deployed forecaster (``net``, all lengths at once):
U updates under ``budget=updates`` and the preset's epochs under ``budget=paper`` (both 310 at
quick). Each update sees every training length of its batch, so FLN does V forward/backward passes
per update, not V updates. Val curve at ``t_obs``.

This module also holds the distillation losses DTO shares (``masked_token_mse``, ``prob_kl``); stacking
the lengths of a window in one batch is ``lengthbench.backbones.multilength.stack_views``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lengthbench.backbones.base import DecoderOutput, LaneEncoding, ObsLen, SceneEncoding, obs_len_tensor
from lengthbench.backbones.layers.norms import nearest_length_index
from lengthbench.backbones.multilength import stack_views, sum_terms
from lengthbench.core.budget import StagePlan
from lengthbench.core.method import Method, Prediction, backbone_prediction, build_backbone
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask

__all__ = ["FLN", "LengthEmbeddedBackbone", "masked_token_mse", "prob_kl"]


# ----------------------------------------------------------------------------- shared helpers
def masked_token_mse(student: Tensor, teacher: Tensor, mask: Tensor) -> Tensor:
    """Mean squared error over the masked tokens' channels, teacher detached.

    Args:
        student: ``[..., N, D]`` tokens that receive the gradient.
        teacher: broadcastable to ``student``; detached here (stop-gradient).
        mask: ``[..., N]`` bool (broadcastable), True for tokens that count.
    Returns:
        a scalar; 0 (keeping the graph) when no token counts.
    """
    diff = (student.float() - teacher.detach().float()).pow(2)  # [..., N, D]
    weight = mask.to(diff.dtype).unsqueeze(-1).expand_as(diff)
    return (diff * weight).sum() / weight.sum().clamp(min=1.0)


def prob_kl(teacher_logits: Tensor, student_logits: Tensor) -> Tensor:
    """``KL(softmax(sg t) ‖ softmax(s))`` over the last dim, averaged over the other dims.

    Shapes: ``[..., K]`` each (teacher broadcastable to student).
    """
    student_log = F.log_softmax(student_logits.float(), dim=-1)
    teacher_log = F.log_softmax(teacher_logits.detach().float(), dim=-1).expand_as(student_log)
    kl = (teacher_log.exp() * (teacher_log - student_log)).sum(-1)
    return kl.mean()


# ----------------------------------------------------------------------------- the network
class LengthEmbeddedBackbone(nn.Module):
    """A backbone with length-specific norms plus a learned per-length embedding on agent tokens.

    Same ``encode``/``decode``/``loss``/``forward`` interface as the wrapped backbone. ``encode``
    adds ``embedding[nearest length of each sample]`` to the real agents' tokens ``[B, N, D]``
    after the backbone's scene encoder; ``encode_raw`` returns the backbone's encoding untouched.
    """

    def __init__(self, backbone: nn.Module, lengths: Sequence[int], use_embedding: bool = True) -> None:
        super().__init__()
        self.backbone = backbone
        self.lengths = tuple(sorted(set(int(v) for v in lengths)))
        self.register_buffer("_lengths", torch.tensor(self.lengths, dtype=torch.long), persistent=False)
        self.embedding = nn.Embedding(len(self.lengths), backbone.hidden_dim) if use_embedding else None
        if self.embedding is not None:
            nn.init.normal_(self.embedding.weight, std=0.02)

    def length_index(self, obs_len: Tensor) -> Tensor:
        """``[B]`` index into ``lengths`` of the trained length nearest each ``obs_len`` ``[B]`` (ties: longer)."""
        return nearest_length_index(obs_len.reshape(-1), self._lengths)

    def embed(self, encoding: SceneEncoding) -> SceneEncoding:
        """The encoding with the length embedding added to real agents' tokens (unchanged without one)."""
        if self.embedding is None:
            return encoding
        extra = self.embedding(self.length_index(encoding.obs_len))  # [B, D]
        extra = extra[:, None, :] * encoding.agent_mask[..., None].to(extra.dtype)  # [B, N, D]
        return dataclasses.replace(encoding, agent_tokens=encoding.agent_tokens + extra.to(encoding.agent_tokens.dtype))

    def encode_raw(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None,
                   norm_len: ObsLen | None = None) -> SceneEncoding:
        return self.backbone.encode(batch, obs_len, lanes, norm_len=norm_len)

    def encode(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None,
               norm_len: ObsLen | None = None) -> SceneEncoding:
        return self.embed(self.encode_raw(batch, obs_len, lanes, norm_len))

    def decode(self, encoding: SceneEncoding, return_attention: bool = False) -> DecoderOutput:
        return self.backbone.decode(encoding, return_attention=return_attention)

    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        return self.backbone.loss(batch, output)

    def forward(self, batch: dict, obs_len: ObsLen, return_attention: bool = False) -> DecoderOutput:
        return self.decode(self.encode(batch, obs_len), return_attention=return_attention)


# ----------------------------------------------------------------------------- the method
@register_method("fln")
class FLN(Method):
    """FLN on the shared backbone; see the module docstring."""

    name = "fln"
    label = "FLN"
    order = 40
    default_options = {"lambda_distill": 1.0, "length_embedding": True}

    def __init__(self, context) -> None:
        super().__init__(context)
        self.lengths = tuple(sorted(context.train_lengths))
        positional = bool(self.options["length_embedding"])
        backbone = build_backbone(context, norm_lengths=self.lengths, length_positions=positional)
        own_tables = bool(getattr(getattr(backbone, "config", None), "length_positions", False))  # HiVT's
        self.net = LengthEmbeddedBackbone(backbone, self.lengths, use_embedding=positional and not own_tables)

    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def training_losses(self, batch: dict) -> dict[str, Tensor]:
        """All training lengths of ``batch`` in one forward; Σ_L supervised loss plus λ·Σ_{L<max} distillation.

        Returns the backbone's terms (each summed over the lengths), ``distill_feat`` and
        ``distill_kl`` (each summed over the shorter lengths) and ``total``.
        """
        stacked = stack_views(batch, self.lengths, self.protocol)
        views = stacked.num_views
        raw = self.net.encode_raw(stacked.batch, stacked.obs_len, stacked.encode_lanes_once(self.net.backbone))
        output = self.net.decode(self.net.embed(raw))
        terms = sum_terms(stacked.per_view_losses(self.net.loss, output))  # Σ_v of each backbone term
        if views > 1:  # view views-1 is the longest length (lengths ascend)
            tokens = stacked.split(raw.agent_tokens)  # [V, B, N, D]
            mask = stacked.split(raw.agent_mask)  # [V, B, N]
            logits = stacked.split(output.logits)  # [V, B, K]
            feat = sum(masked_token_mse(tokens[v], tokens[-1], mask[v] & mask[-1]) for v in range(views - 1))
            kl = sum(prob_kl(logits[-1], logits[v]) for v in range(views - 1))
        else:
            feat = kl = output.logits.sum() * 0.0
        terms["distill_feat"], terms["distill_kl"] = feat, kl
        terms["total"] = terms["total"] + float(self.options["lambda_distill"]) * (feat + kl)
        return terms

    def training_stages(self) -> tuple[StagePlan, ...]:
        return (StagePlan("main", model="net"),)

    def fit(self, data: Any, trainer: Trainer) -> None:
        trainer.plan(self.training_stages(), data.train)
        task = TrainTask(modules=self.modules(), loss=lambda batch, epoch, step: self.training_losses(batch),
                         val_predict=self.predict, val_length=self.protocol.t_obs)
        trainer.fit(task, data.train, stage="main")

    def serving_length(self, obs_len: int) -> int:
        """The trained length whose norms and embedding serve ``obs_len``."""
        index = self.net.length_index(obs_len_tensor(obs_len, 1, self.protocol.t_obs, torch.device("cpu")))
        return self.lengths[int(index[0])]

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.net, batch, obs_len)

    def record_notes(self) -> dict[str, Any]:
        return {
            "trained_lengths": list(self.lengths),
            "serving_length_by_obs_len": {str(n): self.serving_length(n) for n in range(1, self.protocol.t_obs + 1)},
            "length_norms": "backbone LengthNorm (encoder norms), nearest trained length, ties to the longer",
            "length_embedding": ("learned per-length nn.Embedding added to real agents' tokens after the scene "
                                 "encoder (the contract has no hook before it); stand-in for FLN's independent PE")
            if self.options["length_embedding"] else "off",
            "distillation": "longest → shorter copies, stop-gradient on the longest: MSE on scene-encoder agent "
                            "tokens + KL on final mode probabilities, summed over the shorter lengths",
            "supervised_loss": "backbone loss summed over the training lengths (Σ_L L(L), not averaged; one forward)",
        }
