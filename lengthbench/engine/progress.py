"""What a stage has done, counted as it happens: updates, batches, samples, seconds, val curve.

The trainer counts every optimiser update it takes (``StepControl.backward_and_step``), never a
formula of the budget; each checkpoint carries the counts at its point, so a killed and resumed
run counts the work its model holds exactly once (steps after the last checkpoint are redone and
counted when they are). ``training_record`` turns the stages' counts into the run record's
``training`` section, one entry per model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Optional, Sequence

from lengthbench.core.budget import StageBudget, TrainingPlan

__all__ = ["StageProgress", "training_record"]


@dataclass
class StageProgress:
    """The counts of one stage (``Trainer.fit``) so far.

    Attributes:
        stage, model, deployed: as planned (``StageBudget``).
        planned_updates: the stage's budget; ``updates``: updates actually taken.
        batches: batches processed; ``samples``: samples in them, over every process.
        seconds: wall time of training (data, steps, checkpoints), not of the val curve.
        val_seconds: wall time of the val-curve evaluations.
        val_curve: one point per finished epoch: ``{"epoch", "updates", "samples", "obs_len",
            "minADE_6", "minFDE_6"}``, ``updates``/``samples`` counted within the stage (empty when
            the stage has no val curve).
        loaded: the stage was found trained (``--resume``), its counts read from its checkpoint, or
            its model was taken from another run (``adopted_from``).
        adopted_from: the record the model was taken from (``Trainer.adopt``: IT's full-length
            model, DTO's teacher from an Ori record, ``baselines.ori.fit_as_ori``), its counts
            those of that run; "" for a stage trained in this run.
        segments: one per process that trained the stage (the first start and each resume):
            ``{"from_update", "git_revision"}``, so a run continued across sessions says which code
            took which updates (the record adds each one's ``to_update`` and leaves out a process
            that took none; updates from a checkpoint older than segments count as ``"unknown"``).
    """

    stage: str
    model: str
    deployed: bool
    planned_updates: int
    updates_per_batch: int = 1
    updates: int = 0
    batches: int = 0
    samples: int = 0
    seconds: float = 0.0
    val_seconds: float = 0.0
    val_curve: list[dict[str, Any]] = field(default_factory=list)
    loaded: bool = False
    adopted_from: str = ""
    segments: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def start(cls, budget: StageBudget, saved: Optional[Mapping[str, Any]] = None) -> "StageProgress":
        """A stage's counts at its start, or as a checkpoint saved them (``saved``)."""
        progress = cls(budget.stage, budget.model, budget.deployed, budget.updates, budget.updates_per_batch)
        for key in ("updates", "batches", "samples", "seconds", "val_seconds"):
            if saved and key in saved:
                setattr(progress, key, type(getattr(progress, key))(saved[key]))
        progress.val_curve = [dict(point) for point in (saved or {}).get("val_curve", [])]
        progress.segments = [dict(segment) for segment in (saved or {}).get("segments", [])]
        if progress.updates and not progress.segments:  # a checkpoint from before segments were kept
            progress.segments = [{"from_update": 0, "git_revision": "unknown"}]
        return progress

    def begin_segment(self, revision: str) -> None:
        """Training (re)starts here, at ``self.updates``, from code ``revision``; a segment that took
        no update yet is replaced."""
        if self.segments and self.segments[-1]["from_update"] == self.updates:
            self.segments.pop()
        self.segments.append({"from_update": self.updates, "git_revision": revision})

    def state(self) -> dict[str, Any]:
        """What a checkpoint keeps (plain numbers, lists and dicts: loadable with ``weights_only``)."""
        return {"updates": self.updates, "batches": self.batches, "samples": self.samples,
                "seconds": self.seconds, "val_seconds": self.val_seconds,
                "val_curve": [dict(point) for point in self.val_curve],
                "segments": [dict(segment) for segment in self.segments]}

    def stage_entry(self, steps_per_epoch: int) -> dict[str, Any]:
        """The stage's line in the record."""
        entry = {k: v for k, v in asdict(self).items() if k not in ("model", "deployed", "val_curve", "segments")}
        if not self.adopted_from:
            del entry["adopted_from"]
        entry["epochs"] = round(self.batches / steps_per_epoch, 6)
        ends = [segment["from_update"] for segment in self.segments[1:]] + [self.updates]
        entry["segments"] = [{**segment, "to_update": end} for segment, end in zip(self.segments, ends)
                             if end > segment["from_update"]]  # a process that took no update trained nothing
        entry["seconds"], entry["val_seconds"] = round(self.seconds, 3), round(self.val_seconds, 3)
        return entry


def training_record(plan: Optional[TrainingPlan], stages: Sequence[StageProgress], *, batch_size: int,
                    world_size: int, warmup_fraction: float) -> dict[str, Any]:
    """The record's ``training`` section: the protocol and, per model, its counts summed over its stages.

    ``{"protocol", "target_updates", "steps_per_epoch", "batch_size", "world_size", "warmup_fraction",
    "models": {model: {"deployed", "updates", "samples", "seconds", "val_seconds", "stages": [...],
    "val_curve": [...]}}}``; a model's stages (and their curve points, each with its ``stage`` and
    ``model_updates``, the model's updates over all its stages so far) in the order they were
    trained. ``{}`` when nothing was trained.
    """
    if plan is None or not stages:
        return {}
    models: dict[str, dict[str, Any]] = {}
    for progress in stages:
        model = models.setdefault(progress.model, {"deployed": progress.deployed, "updates": 0, "samples": 0,
                                                   "seconds": 0.0, "val_seconds": 0.0, "stages": [],
                                                   "val_curve": []})
        model["val_curve"] += [{"stage": progress.stage, **point, "model_updates": model["updates"] + point["updates"]}
                               for point in progress.val_curve]
        model["updates"] += progress.updates
        model["samples"] += progress.samples
        model["seconds"] = round(model["seconds"] + progress.seconds, 3)
        model["val_seconds"] = round(model["val_seconds"] + progress.val_seconds, 3)
        model["stages"].append(progress.stage_entry(plan.steps_per_epoch))
    return {"protocol": plan.protocol.value, "target_updates": plan.target_updates,
            "steps_per_epoch": plan.steps_per_epoch, "batch_size": batch_size, "world_size": world_size,
            "warmup_fraction": warmup_fraction, "models": models}
