"""DTO: distillation from a full-length teacher (Monti et al., "How many observations are enough?
Knowledge distillation for trajectory forecasting", CVPR 2022), as an arbitrary-length baseline.

What follows the paper: a teacher that sees the full history is trained first and frozen; a
student of the *same architecture* learns from short histories with (a) an encoder loss making its
encoder representations mimic the teacher's and (b) a decoder loss matching the teacher's outputs
**and attention coefficients**; inference uses the student alone. As an arbitrary-length baseline
the student is trained on variable lengths, following LaKD's adaptation ("distil from complete
trajectories into arbitrary length trajectories"; specs/baselines.md §1).

Choices where the paper is silent ([P] in the spec):

* Teacher = Ori (the backbone trained on ``t_obs`` steps), ``baselines.ori.fit_as_ori``: with
  ``teacher_record=auto`` (the default) it is taken from a complete Ori record of the same
  dataset / backbone / preset / windows / seed, trained on this run's training lengths or the
  protocol's, when the runs folder has one whose training is the one the teacher's stage plans
  (asked of the context's ``find_record``, which the runner supplies);
  ``teacher_record=<path to record.json>`` names one explicitly (any Ori record: then the
  teacher is that model); ``teacher_record=`` (empty) always trains it. Trained here, it is built
  first after the run's seeding and trained as stage ``teacher`` exactly as Ori (Ori's
  initialisation, loss and batches): what Ori's run would give with the same code (bit for bit on
  one CPU process, tested). A teacher taken from a record keeps that record's training counts in
  this one (``adopted_from``).
* The student's initialisation (option ``init_from_teacher``): ``true`` starts it **from the
  teacher's weights**, so its modes correspond to the teacher's by index from the first step
  (the spec's proposal); ``false`` starts it fresh, and the index-matched output losses teach its
  mode k to follow the teacher's mode k. ``auto`` (the default) is ``true`` under ``budget=paper``
  and ``false`` under ``budget=updates``: there every deployed forecaster's weights get exactly U
  updates, and a student started from the teacher would deploy the teacher's U as well (2U, the
  teacher's Ori-loss training included) against every other row's U.
* Student lengths: every training length, the full one included; each batch is stacked once per
  length (one forward, per-sample ``obs_len``; the lanes encoded once per window and shared by its
  copies, as they do not depend on the length). The teacher sees the same sample at full length:
  same end time, same agents and lanes, so tokens and attention maps align one to one.
* Loss: ``L_backbone(student, mean over copies) + λ_enc·MSE(H_s, sg H_t) +
  λ_dec·[SmoothL1(Ŷ_s, sg Ŷ_t) + KL(sg π_t ‖ π_s) + Σ_layers KL(sg A_t ‖ A_s)]`` with
  H = agent tokens after the scene encoder over agents real for the student, Ŷ/π = the final
  (hybrid-head) trajectories and mode probabilities, A = every decoder cross-attention map
  ``[B, heads, Q, S]`` (``decode(..., return_attention=True)``), KL over the S scene tokens, the
  teacher's map renormalised over the keys the student may attend to; λ_enc = λ_dec = 1.
* ``nn.MultiheadAttention`` returns its weights *after* attention dropout, which are not
  distributions; while distilling, the student's decoder runs with attention-probability dropout
  off (restored afterwards; every other dropout and drop-path stays on). The teacher is frozen
  (eval mode, no gradient).

Budget (``lengthbench.core.budget``): the student is the deployed forecaster (stage ``student``),
the teacher an auxiliary model (stage ``teacher``). Under ``budget=updates`` each gets its own U
(quick: teacher 310, student 310); under ``budget=paper`` each its full epochs (the same 310 + 310
at quick). A teacher taken from an Ori record is not trained here: its ``teacher`` entry in the
record's ``training`` holds the Ori record's counts and names it (``adopted_from``), as do the
notes. A student started from the teacher's weights (``init_from_teacher=true``, the ``auto``
choice under ``budget=paper``) deploys the teacher's updates too (the record says so:
``notes["student_init"]``, and the tables' budget footnote); a fresh one (``auto`` under
``budget=updates``) deploys exactly its own U. Val curves at ``t_obs`` for both.
"""

from __future__ import annotations

import contextlib
from enum import unique
from typing import Any, Iterator, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from baselines.fln import masked_token_mse, prob_kl
from baselines.ori import fit_as_ori
from lengthbench.backbones.multilength import stack_views
from lengthbench.core.budget import StagePlan, TrainingPlan
from lengthbench.core.method import Choice, Method, Prediction, backbone_prediction, build_backbone
from lengthbench.core.protocol import truncate_batch
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask

__all__ = ["DTO", "attention_kl", "attention_dropout_off"]


def attention_kl(teacher: Tensor, student: Tensor, key_mask: Tensor, eps: float = 1e-8) -> Tensor:
    """``KL(sg A_t ‖ A_s)`` over the keys, averaged over the other dims.

    Args:
        teacher: ``[..., B, H, Q, S]`` attention weights (broadcastable to ``student``), detached here.
        student: ``[..., B, H, Q, S]`` attention weights.
        key_mask: ``[..., B, S]`` bool, the keys the student may attend to; the teacher's weights
            are renormalised over them (a shorter history can hide agents the teacher sees).
    """
    mask = key_mask[..., None, None, :].to(torch.float32)  # [..., B, 1, 1, S]
    target = teacher.detach().float() * mask
    target = target / target.sum(-1, keepdim=True).clamp(min=eps)
    log_student = student.float().clamp(min=eps).log()
    kl = torch.xlogy(target, target) - target * log_student  # zero where target is zero
    return kl.sum(-1).mean()


@contextlib.contextmanager
def attention_dropout_off(module: nn.Module) -> Iterator[None]:
    """Within the block, every ``nn.MultiheadAttention`` in ``module`` runs without dropout."""
    saved = [(m, m.dropout) for m in module.modules() if isinstance(m, nn.MultiheadAttention)]
    try:
        for m, _ in saved:
            m.dropout = 0.0
        yield
    finally:
        for m, p in saved:
            m.dropout = p


@unique
class StudentInit(Choice):
    """The option ``init_from_teacher``: ``true`` / ``false``, or ``auto`` (``true`` under
    ``budget=paper``, ``false`` under ``budget=updates``; see the module docstring)."""

    AUTO = "auto"
    TRUE = "true"
    FALSE = "false"


def starts_from_teacher(choice: Any, budget: str) -> bool:
    """Whether the student starts from the teacher's weights, for option value ``choice`` (a
    ``StudentInit``, its string, or a bool given from Python) under budget protocol ``budget`` (a
    ``BudgetProtocol``, a ``str`` enum, or its value)."""
    if isinstance(choice, bool):
        return choice
    choice = StudentInit.parse(str(choice).lower(), "init_from_teacher")
    return budget == "paper" if choice is StudentInit.AUTO else choice is StudentInit.TRUE


_STUDENT_INIT_NOTE = {True: "from the teacher", False: "fresh", None: "not trained here"}


@register_method("dto")
class DTO(Method):
    """DTO on the shared backbone; see the module docstring."""

    name = "dto"
    label = "DTO"
    order = 30
    recipe_version = 1  # the teacher trained as Ori (its batches), or taken from Ori's record
    default_options = {"lambda_enc": 1.0, "lambda_dec": 1.0, "teacher_record": "auto",
                       "init_from_teacher": StudentInit.AUTO}

    def __init__(self, context) -> None:
        super().__init__(context)
        self.teacher = build_backbone(context)  # first: Ori's initialisation (module docstring)
        self.student = build_backbone(context)
        self.lengths = tuple(sorted(context.train_lengths))
        self.teacher_source = "not trained yet"
        self.student_from_teacher: Optional[bool] = None  # decided in ``fit`` (``starts_from_teacher``)

    def modules(self) -> dict[str, nn.Module]:
        """The student only: it alone is saved as the model and serves every length."""
        return {"student": self.student}

    # ------------------------------------------------------------------ teacher
    def fit_teacher(self, data: Any, trainer: Trainer, plan: TrainingPlan) -> None:
        """Take the teacher from Ori's record (option ``teacher_record``) or train it as Ori, as the
        stage ``teacher`` of ``plan`` (``baselines.ori.fit_as_ori``)."""
        self.teacher_source = fit_as_ori("teacher", self.teacher, data, trainer, self.context, plan,
                                         self.options["teacher_record"], role="DTO teacher")

    # ------------------------------------------------------------------ student
    def distillation_losses(self, batch: dict) -> dict[str, Tensor]:
        """The student's loss on every training length of ``batch`` against the frozen teacher.

        Returns the backbone's terms (averaged over copies), ``enc_mse``, ``dec_traj``,
        ``dec_prob_kl``, ``dec_attn_kl`` and ``total``.
        """
        full = self.protocol.t_obs
        with torch.no_grad():
            teacher_batch = truncate_batch(batch, full, self.protocol)
            t_enc = self.teacher.encode(teacher_batch, full)
            t_out = self.teacher.decode(t_enc, return_attention=True)

        views = stack_views(batch, self.lengths, self.protocol)
        s_enc = self.student.encode(views.batch, views.obs_len, lanes=views.encode_lanes_once(self.student))
        with attention_dropout_off(self.student):
            s_out = self.student.decode(s_enc, return_attention=True)
        terms = dict(self.student.loss(views.batch, s_out))

        per_view = views.split  # [V·B, ...] -> [V, B, ...]
        enc = masked_token_mse(per_view(s_enc.agent_tokens), t_enc.agent_tokens[None], per_view(s_enc.agent_mask))
        traj = F.smooth_l1_loss(per_view(s_out.traj).float(),
                                t_out.traj[None].float().expand(views.num_views, *t_out.traj.shape))
        prob = prob_kl(t_out.logits[None], per_view(s_out.logits))
        keys = per_view(s_enc.key_mask)
        maps = zip(t_out.attention, s_out.attention, strict=True)
        attn = sum(attention_kl(t[None], per_view(s), keys) for t, s in maps)
        terms.update(enc_mse=enc, dec_traj=traj, dec_prob_kl=prob, dec_attn_kl=attn)
        terms["total"] = (terms["total"] + float(self.options["lambda_enc"]) * enc
                          + float(self.options["lambda_dec"]) * (traj + prob + attn))
        return terms

    def student_task(self) -> TrainTask:
        return TrainTask(modules={"student": self.student}, frozen={"teacher": self.teacher},
                         loss=lambda batch, epoch, step: self.distillation_losses(batch),
                         val_predict=self.predict, val_length=self.protocol.t_obs)

    def training_stages(self) -> tuple[StagePlan, ...]:
        """The auxiliary teacher (trained here or taken from Ori's record), then the deployed student."""
        return (StagePlan("teacher", model="teacher", deployed=False), StagePlan("student", model="student"))

    def fit(self, data: Any, trainer: Trainer) -> None:
        plan = trainer.plan(self.training_stages(), data.train)
        self.fit_teacher(data, trainer, plan)
        self.student_from_teacher = starts_from_teacher(self.options["init_from_teacher"], plan.protocol)
        if self.student_from_teacher:
            self.student.load_state_dict(self.teacher.state_dict())
        trainer.fit(self.student_task(), data.train, stage="student")

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.student, batch, obs_len)

    def record_notes(self) -> dict[str, Any]:
        return {
            "teacher": self.teacher_source,
            "student_init": _STUDENT_INIT_NOTE[self.student_from_teacher],
            "student_lengths": list(self.lengths),
            "teacher_length": self.protocol.t_obs,
            "distilled": "agent tokens after the scene encoder (MSE); final trajectories (SmoothL1) and mode "
                         "probabilities (KL); every decoder cross-attention map (KL over scene tokens, summed over "
                         "layers)",
            "student_attention_dropout": "off in the decoder while distilling (weights are returned after dropout)",
            "inference": "student only",
        }
