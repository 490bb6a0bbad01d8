"""The seam between methods and the engine: what a method may ask of a trainer.

A method describes *what* to optimise in a stage with a ``TrainTask`` and hands it to
``Trainer.fit`` together with the stage's name and budget (its epochs). Everything else — the
optimiser, the learning-rate schedule, mixed precision, distributed gradient averaging,
checkpoints and ``--resume``, the step log — stays inside the trainer. A method never reads a
trainer's attributes; it uses only what ``Trainer`` and ``StepControl`` below declare.

``lengthbench.engine.trainer.EpochTrainer`` is the implementation the runner builds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager, Mapping, Optional, Protocol, runtime_checkable

import torch
from torch import nn
from torch.utils.data import Dataset

__all__ = ["TrainTask", "Trainer", "StepControl", "LossFn", "CustomStep"]

LossFn = Callable[[dict, int, int], Mapping[str, torch.Tensor]]
"""``loss(batch, epoch, step) -> {name: scalar tensor}`` with a ``"total"`` entry to minimise."""


@runtime_checkable
class StepControl(Protocol):
    """What a method that steps the optimiser itself (``TrainTask.custom_step``) gets for one batch.

    ``autocast()`` is the trainer's mixed-precision context (a no-op when AMP is off);
    ``backward_and_step(loss, grad_hook)`` runs backward (AMP is bf16 autocast: no loss scaling),
    averages gradients across processes, calls ``grad_hook()`` (after the average, before
    clipping), clips and steps — once per optimiser update the method wants.
    """

    stage: str
    step: int

    def autocast(self) -> ContextManager[None]: ...

    def backward_and_step(self, loss: torch.Tensor, grad_hook: Optional[Callable[[], None]] = None) -> None: ...


CustomStep = Callable[[dict, int, int, StepControl], Mapping[str, float]]
"""``custom_step(batch, epoch, step, control) -> {name: float}`` (values for the step log)."""


@dataclass
class TrainTask:
    """What to optimise in one stage.

    Attributes:
        modules: trainable modules by name (checkpointed and optimised).
        loss: a ``LossFn``; the trainer runs it under autocast and steps once per batch.
        frozen: modules that are used but not trained (moved to the device, kept in eval mode).
        custom_step: instead of ``loss``, a ``CustomStep`` for methods that take several optimiser
            updates per batch (LaKD); it calls ``control.backward_and_step`` for each.
        on_epoch_start: optional callback ``(epoch) -> None`` (e.g. a distillation-weight schedule).
    """

    modules: dict[str, nn.Module]
    loss: Optional[LossFn] = None
    frozen: dict[str, nn.Module] = field(default_factory=dict)
    custom_step: Optional[CustomStep] = None
    on_epoch_start: Optional[Callable[[int], None]] = None

    def __post_init__(self) -> None:
        if (self.loss is None) == (self.custom_step is None):
            raise ValueError("TrainTask: give exactly one of loss and custom_step")


@runtime_checkable
class Trainer(Protocol):
    """The trainer as a method sees it.

    ``fit(task, data, stage, epochs)`` trains ``task`` on ``data`` as the stage ``stage`` (a
    distinct name per stage; a finished stage is loaded on ``--resume``, an interrupted one
    continues where it stopped). ``epochs`` is the stage's budget (None: ``default_epochs``); the
    learning-rate schedule (linear warm-up, then cosine decay) spans the stage's epochs, the
    warm-up capped at them, so a stage with its own epoch count still gets a whole schedule.

    ``log(message)`` prints a line for the user; ``log_rows(stage)`` returns the rows of the
    stage's step log (one dict per optimiser step, values as text; ``[]`` when there is none):
    after a resume it holds the steps of the earlier attempt up to its checkpoint and then the
    new ones, so it is the durable training history.
    """

    @property
    def default_epochs(self) -> int:
        """The epochs a stage trains for when ``fit`` is given none (the preset's)."""

    def fit(self, task: TrainTask, data: Dataset, stage: str = "main", epochs: Optional[int] = None) -> None: ...

    def log(self, message: str) -> None: ...

    def log_rows(self, stage: str) -> list[dict[str, Any]]: ...
