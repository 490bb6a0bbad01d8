"""DTO: distillation from a full-length teacher (Monti et al., "How many observations are enough?
Knowledge distillation for trajectory forecasting", CVPR 2022), as an arbitrary-length baseline.

What follows the paper: a teacher that sees the full history is trained first and frozen; a
student of the *same architecture* learns from short histories with (a) an encoder loss making its
encoder representations mimic the teacher's and (b) a decoder loss matching the teacher's outputs
**and attention coefficients**; inference uses the student alone. As an arbitrary-length baseline
the student is trained on variable lengths, following LaKD's adaptation ("distil from complete
trajectories into arbitrary length trajectories"; specs/baselines.md §1).

Choices where the paper is silent ([P] in the spec):

* Teacher = Ori (the backbone trained on ``t_obs`` steps), trained here as stage ``teacher`` with
  the run's preset, or — ``teacher_record=auto`` — loaded from an existing complete Ori record of
  the same dataset / backbone / preset / train lengths / windows / seed (found by rebuilding Ori's
  config hash); ``teacher_record=<path to record.json>`` names one explicitly. Without a match,
  ``auto`` trains the teacher and says so.
* The student is **initialised from the teacher** (option ``init_from_teacher``), so its modes
  correspond to the teacher's by index and outputs can be matched mode by mode.
* Student lengths: every training length, the full one included; each batch is stacked once per
  length (one forward, per-sample ``obs_len``). The teacher sees the same sample at full length:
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
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Iterator, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from baselines.fln import masked_token_mse, prob_kl
from lengthbench.core.errors import DataError, UserError
from lengthbench.core.method import Method, Prediction, backbone_prediction, build_backbone, truncated_loss
from lengthbench.backbones.multilength import lengths_grid, truncated_views
from lengthbench.core.protocol import truncate_batch
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer import TrainTask, load_checkpoint

__all__ = ["DTO", "attention_kl", "attention_dropout_off", "find_ori_record"]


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


def find_ori_record(dataset: str, backbone: str, preset: Any, train_lengths: tuple[int, ...], windows: str,
                    seed: int, runs_root: Path) -> Optional[Path]:
    """The record.json of a complete Ori run with exactly these settings under ``runs_root``, if any.

    Ori's config is rebuilt through the runner (so its hash is the one ``lengthbench run --method
    ori`` would write), with the given preset values and training lengths.
    """
    from lengthbench.engine.records import ResultStore, config_hash
    from lengthbench.engine.runner import RunSpec, build_method

    preset_sets = [f"preset.{k}={v}" for k, v in preset.to_dict().items() if k != "name"]
    spec = RunSpec(method="ori", dataset=dataset, seed=seed, preset=preset.name, backbone=backbone,
                   train_lengths=",".join(str(v) for v in train_lengths), windows=windows, set_options=preset_sets)
    try:
        _, _, _, config = build_method(spec)
    except UserError:  # e.g. real data whose root only the DTO run was given: no teacher found
        return None
    store = ResultStore(runs_root)
    record = store.get("ori", dataset, config_hash(config), seed)
    if record is None or record.status != "complete" or not record.checkpoint:
        return None
    return store.record_path(dataset, "ori", record.config_hash, seed)


@register_method("dto")
class DTO(Method):
    """DTO on the shared backbone; see the module docstring."""

    name = "dto"
    label = "DTO"
    order = 30
    default_options = {"lambda_enc": 1.0, "lambda_dec": 1.0, "teacher_record": "", "init_from_teacher": True}

    def __init__(self, context) -> None:
        super().__init__(context)
        self.teacher = build_backbone(context)
        self.student = build_backbone(context)
        self.lengths = tuple(sorted(context.train_lengths))
        self.teacher_source = "not trained yet"

    def modules(self) -> dict[str, nn.Module]:
        """The student only: it alone is saved as the model and serves every length."""
        return {"student": self.student}

    # ------------------------------------------------------------------ teacher
    def _teacher_record_path(self, trainer: Any, windows: str) -> Optional[Path]:
        choice = str(self.options["teacher_record"]).strip()
        if not choice:
            return None
        if choice != "auto":
            return Path(choice)
        run_dir = Path(trainer.run_dir)
        if len(run_dir.parents) < 3:
            return None
        root = run_dir.parents[2]  # <root>/<dataset>/<method>/<hash>-s<seed> (ResultStore.run_dir)
        candidates = dict.fromkeys([tuple(self.context.train_lengths), tuple(self.protocol.lengths)])
        for lengths in candidates:
            path = find_ori_record(self.context.dataset, self.context.backbone, trainer.preset, lengths, windows,
                                   self.context.seed, root)
            if path is not None:
                return path
        return None

    def load_teacher_from_record(self, record_path: Path) -> None:
        """Load the teacher's weights from an Ori record's checkpoint (``model.pt``)."""
        from lengthbench.engine.records import ResultStore

        record = ResultStore(record_path.parent).load(record_path)
        if record.method != "ori" or not record.checkpoint:
            raise UserError(f"{record_path}: teacher_record must be a complete Ori record with a checkpoint "
                            f"(this one is {record.method!r}, checkpoint {record.checkpoint!r})")
        try:
            checkpoint = record.verified_checkpoint()
        except DataError as error:
            raise UserError(str(error)) from None
        state = load_checkpoint(checkpoint)
        if state.get("method") != "ori" or state.get("config_hash") != record.config_hash:
            raise UserError(f"{checkpoint}: not the checkpoint of {record_path}; rerun Ori or give another record")
        try:
            self.teacher.load_state_dict(state["modules"]["backbone"])
        except (KeyError, RuntimeError) as error:
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise UserError(f"{checkpoint}: Ori's backbone does not fit this DTO teacher ({first[:160]}); "
                            "use a record with the same backbone and size") from None
        self.teacher_source = f"ori record {record_path}"

    def fit_teacher(self, data: Any, trainer: Any) -> None:
        windows = getattr(data.train, "settings", {}).get("windows", "end")
        path = self._teacher_record_path(trainer, windows)
        if path is not None:
            self.load_teacher_from_record(path)
            trainer.log(f"[teacher] loaded from {path}")
            return
        if str(self.options["teacher_record"]).strip() == "auto":
            trainer.log("[teacher] teacher_record=auto: no complete Ori record with this config; training the teacher")
        full = self.protocol.t_obs
        task = TrainTask(modules={"teacher": self.teacher},
                         loss=lambda batch, epoch, step: truncated_loss(self.teacher, batch, full, self.protocol))
        trainer.fit(task, data.train, stage="teacher")
        self.teacher_source = "trained as stage 'teacher' (Ori's loss at the full length)"

    # ------------------------------------------------------------------ student
    def distillation_losses(self, batch: dict) -> dict[str, Tensor]:
        """The student's loss on every training length of ``batch`` against the frozen teacher.

        Returns the backbone's terms (averaged over copies), ``enc_mse``, ``dec_traj``,
        ``dec_prob_kl``, ``dec_attn_kl`` and ``total``.
        """
        size = int(batch["agent_hist_pos"].shape[0])
        views = len(self.lengths)
        full = self.protocol.t_obs
        with torch.no_grad():
            teacher_batch = truncate_batch(batch, full, self.protocol)
            t_enc = self.teacher.encode(teacher_batch, full)
            t_out = self.teacher.decode(t_enc, return_attention=True)

        grid = lengths_grid(self.lengths, size, batch["agent_hist_pos"].device)
        truncated, obs_len = truncated_views(batch, grid, self.protocol)
        s_enc = self.student.encode(truncated, obs_len)
        with attention_dropout_off(self.student):
            s_out = self.student.decode(s_enc, return_attention=True)
        terms = dict(self.student.loss(truncated, s_out))

        def per_view(x: Tensor) -> Tensor:  # [V·B, ...] -> [V, B, ...]
            return x.view(views, size, *x.shape[1:])

        enc = masked_token_mse(per_view(s_enc.agent_tokens), t_enc.agent_tokens[None], per_view(s_enc.agent_mask))
        traj = F.smooth_l1_loss(per_view(s_out.traj).float(), t_out.traj[None].float().expand(views, *t_out.traj.shape))
        prob = prob_kl(t_out.logits[None], per_view(s_out.logits))
        keys = per_view(s_enc.key_mask)
        attn = sum(attention_kl(t[None], per_view(s), keys) for t, s in zip(t_out.attention, s_out.attention))
        terms.update(enc_mse=enc, dec_traj=traj, dec_prob_kl=prob, dec_attn_kl=attn)
        terms["total"] = (terms["total"] + float(self.options["lambda_enc"]) * enc
                          + float(self.options["lambda_dec"]) * (traj + prob + attn))
        return terms

    def student_task(self) -> TrainTask:
        return TrainTask(modules={"student": self.student}, frozen={"teacher": self.teacher},
                         loss=lambda batch, epoch, step: self.distillation_losses(batch))

    def fit(self, data: Any, trainer: Any) -> None:
        self.fit_teacher(data, trainer)
        if self.options["init_from_teacher"]:
            self.student.load_state_dict(self.teacher.state_dict())
        trainer.fit(self.student_task(), data.train, stage="student")

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.student, batch, obs_len)

    def record_notes(self) -> dict[str, Any]:
        return {
            "teacher": self.teacher_source,
            "student_init": "from the teacher" if self.options["init_from_teacher"] else "fresh",
            "student_lengths": list(self.lengths),
            "teacher_length": self.protocol.t_obs,
            "distilled": "agent tokens after the scene encoder (MSE); final trajectories (SmoothL1) and mode "
                         "probabilities (KL); every decoder cross-attention map (KL over scene tokens, summed over layers)",
            "student_attention_dropout": "off in the decoder while distilling (weights are returned after dropout)",
            "inference": "student only",
        }
