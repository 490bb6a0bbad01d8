"""TaPD as a lengthbench method: the three-stage protocol and its ablation variants.

Registered names:

* ``tapd`` — the full method: OAF with parameter sharing (PS) + PKD (stage 1), TBM (stage 2),
  OAF fine-tuned on TBM-completed histories (stage 3). Inference: TBM then OAF when
  ``obs_len < H``; OAF alone at ``H`` (= ``t_obs``).
* ``tapd-oaf`` — PS + PKD: stage 1 only, no TBM.
* ``tapd-ps`` — PS only: stage 1 without PKD (prediction loss at every length), no TBM.

Stages (``Trainer.fit`` stage names; a finished stage is loaded when a stopped run is rerun):

1. ``oaf_pretrain`` — ``L_OAF = α·L_f + Σ_τ (L_reg^τ + L_cls^τ)`` on native truncated
   histories at every trained length τ, all lengths of one window in one batched forward pass
   (``OAF.forward_lengths``). The prediction terms are the backbone's own loss at each length
   (for DeMo its regression and classification terms, plus the Laplace/dense/others terms DeMo
   trains with). α follows ``tapd.schedule`` (``alpha_schedule=paper|code``).
   ``length_reduction=sum`` (default) sums the per-length losses as the paper's Σ_τ writes;
   ``mean`` averages them as the public code does. With AdamW the overall scale barely matters,
   but it sets the balance against α·L_f (α ≤ 1 is relative to the *sum* in the paper) and how
   often gradient clipping acts.
2. ``tbm`` — the TBM alone on the trained lengths below H (``Σ_{τ<H}``, same reduction),
   OAF untouched (not optimised, not even run).
3. ``oaf_finetune`` — TBM frozen; OAF starts from stage 1 and is trained on completed histories
   (``τ < H``: TBM top hypothesis for every backfilled agent; ``τ = H``: the native full history)
   with the **prediction loss only**, as the paper's Stage 3 text says. The public code keeps PKD
   on here, and the abstract and introduction say the completions "strengthen PKD": option
   ``finetune_pkd`` (off by default) adds stage 1's PKD term on the OAF's encodings of the
   completed inputs of adjacent lengths, weighted by the same α schedule restarted at the stage.
   The stage's learning rate restarts at the preset's peak with its own warm-up and cosine decay
   (the paper gives each stage the same optimiser settings); option ``finetune_lr_scale`` (default
   1) multiplies that schedule, so a run can measure how much of stage 3's effect is the restart.
   The paper's ``L_FT`` has no sum over τ: each (window, τ) is one training
   instance, so the loss is the mean over the trained lengths. ``finetune_norm``: which
   length-specific norms normalise a completed input — ``observed`` (default) or ``full`` (the
   norms of H). The paper does not say; its notation leans towards ``full`` (the fine-tuning loss
   is written L̃^H, the completed input "a standardized history of length T_obs", and the
   encoder's norms are indexed by the input's length), while the public code keeps the observed
   length's norms (specs: baselines.md). We keep the code's choice as the default because the
   length-specific norms exist to absorb the statistics of a τ-step observation, which a
   completed input still has in its observed part; ``full`` is the other reading, one option
   away. The same choice is used at inference.

Budget (``lengthbench.core.budget``, ``Preset.budget``): the OAF is the deployed forecaster, the
TBM an auxiliary model (it backfills the OAF's input; it does not forecast).

* ``budget=updates``: the OAF's U updates are split between ``oaf_pretrain`` and ``oaf_finetune``
  (option ``pretrain_share``: 0, the default, splits in proportion to the stages' paper epochs,
  ``stage1_epochs : stage3_epochs``, 1 : 1 unless set — quick: 155 + 155; a value in (0, 1) gives
  pre-training that share of U); the TBM gets its own U (quick: 310). ``tapd-oaf`` and ``tapd-ps``
  have one stage: U (quick: 310).
* ``budget=paper``: every stage its full epochs, ``stage1_epochs``/``stage2_epochs``/
  ``stage3_epochs`` (0 = the preset's ``epochs``; quick: 310 + 310 OAF updates, 310 TBM).

Every stage uses the preset's optimiser and LR schedule (warm-up + cosine, restarted per stage
and spanning the stage's own updates; the paper gives no fine-tuning schedule). α's E is the
pre-training stage's length in epochs as planned (fractional under ``budget=updates``: quick
2.5), so the PKD weight's cosine spans the stage as it is trained. Val curves at ``t_obs`` (OAF
alone) for both OAF stages; the TBM stage has none (it does not forecast).

Known limitation: with ``--windows all-ends`` a window ending at e < t_obs is also trained at
lengths τ > e (its steps before the recording began are simply unobserved), whereas the public
code only builds windows with τ ≤ e.
"""

from __future__ import annotations

import itertools
import math
from typing import Any, Sequence

import torch
from torch import Tensor, nn

from lengthbench.backbones.multilength import (
    StackedViews,
    concat_batches,
    per_view_losses,
    repeat_lanes,
    slice_batch,
    stack_views,
)
from lengthbench.core.budget import StagePlan
from lengthbench.core.errors import UserError
from lengthbench.core.method import Method, MethodContext, Prediction, output_prediction
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask

from .completion import complete_history, focal_backfill
from .modes import FinetuneNorm, LengthReduction
from .oaf import OAF
from .pkd import pkd_loss
from .schedule import AlphaSchedule, alpha_schedule
from .tbm import TBM, TBMConfig, TBMOutput, prefix_targets, tbm_loss

__all__ = ["TaPD", "TaPDPS", "TaPDOAF"]


class _TaPDBase(Method):
    """Shared machinery; subclasses set ``use_pkd`` and ``use_tbm``."""

    use_pkd: bool = True
    use_tbm: bool = True

    def __init__(self, context: MethodContext) -> None:
        super().__init__(context)
        self._check_options()
        self.lengths: tuple[int, ...] = tuple(sorted(set(context.train_lengths)))
        self.full = self.protocol.t_obs
        self.oaf = OAF(context, self.lengths)
        self.tbm_lengths = tuple(v for v in self.lengths if v < self.full)
        self.tbm: TBM | None = None
        if self.use_tbm:
            if not self.tbm_lengths:
                raise UserError(f"{self.name}: the TBM needs a training length below t_obs={self.full}; "
                                f"got --train-lengths {','.join(map(str, self.lengths))}")
            config = TBMConfig.for_backbone(self.oaf.backbone, context.backbone_size, t_hist=self.full,
                                            num_modes=int(self.options["tbm_modes"]),
                                            norm_lengths=self.tbm_lengths)
            self.tbm = TBM(config)
        self.stage1_epochs: float = 0.0  # set in fit: α's E, the pre-training stage's planned epochs
        self.stage_epochs: dict[str, float] = {}

    def _check_options(self) -> None:
        for key in ("stage1_epochs", "stage2_epochs", "stage3_epochs"):
            if key in self.options and int(self.options[key]) < 0:
                raise UserError(f"--set {key}={self.options[key]}: give 0 (the preset's epochs) or more")
        scale = float(self.options.get("finetune_lr_scale", 1.0))
        if not (math.isfinite(scale) and scale > 0):
            raise UserError(f"--set finetune_lr_scale={self.options['finetune_lr_scale']}: give a positive, finite "
                            "multiple of the preset's learning rate (1: the preset's)")
        share = float(self.options.get("pretrain_share", 0.0))
        if not 0.0 <= share < 1.0:
            raise UserError(f"--set pretrain_share={share}: give 0 (in proportion to the stages' epochs) or a share "
                            "of the OAF's updates in (0, 1)")

    # ------------------------------------------------------------------ Method API
    def modules(self) -> dict[str, nn.Module]:
        parts: dict[str, nn.Module] = {"oaf": self.oaf}
        if self.tbm is not None:
            parts["tbm"] = self.tbm
        return parts

    def training_stages(self) -> tuple[StagePlan, ...]:
        """OAF pre-training; with the TBM, then the TBM (auxiliary) and OAF fine-tuning. The OAF's stages
        share its updates by ``pretrain_share`` (0: in proportion to their epochs)."""
        def epochs(key: str) -> int | None:
            return int(self.options.get(key, 0)) or None

        share = float(self.options.get("pretrain_share", 0.0)) or None
        pretrain = StagePlan("oaf_pretrain", model="oaf", epochs=epochs("stage1_epochs"), weight=share)
        if self.tbm is None:
            return (pretrain,)
        return (pretrain, StagePlan("tbm", model="tbm", deployed=False, epochs=epochs("stage2_epochs")),
                StagePlan("oaf_finetune", model="oaf", epochs=epochs("stage3_epochs"),
                          weight=1.0 - share if share else None))

    def fit(self, data: Any, trainer: Trainer) -> None:
        plan = trainer.plan(self.training_stages(), data.train)
        if float(self.options.get("pretrain_share", 0.0)) and plan.protocol.value != "updates":
            raise UserError(f"--set pretrain_share={self.options['pretrain_share']}: splits the OAF's updates under "
                            "preset.budget=updates only; under budget=paper each stage has its own epochs")
        self.stage_epochs = {budget.stage: budget.epochs for budget in plan.stages}
        self.stage1_epochs = self.stage_epochs["oaf_pretrain"]
        self._alpha = alpha_schedule(self.options.get("alpha_schedule", AlphaSchedule.PAPER), self.stage1_epochs)
        full = self.protocol.t_obs
        trainer.fit(TrainTask(modules={"oaf": self.oaf}, loss=self.stage1_loss, val_predict=self.predict,
                              val_length=full), data.train, stage="oaf_pretrain")
        if self.tbm is None:
            return
        trainer.fit(TrainTask(modules={"tbm": self.tbm}, loss=self.stage2_loss), data.train, stage="tbm")
        trainer.fit(TrainTask(modules={"oaf": self.oaf}, loss=self.stage3_loss, frozen={"tbm": self.tbm},
                              val_predict=self.predict, val_length=full,
                              lr_scale=float(self.options["finetune_lr_scale"])), data.train, stage="oaf_finetune")

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        """``obs_len < H`` (full method): TBM → completed history → OAF; else OAF alone."""
        if self.tbm is None or obs_len >= self.full:
            output, _ = self.oaf(batch, obs_len)
            return output_prediction(output)
        tbm_out = self.tbm(batch, obs_len)
        completed = complete_history(batch, tbm_out, float(self.protocol.hz))
        output, _ = self.oaf(completed, self.full, norm_len=self._finetune_norm_len(obs_len))
        backfill, backfill_prob = focal_backfill(batch, tbm_out)
        prediction = output_prediction(output)
        prediction.backfill, prediction.backfill_prob = backfill, backfill_prob
        return prediction

    def inference_module(self, obs_len: int) -> nn.Module:
        """OAF, plus the TBM when ``obs_len < H`` (the modules on the inference path)."""
        method = self
        uses_tbm = self.tbm is not None and obs_len < self.full

        class TaPDInference(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.oaf = method.oaf
                self.tbm = method.tbm if uses_tbm else None

            def forward(self, batch: dict) -> Tensor:
                return method.predict(batch, obs_len).traj

        return TaPDInference()

    def record_notes(self) -> dict[str, Any]:
        notes: dict[str, Any] = {
            "trained_lengths": list(self.lengths),
            "components": {"parameter_sharing": True, "pkd": self.use_pkd, "tbm": self.use_tbm},
            "stages": ["oaf_pretrain"] + (["tbm", "oaf_finetune"] if self.use_tbm else []),
            "epochs_per_stage": dict(self.stage_epochs) or None,
            "length_specific_norms": "OAF encoder norms per trained length (backbone LengthNorm); decoder shared",
            "stage1_loss": ("alpha*L_f + " if self.use_pkd else "") + f"{self.options['length_reduction']} over "
                           "lengths of the backbone's prediction loss; all lengths of a window in one batched pass",
            "length_reduction": str(self.options["length_reduction"]),
        }
        if self.use_pkd:
            notes["pkd"] = {"pairs": [[a, b] for a, b in itertools.pairwise(self.lengths)],
                            "features": "all agents after the scene encoder, teacher detached",
                            "distance": "mean |diff| over channels, averaged over real agents observed in the "
                                        "student window",
                            "alpha_schedule": str(self.options["alpha_schedule"]),
                            "alpha_epochs": self.stage1_epochs or None}
        if self.use_tbm:
            notes["tbm"] = {"lengths": list(self.tbm_lengths), "modes": int(self.options["tbm_modes"]),
                            "decoder": "one head for all lengths: T_h-1 reversed-time offsets from each agent's oldest "
                                       "observed step, masked to the missing part",
                            "loss": f"WTA smooth-L1 + CE (label smoothing 0.2), all agents + focal x "
                                    f"{self.options['tbm_focal_weight']}, {self.options['length_reduction']} "
                                    "over lengths",
                            "completion": "top hypothesis per agent; agents observed at the oldest kept step are "
                                          "backfilled; velocity/heading by finite differences"}
            notes["finetune"] = {"loss": ("prediction, mean over trained lengths, + α·PKD on the completed inputs"
                                          if self.options["finetune_pkd"] else
                                          "prediction only (no PKD), mean over trained lengths"),
                                 "norm": str(self.options["finetune_norm"]),
                                 "inference_norm": str(self.options["finetune_norm"]),
                                 "lr_scale": float(self.options["finetune_lr_scale"])}
        return notes

    # ------------------------------------------------------------------ stage losses
    def _finetune_norm_len(self, obs_len: int) -> int | None:
        return int(obs_len) if self.options.get("finetune_norm") == FinetuneNorm.OBSERVED else None

    def _reduce_lengths(self, values: Sequence[Tensor]) -> Tensor:
        return self.options["length_reduction"].reduce(values)

    def stage1_loss(self, batch: dict, epoch: int, step: int) -> dict[str, Tensor]:
        """``α·L_f + Σ_τ L_pred^τ`` from one batched forward over all trained lengths."""
        fwd = self.oaf.forward_lengths(batch, self.lengths)
        per_length = [terms["total"] for terms in fwd.views.per_view_losses(self.oaf.loss, fwd.output)]
        terms = _per_length_terms(fwd.lengths, per_length)
        pred = self._reduce_lengths(per_length)
        terms["pred"] = pred.detach()
        total = pred
        if self.use_pkd:
            total = total + self._weighted_pkd(terms, fwd.encoding.agent_tokens, fwd.encoding.agent_mask,
                                               len(fwd.lengths), epoch)
        terms["total"] = total
        return terms

    def _weighted_pkd(self, terms: dict[str, Tensor], tokens: Tensor, mask: Tensor, num_lengths: int,
                      epoch: int) -> Tensor:
        """``α(epoch)·L_f`` over length-major ``tokens`` ``[L·B, N, D]`` (lengths ascending); logs
        ``pkd`` and ``alpha`` into ``terms``."""
        alpha = float(self._alpha(epoch))
        feature_loss = pkd_loss(tokens, mask, num_lengths)
        terms["pkd"], terms["alpha"] = feature_loss.detach(), torch.tensor(alpha)
        return alpha * feature_loss

    def _tbm_on_lengths(self, batch: dict, lengths: Sequence[int]) -> tuple[StackedViews, TBMOutput]:
        """TBM on every short length of every window at once: the stacked views (``views.full``
        holds the targets) and the TBM's output on their truncated rows."""
        views = stack_views(batch, lengths, self.protocol)
        return views, self.tbm(views.batch, views.obs_len, lanes=views.encode_lanes_once(self.tbm))

    def stage2_loss(self, batch: dict, epoch: int, step: int) -> dict[str, Tensor]:
        """``Σ_{τ<H} (L_reg^τ + L_cls^τ)`` of the TBM on the short trained lengths."""
        views, output = self._tbm_on_lengths(batch, self.tbm_lengths)
        targets, valid = prefix_targets(views.full, output)
        return tbm_loss(output, targets, valid, len(self.tbm_lengths), reduction=self.options["length_reduction"],
                        focal_weight=float(self.options["tbm_focal_weight"]))

    def stage3_loss(self, batch: dict, epoch: int, step: int) -> dict[str, Tensor]:
        """Prediction loss of the OAF on TBM-completed (τ < H) and native (τ = H) full histories."""
        self.tbm.eval()  # frozen: no dropout, no BatchNorm statistics update (the trainer does this too)
        with torch.no_grad():
            views, tbm_out = self._tbm_on_lengths(batch, self.tbm_lengths)
            completed = complete_history(views.batch, tbm_out, float(self.protocol.hz))
        lengths = list(self.tbm_lengths)
        blocks = [slice_batch(completed, views.rows(i)) for i in range(views.num_views)]
        if self.full in self.lengths:
            lengths.append(self.full)
            blocks.append(batch)
        lanes = self.oaf.backbone.encode_lanes(batch)
        if self.options["finetune_norm"] == FinetuneNorm.FULL:  # one pass: every block is a full-length input
            stacked = concat_batches(blocks)
            output, encoding = self.oaf(stacked, self.full, lanes=repeat_lanes(lanes, len(blocks)))
            per_length = [terms["total"] for terms in per_view_losses(self.oaf.loss, stacked, output, len(blocks))]
            tokens, masks = [encoding.agent_tokens], [encoding.agent_mask]
        else:  # one pass per observed length, each with that length's norms
            per_length, tokens, masks = [], [], []
            for length, block in zip(lengths, blocks, strict=True):
                norm_len = length if length < self.full else None
                output, encoding = self.oaf(block, self.full, lanes=lanes, norm_len=norm_len)
                per_length.append(self.oaf.loss(block, output)["total"])
                tokens.append(encoding.agent_tokens)
                masks.append(encoding.agent_mask)
        terms = _per_length_terms(lengths, per_length)
        total = torch.stack(per_length).mean()
        if self.options["finetune_pkd"]:  # the public code's stage 3 (module docstring); lengths ascend
            total = total + self._weighted_pkd(terms, torch.cat(tokens), torch.cat(masks), len(lengths), epoch)
        terms["total"] = total
        return terms


def _per_length_terms(lengths: Sequence[int], values: Sequence[Tensor]) -> dict[str, Tensor]:
    """``{"pred_L<τ>": value}`` for the step log (detached)."""
    return {f"pred_L{length}": value.detach() for length, value in zip(lengths, values, strict=True)}


_COMMON_OPTIONS = {"length_reduction": LengthReduction.SUM, "stage1_epochs": 0}
_SPLIT_OPTIONS = {"stage2_epochs": 0, "stage3_epochs": 0, "pretrain_share": 0.0}  # the three-stage method's


@register_method("tapd")
class TaPD(_TaPDBase):
    """PS + PKD + TBM, three stages."""

    name = "tapd"
    label = "TaPD"
    order = 90
    use_pkd = True
    use_tbm = True
    default_options = {**_COMMON_OPTIONS, **_SPLIT_OPTIONS, "alpha_schedule": AlphaSchedule.PAPER,
                       "finetune_norm": FinetuneNorm.OBSERVED, "tbm_modes": 6, "tbm_focal_weight": 1.0,
                       "finetune_pkd": False, "finetune_lr_scale": 1.0}
    # Options added after TaPD's first bench records: at these values a config keeps its hash.
    unhashed_defaults = {"finetune_pkd": False, "finetune_lr_scale": 1.0}


@register_method("tapd-oaf")
class TaPDOAF(_TaPDBase):
    """PS + PKD (stage 1 only)."""

    name = "tapd-oaf"
    label = "TaPD-OAF"
    order = 80
    use_pkd = True
    use_tbm = False
    default_options = {**_COMMON_OPTIONS, "alpha_schedule": AlphaSchedule.PAPER}


@register_method("tapd-ps")
class TaPDPS(_TaPDBase):
    """Parameter sharing + length-specific norms only (stage 1 without PKD)."""

    name = "tapd-ps"
    label = "TaPD-PS"
    order = 70
    use_pkd = False
    use_tbm = False
    default_options = dict(_COMMON_OPTIONS)
