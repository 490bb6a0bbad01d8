"""The seam between methods and the engine: what a method may ask of a trainer.

A method declares its stages first (``Trainer.plan`` with ``core.budget.StagePlan``s: which model
each stage updates, whether it is a deployed forecaster, the stage's paper epochs, its updates per
batch); the trainer turns them into each stage's budget in optimiser updates under the preset's
protocol (``core.budget``). Then, per stage, it describes *what* to optimise with a ``TrainTask``
and hands it to ``Trainer.fit`` with the stage's name. Everything else — the optimiser, the
learning-rate schedule, mixed precision, distributed gradient averaging, checkpoints and
resuming (the default), the step log, counting updates, samples and time, the val curve — stays inside the
trainer. A method never reads a trainer's attributes; it uses only what ``Trainer`` and
``StepControl`` below declare.

``lengthbench.engine.trainer.EpochTrainer`` is the implementation the runner builds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager, Mapping, Optional, Protocol, Sequence, runtime_checkable

import torch
from torch import nn
from torch.utils.data import Dataset

from lengthbench.core.budget import StagePlan, TrainingPlan
from lengthbench.core.method import Prediction

__all__ = ["TrainTask", "Trainer", "StepControl", "LossFn", "CustomStep", "ValPredict", "StagePlan", "TrainingPlan"]

LossFn = Callable[[dict, int, int], Mapping[str, torch.Tensor]]
"""``loss(batch, epoch, step) -> {name: scalar tensor}`` with a ``"total"`` entry to minimise."""


@runtime_checkable
class StepControl(Protocol):
    """What a method that steps the optimiser itself (``TrainTask.custom_step``) gets for one batch.

    ``autocast()`` is the trainer's mixed-precision context (a no-op when AMP is off);
    ``backward_and_step(loss, grad_hook)`` runs backward (AMP is bf16 autocast: no loss scaling),
    averages gradients across processes, calls ``grad_hook()`` (after the average, before
    clipping), sets the update's learning rate, clips and steps — once per optimiser update the
    method wants. ``updates_left`` is how many the stage's budget still allows: a step takes
    ``TrainTask.updates_per_batch`` updates, or fewer on the last batch when fewer are left (one
    more is an error).
    """

    stage: str
    step: int
    updates_left: int

    def autocast(self) -> ContextManager[None]: ...

    def backward_and_step(self, loss: torch.Tensor, grad_hook: Optional[Callable[[], None]] = None) -> None: ...


CustomStep = Callable[[dict, int, int, StepControl], Mapping[str, float]]
"""``custom_step(batch, epoch, step, control) -> {name: float}`` (values for the step log)."""

ValPredict = Callable[[dict, int], Prediction]
"""``predict(batch, obs_len) -> Prediction`` of the model a stage trains (for the val curve)."""


@dataclass
class TrainTask:
    """What to optimise in one stage.

    Attributes:
        modules: trainable modules by name (checkpointed and optimised).
        loss: a ``LossFn``; the trainer runs it under autocast and steps once per batch.
        frozen: modules that are used but not trained (moved to the device, kept in eval mode).
        custom_step: instead of ``loss``, a ``CustomStep`` for methods that take several optimiser
            updates per batch (LaKD); it calls ``control.backward_and_step`` for each.
        updates_per_batch: the updates ``custom_step`` takes per batch (1 with ``loss``); must
            match the stage's ``StagePlan``.
        on_epoch_start: optional callback ``(epoch) -> None`` (e.g. a distillation-weight schedule).
        val_predict: the stage's model as a ``ValPredict``, for the val curve (None: the stage has
            none, e.g. TaPD's TBM, which does not forecast).
        val_length: the observation length the val curve is scored at (the model's deployed one).
        order_key: the name that seeds the stage's sample order (None: the stage's own name). A
            stage that trains a model exactly as another method's stage does gives that stage's
            name, so the two see the same batches (IT's full-length model and DTO's teacher train
            as Ori's ``main``: ``baselines.ori.ori_task``).
        lr_scale: the stage's learning-rate schedule (peak and floor) as a multiple of the preset's
            (1: the preset's; e.g. a fine-tuning stage that should not restart at the full rate).
    """

    modules: dict[str, nn.Module]
    loss: Optional[LossFn] = None
    frozen: dict[str, nn.Module] = field(default_factory=dict)
    custom_step: Optional[CustomStep] = None
    updates_per_batch: int = 1
    on_epoch_start: Optional[Callable[[int], None]] = None
    val_predict: Optional[ValPredict] = None
    val_length: Optional[int] = None
    order_key: Optional[str] = None
    lr_scale: float = 1.0

    def __post_init__(self) -> None:
        if (self.loss is None) == (self.custom_step is None):
            raise ValueError("TrainTask: give exactly one of loss and custom_step")
        if self.loss is not None and self.updates_per_batch != 1:
            raise ValueError("TrainTask: a loss takes one update per batch; several need a custom_step")
        if (self.val_predict is None) != (self.val_length is None):
            raise ValueError("TrainTask: give val_predict and val_length together")


@runtime_checkable
class Trainer(Protocol):
    """The trainer as a method sees it.

    ``plan(stages, data)`` fixes every stage's budget (``core.budget.plan_budget`` under the
    preset's protocol, the steps per epoch from ``data``) and returns it; a method with a plan
    calls ``fit`` for exactly its stages. ``fit(task, data, stage, epochs)`` trains ``task`` on
    ``data`` as the stage ``stage`` (a distinct name per stage; a finished stage is loaded when a
    stopped run is rerun, an interrupted one continues where it stopped) for the stage's planned updates;
    the learning-rate schedule (linear warm-up, then cosine decay) spans them. ``epochs`` is for a
    stage without a plan only (a one-stage method that declares none: it is planned as one
    deployed forecaster, with ``epochs`` as its paper epochs; None: ``default_epochs``).

    ``adopt(stage, counts, source)`` counts a planned stage as trained elsewhere: the method has
    loaded the stage's model from another run (``source``, e.g. the Ori record whose model IT's
    full-length stage would train bit for bit) and ``counts`` are that training's updates,
    batches, samples, seconds, val curve and segments (``baselines.ori.ori_training_counts``), kept
    in this run's record with ``adopted_from``.

    ``log(message)`` prints a line for the user; ``log_rows(stage)`` returns the rows of the
    stage's step log (one dict per optimiser step, values as text; ``[]`` when there is none):
    after a resume it holds the steps of the earlier attempt up to its checkpoint and then the
    new ones, so it is the durable training history.
    """

    @property
    def default_epochs(self) -> int:
        """The epochs a stage trains for when ``fit`` is given none (the preset's)."""

    def plan(self, stages: Sequence[StagePlan], data: Dataset) -> TrainingPlan: ...

    def fit(self, task: TrainTask, data: Dataset, stage: str = "main", epochs: Optional[int] = None) -> None: ...

    def adopt(self, stage: str, counts: Mapping[str, Any], source: str) -> None: ...

    def log(self, message: str) -> None: ...

    def log_rows(self, stage: str) -> list[dict[str, Any]]: ...
