"""Ori: the backbone trained on the full standard history only, evaluated at every length.

This is the reference every length-adaptive method is compared against: the "observation
length shift" is Ori's error growth when the history it sees is shorter than the one it was
trained on (TaPD paper, Sec. 1; specs/baselines.md §0). Shorter inputs at evaluation are made
by truncating the oldest steps (``protocol.truncate``), exactly as for every other method.

Budget: one stage (``main``) updating the one deployed forecaster (``backbone``): U updates under
``budget=updates`` (quick: 310), the preset's epochs under ``budget=paper`` (quick: 5 × 62 = 310);
Ori is the "plain method" whose epochs × steps per epoch define U. Val curve at ``t_obs``.

**Ori's model inside other methods.** IT's full-length model and DTO's teacher *are* Ori's model
(the TaPD paper's IT row equals Ori's at 50 steps). ``fit_as_ori`` takes it from a complete Ori
record of the same config and seed when the runs folder has one (``MethodContext.find_record``;
the record's training counts are kept, ``Trainer.adopt``), and otherwise trains it as Ori: a
backbone built first after the run's seeding (Ori's initialisation) and trained on ``ori_task``
(Ori's loss, val curve and batches) is what Ori's run would give with the same code, bit for bit
on one CPU process (``tests/test_ori_reuse.py``; other devices, world sizes or code versions can
round differently, and an Ori record trained by earlier code is that code's model). Either way
the method deploys Ori's model, and a sweep saves one Ori run per seed for each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from torch import nn

from lengthbench.core.budget import StagePlan, TrainingPlan
from lengthbench.core.errors import DataError, UserError
from lengthbench.core.method import (
    Method,
    MethodContext,
    Prediction,
    backbone_prediction,
    build_backbone,
    truncated_loss,
)
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask

__all__ = ["Ori", "ORI_STAGE", "ori_task", "find_ori_record", "load_ori_record", "ori_training_counts", "fit_as_ori"]

ORI_STAGE = "main"


def ori_task(name: str, model: nn.Module, protocol: TruncationProtocol) -> TrainTask:
    """Ori's training of ``model`` (saved as ``name``): its loss at ``t_obs``, its val curve at
    ``t_obs`` and Ori's sample order (``order_key``), whatever the stage is called."""
    full = protocol.t_obs
    return TrainTask(modules={name: model},
                     loss=lambda batch, epoch, step: truncated_loss(model, batch, full, protocol),
                     val_predict=lambda batch, obs_len: backbone_prediction(model, batch, obs_len),
                     val_length=full, order_key=ORI_STAGE)


def find_ori_record(context: MethodContext) -> Optional[Path]:
    """A complete Ori record of this run's config and seed (``context.find_record``), trained on
    the run's training lengths or else the protocol's; None without one (or without a finder)."""
    if context.find_record is None:
        return None
    for lengths in dict.fromkeys([tuple(context.train_lengths), tuple(context.protocol.lengths)]):
        path = context.find_record("ori", train_lengths=lengths)
        if path is not None:
            return path
    return None


def load_ori_record(record_path: Path, model: nn.Module, role: str) -> Any:
    """Load Ori's backbone from the record's checkpoint into ``model``; returns the record.

    Raises:
        UserError: naming the file, when it is not a complete Ori record with a verified
            checkpoint, or its backbone does not fit ``model`` (``role`` says what it was to be).
    """
    from lengthbench.engine.checkpoint import load_checkpoint
    from lengthbench.engine.records import ResultStore

    record = ResultStore(record_path.parent).load(record_path)
    if record.method != "ori" or not record.checkpoint:
        raise UserError(f"{record_path}: the {role} must come from a complete Ori record with a checkpoint "
                        f"(this one is {record.method!r}, checkpoint {record.checkpoint!r})")
    try:
        checkpoint = record.verified_checkpoint()
    except DataError as error:
        raise UserError(str(error)) from None
    state = load_checkpoint(checkpoint)
    if state.get("method") != "ori" or state.get("config_hash") != record.config_hash:
        raise UserError(f"{checkpoint}: not the checkpoint of {record_path}; rerun Ori or give another record")
    try:
        model.load_state_dict(state["modules"]["backbone"])
    except (KeyError, RuntimeError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserError(f"{checkpoint}: Ori's backbone does not fit the {role} ({first[:160]}); "
                        "use a record with the same backbone and size") from None
    return record


def ori_training_counts(record: Any) -> dict[str, Any]:
    """What Ori's record says its training took (``StageProgress.state`` keys: updates, batches,
    samples, seconds, val seconds, val curve, segments); ``{}`` for a record without them."""
    model = (record.training or {}).get("models", {}).get("backbone")
    stages = [s for s in (model or {}).get("stages", []) if s.get("stage") == ORI_STAGE]
    if not stages:
        return {}
    stage = stages[0]
    curve = [{k: v for k, v in point.items() if k not in ("stage", "model_updates")}
             for point in model.get("val_curve", []) if point.get("stage") == ORI_STAGE]
    segments = [{k: v for k, v in segment.items() if k != "to_update"} for segment in stage.get("segments", [])]
    if not segments and stage.get("updates"):  # a record from before segments were kept: its own revision
        segments = [{"from_update": 0, "git_revision": record.git_revision or "unknown"}]
    return {**{k: stage[k] for k in ("updates", "batches", "samples", "seconds", "val_seconds") if k in stage},
            "val_curve": curve, "segments": segments}


def _adoption_mismatch(record: Any, counts: dict[str, Any], plan: TrainingPlan, stage: str) -> Optional[str]:
    """Why ``record``'s training is not the one ``stage`` of ``plan`` would do (None: it is)."""
    training = record.training or {}
    if not counts:
        return "it holds no training counts"
    budget = plan[stage]
    theirs = (training.get("protocol"), training.get("steps_per_epoch"), counts.get("updates"))
    ours = (plan.protocol.value, plan.steps_per_epoch, budget.updates)
    if theirs != ours:
        return (f"it trained {theirs[2]} updates of {theirs[1]} batches per epoch under budget={theirs[0]}, "
                f"this stage plans {ours[2]} of {ours[1]} under budget={ours[0]}")
    return None


def fit_as_ori(stage: str, model: nn.Module, data: Any, trainer: Trainer, context: MethodContext,
               plan: TrainingPlan, record: str = "auto", role: str = "model") -> str:
    """Give ``model`` Ori's training as ``stage`` of ``plan``; returns where its weights came from
    (for the record's notes).

    ``record``: ``"auto"`` takes the model of a complete Ori record of this run's config and seed
    (``find_ori_record``) when its training is the one this stage plans (else, or when it cannot
    be read, trains it and says why); ``""`` always trains it; a path takes that Ori record's model
    whatever it is (``UserError`` when it cannot be used). A taken stage keeps the record's
    counts (``Trainer.adopt``). ``model`` must be built first after the run's seeding (Ori's
    initialisation) for a trained one to be Ori's model.
    """
    choice = str(record).strip()
    if choice == "auto":
        path = find_ori_record(context)
    else:
        path = Path(choice) if choice else None
    if choice == "auto" and path is None:
        where = "in this runs folder" if context.find_record is not None else "(no runs folder to look in)"
        trainer.log(f"[{stage}] no complete Ori record of this config and seed {where}; training it as Ori")
    if path is not None:
        initial = {key: value.clone() for key, value in model.state_dict().items()}
        try:
            taken = load_ori_record(path, model, role)
            counts = ori_training_counts(taken)
            why = _adoption_mismatch(taken, counts, plan, stage) if choice == "auto" else None
        except (UserError, DataError) as error:
            if choice != "auto":
                raise
            why = str(error).splitlines()[0]
        if why is None:
            source = "/".join(path.parts[-4:]) if choice == "auto" else str(path)  # <dataset>/ori/<run>/record.json
            trainer.adopt(stage, counts, source)
            return f"Ori's model, taken from {source}"
        model.load_state_dict(initial)  # Ori's initialisation again, whatever a failed load left
        trainer.log(f"[{stage}] not taking Ori's model from {path}: {why}; training it as Ori")
    trainer.fit(ori_task(stage, model, context.protocol), data.train, stage=stage)
    return f"trained here as stage {stage!r} exactly as Ori (its initialisation, batches and loss)"


@register_method("ori")
class Ori(Method):
    name = "ori"
    label = "Ori"
    order = 10

    def __init__(self, context) -> None:
        super().__init__(context)
        self.backbone = build_backbone(context)

    def modules(self):
        return {"backbone": self.backbone}

    def training_stages(self) -> tuple[StagePlan, ...]:
        return (StagePlan(ORI_STAGE, model="backbone"),)

    def fit(self, data, trainer: Trainer) -> None:
        trainer.plan(self.training_stages(), data.train)
        trainer.fit(ori_task("backbone", self.backbone, self.protocol), data.train, stage=ORI_STAGE)

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.backbone, batch, obs_len)

    def record_notes(self):
        return {"trained_lengths": [self.protocol.t_obs]}
