"""CLLS: contrastive learning for length shift ("Adapting to Observation Length of Trajectory
Prediction via Contrastive Learning", CVPR 2025), on the shared backbone.

What follows the paper (its abstract is all that is public): contrastive learning during training
makes the backbone extract length-invariant features; no architectural change at inference.

Everything else is a choice ([P] in specs/baselines.md §4):

* Views: per scenario the full window (``t_obs`` steps) plus ``truncated_views`` (default 2)
  truncated windows (stacked by ``lengthbench.backbones.multilength.stack_views``) with the same
  end, their lengths drawn per sample, distinct, from the run's
  training lengths shorter than ``t_obs``; all views in one forward (per-sample ``obs_len``; the lanes,
  which do not depend on the length, encoded once per window and shared by its views).
* Embedding: ``z = normalize(g(h_focal))`` with h_focal the focal token after the scene encoder and
  g a 2-layer projection head D → 2D → D with GELU (128 → 256 → 128 at DeMo's paper size), used in
  training only (not part of ``inference_module``).
* Loss: ``mean over views of L_backbone + λ·NT-Xent`` (mean, not sum, over views, so the supervised
  term has Ori's scale); symmetric NT-Xent (SimCLR) with temperature τ, averaged over every pair
  of views: for a pair, each of the 2B embeddings has its counterpart as the positive and the other
  2B − 2 as negatives (focal agents only, so other agents of the same scene are never false
  negatives). τ = 0.1, λ = 0.1. No stop-gradient.
* Under ``torch.distributed`` the embeddings of every rank are gathered with
  ``torch.distributed.nn.functional.all_gather`` (gradients flow back to their rank): local
  anchors against the global candidates, so the loss equals the single-process loss of the global
  batch and the trainer's gradient average gives its exact gradient.

Budget: one stage (``main``) updating the deployed forecaster (``backbone``; the projection head
is trained in the same updates and not deployed): U updates under ``budget=updates`` and the
preset's epochs under ``budget=paper`` (both 310 at quick). Val curve at ``t_obs``.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lengthbench.backbones.multilength import stack_views
from lengthbench.core.budget import StagePlan
from lengthbench.core.errors import UserError
from lengthbench.core.method import Method, Prediction, backbone_prediction, build_backbone
from lengthbench.core.registry import register_method
from lengthbench.engine.distributed import dist_info
from lengthbench.engine.trainer_protocol import Trainer, TrainTask

__all__ = ["CLLS", "ProjectionHead", "gather_views", "nt_xent_pair", "multi_view_nt_xent", "draw_view_lengths"]


class ProjectionHead(nn.Module):
    """``[..., D] -> [..., D]``: Linear(D, 2D) → GELU → Linear(2D, D), L2-normalised."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x: Tensor) -> Tensor:
        return F.normalize(self.net(x).float(), dim=-1)


def gather_views(z: Tensor) -> tuple[Tensor, int]:
    """Every rank's ``z`` ``[V, B, d]`` concatenated over the batch → ``([V, W·B, d], rank·B)``.

    Outside ``torch.distributed`` (or with one process) returns ``(z, 0)``. Gradients flow back
    to the rank that produced each embedding.
    """
    rank, world = dist_info()
    if world <= 1:
        return z, 0
    from torch.distributed.nn.functional import all_gather

    parts = all_gather(z.contiguous())
    return torch.cat(list(parts), dim=1), rank * z.shape[1]


def nt_xent_pair(a: Tensor, b: Tensor, a_all: Tensor, b_all: Tensor, offset: int, tau: float) -> Tensor:
    """Symmetric NT-Xent of one pair of views.

    Args:
        a, b: ``[B, d]`` local L2-normalised embeddings of the same B scenarios in two views.
        a_all, b_all: ``[G, d]`` the global batch (``a``/``b`` at rows ``offset … offset+B−1``).
        offset: where the local batch sits in the global one.
        tau: temperature.
    Returns:
        mean over the 2B local anchors of ``−log softmax`` of the positive among the 2G − 1
        candidates other than the anchor itself.
    """
    size, total = a.shape[0], a_all.shape[0]
    anchors = torch.cat([a, b], dim=0)  # [2B, d]
    candidates = torch.cat([a_all, b_all], dim=0)  # [2G, d]
    logits = anchors @ candidates.t() / tau  # [2B, 2G]
    local = torch.arange(size, device=a.device) + offset
    self_index = torch.cat([local, local + total])
    positive = torch.cat([local + total, local])
    rows = torch.arange(2 * size, device=a.device)
    is_self = torch.zeros_like(logits, dtype=torch.bool)
    is_self[rows, self_index] = True
    logits = logits.masked_fill(is_self, float("-inf"))
    return F.cross_entropy(logits, positive)


def multi_view_nt_xent(z: Tensor, tau: float) -> Tensor:
    """NT-Xent averaged over every pair of views. z: ``[V, B, d]`` L2-normalised, V ≥ 2 (gathered across ranks)."""
    views = z.shape[0]
    if views < 2:
        raise ValueError("multi_view_nt_xent needs at least two views")
    z_all, offset = gather_views(z)
    pairs = [(i, j) for i in range(views) for j in range(i + 1, views)]
    return sum(nt_xent_pair(z[i], z[j], z_all[i], z_all[j], offset, tau) for i, j in pairs) / len(pairs)


def draw_view_lengths(full: int, pool: tuple[int, ...], views: int, batch_size: int,
                      device: torch.device | None = None) -> Tensor:
    """``[1 + views, B]``: row 0 the full length, then per sample ``views`` distinct lengths from ``pool``."""
    pool_t = torch.tensor(pool, dtype=torch.long)
    order = torch.rand(batch_size, len(pool)).argsort(dim=1)[:, :views]  # [B, views]
    truncated = pool_t[order].t()  # [views, B]
    full_row = torch.full((1, batch_size), full, dtype=torch.long)
    return torch.cat([full_row, truncated], dim=0).to(device)


@register_method("clls")
class CLLS(Method):
    """CLLS on the shared backbone; see the module docstring."""

    name = "clls"
    label = "CLLS"
    order = 60
    default_options = {"truncated_views": 2, "tau": 0.1, "lambda_contrast": 0.1}

    def __init__(self, context) -> None:
        super().__init__(context)
        self.backbone = build_backbone(context)
        self.head = ProjectionHead(self.backbone.hidden_dim)
        self.pool = tuple(sorted(v for v in context.train_lengths if v < self.protocol.t_obs))
        requested = int(self.options["truncated_views"])
        if requested < 1:
            raise UserError(f"--set truncated_views={requested}: clls needs at least one truncated view")
        if not self.pool:
            raise UserError(f"clls: no training length shorter than {self.protocol.t_obs}; "
                            "give --train-lengths with at least one shorter length")
        if float(self.options["tau"]) <= 0:
            raise UserError(f"--set tau={self.options['tau']}: the temperature must be positive")
        self.views = min(requested, len(self.pool))

    def modules(self) -> dict[str, nn.Module]:
        """Backbone and projection head (both trained and checkpointed; inference uses the backbone)."""
        return {"backbone": self.backbone, "head": self.head}

    def training_losses(self, batch: dict) -> dict[str, Tensor]:
        """All views in one forward: the backbone's terms (mean over views), ``contrast`` and ``total``."""
        size = int(batch["agent_hist_pos"].shape[0])
        grid = draw_view_lengths(self.protocol.t_obs, self.pool, self.views, size, batch["agent_hist_pos"].device)
        views = stack_views(batch, grid, self.protocol)
        encoding = self.backbone.encode(views.batch, views.obs_len, lanes=views.encode_lanes_once(self.backbone))
        terms = dict(self.backbone.loss(views.batch, self.backbone.decode(encoding)))
        z = views.split(self.head(encoding.focal))  # [1 + views, B, D]
        contrast = multi_view_nt_xent(z, float(self.options["tau"]))
        terms["contrast"] = contrast
        terms["total"] = terms["total"] + float(self.options["lambda_contrast"]) * contrast
        return terms

    def training_stages(self) -> tuple[StagePlan, ...]:
        return (StagePlan("main", model="backbone"),)

    def fit(self, data: Any, trainer: Trainer) -> None:
        trainer.plan(self.training_stages(), data.train)
        task = TrainTask(modules=self.modules(), loss=lambda batch, epoch, step: self.training_losses(batch),
                         val_predict=self.predict, val_length=self.protocol.t_obs)
        trainer.fit(task, data.train, stage="main")

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.backbone, batch, obs_len)

    def inference_module(self, obs_len: int) -> nn.Module:
        backbone, method = self.backbone, self

        class _Inference(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.backbone = backbone

            def forward(self, batch: dict) -> Tensor:
                return method.predict(batch, obs_len).traj

        return _Inference()

    def record_notes(self) -> dict[str, Any]:
        return {
            "views": f"full ({self.protocol.t_obs}) + {self.views} truncated per sample from {list(self.pool)}",
            "embedding": "projection head (D→2D→D, GELU, L2-normalised) on the focal token after the scene "
                         "encoder; training only",
            "loss": "mean over views of the backbone loss + lambda * symmetric NT-Xent averaged over view pairs",
            "negatives": "other scenarios' focal agents in the (globally gathered) batch",
        }
