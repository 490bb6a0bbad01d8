"""Training budgets: how many optimiser updates each stage of a method takes, under a protocol.

A method declares its stages (``StagePlan``: the stage's name, the model it updates, whether that
model is a *deployed forecaster* — its output is the forecast at evaluation — or an auxiliary one,
the stage's epochs in its paper, and how many optimiser updates it takes per batch);
``plan_budget`` turns them into ``StageBudget``s under one of two protocols (``Preset.budget``):

* ``updates`` — update-matched (the default of the built-in data's presets): every deployed
  forecaster gets the same number of optimiser updates ``U``: ``Preset.updates``, or (0) the
  preset's ``epochs`` × the steps per epoch of a plain one-stage method on the run's training data
  (``⌊⌊N / processes⌋ / batch_size⌋``). A model updated in several stages (TaPD's OAF: pre-training,
  then fine-tuning) splits its U across them in proportion to the stages' ``weight`` (default:
  their paper epochs), by largest remainders, so the parts add up to U exactly. An auxiliary model
  (DTO's teacher, TaPD's TBM) gets its own U, split the same way across its stages. A stage that
  takes M updates per batch (LaKD) counts each as one of its updates: it sees ⌈u / M⌉ batches and
  its last batch takes only the updates left.
* ``paper`` — the papers' schedules: every stage its full epochs (``StagePlan.epochs``, default
  the preset's), each batch its ``updates_per_batch`` updates, so a stage takes
  ``epochs × steps_per_epoch × updates_per_batch`` updates, whatever the other stages take.

Each stage's learning-rate schedule (warm-up, then cosine decay) spans the stage's own updates
(``engine.optim.LRSchedule.for_stage``), under either protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, unique
from typing import Any, Optional, Sequence

from lengthbench.core.errors import UserError

__all__ = ["BudgetProtocol", "StagePlan", "StageBudget", "TrainingPlan", "plan_budget", "split_in_proportion"]


@unique
class BudgetProtocol(str, Enum):
    """``Preset.budget``: ``updates`` (every deployed forecaster U updates) or ``paper`` (each stage its epochs)."""

    UPDATES = "updates"
    PAPER = "paper"

    @classmethod
    def parse(cls, value: "str | BudgetProtocol", what: str = "preset.budget") -> "BudgetProtocol":
        try:
            return cls(value)
        except ValueError:
            raise UserError(f"{what}={value}: choose one of {', '.join(m.value for m in cls)}") from None


@dataclass(frozen=True)
class StagePlan:
    """One stage a method trains, as it declares it.

    Attributes:
        stage: the ``Trainer.fit`` stage name (distinct per stage).
        model: the model the stage updates (``"oaf"``, ``"tbm"``, ``"len10"`` …); the record's key.
        deployed: the model is a deployed forecaster (else an auxiliary model with its own budget).
        epochs: the stage's epochs under the ``paper`` protocol (None: the preset's ``epochs``).
        updates_per_batch: optimiser updates the stage takes per batch (LaKD: its M copies).
        weight: the stage's share of its model's U under ``updates`` (None: its epochs).
    """

    stage: str
    model: str
    deployed: bool = True
    epochs: Optional[int] = None
    updates_per_batch: int = 1
    weight: Optional[float] = None

    def __post_init__(self) -> None:
        if self.epochs is not None and self.epochs < 1:
            raise UserError(f"stage {self.stage}: epochs must be at least 1, got {self.epochs}")
        if self.updates_per_batch < 1:
            raise UserError(f"stage {self.stage}: updates_per_batch must be at least 1, got {self.updates_per_batch}")
        if self.weight is not None and not self.weight > 0:
            raise UserError(f"stage {self.stage}: its share of the updates must be positive, got {self.weight}")


@dataclass(frozen=True)
class StageBudget:
    """The updates one stage takes, and what they mean in batches and epochs.

    Attributes:
        stage, model, deployed, updates_per_batch: as in the ``StagePlan``.
        updates: optimiser updates the stage takes.
        steps_per_epoch: batches in one pass over the training data.
    """

    stage: str
    model: str
    deployed: bool
    updates: int
    updates_per_batch: int
    steps_per_epoch: int

    @property
    def batches(self) -> int:
        """Batches the stage sees: ``⌈updates / updates_per_batch⌉`` (the last may take fewer updates)."""
        return math.ceil(self.updates / self.updates_per_batch)

    @property
    def epochs(self) -> float:
        """Passes over the training data, fractional (``batches / steps_per_epoch``)."""
        return self.batches / self.steps_per_epoch

    @property
    def num_epochs(self) -> int:
        """Epochs the trainer loops over, the last one partial when ``epochs`` is not whole."""
        return math.ceil(self.batches / self.steps_per_epoch)

    def batches_in_epoch(self, epoch: int) -> int:
        """Batches of epoch ``epoch`` (0-based): ``steps_per_epoch``, or what is left in the last one."""
        return max(0, min(self.steps_per_epoch, self.batches - epoch * self.steps_per_epoch))

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "model": self.model, "deployed": self.deployed, "updates": self.updates,
                "updates_per_batch": self.updates_per_batch, "batches": self.batches,
                "epochs": round(self.epochs, 6)}


@dataclass(frozen=True)
class TrainingPlan:
    """Every stage's budget under one protocol.

    Attributes:
        protocol: the budget protocol.
        target_updates: U, the updates of a deployed forecaster under ``updates`` (under ``paper``:
            what a plain one-stage method takes, for reference).
        steps_per_epoch: batches per pass over the training data.
        stages: the stages' budgets, in the order declared.
    """

    protocol: BudgetProtocol
    target_updates: int
    steps_per_epoch: int
    stages: tuple[StageBudget, ...]

    def __getitem__(self, stage: str) -> StageBudget:
        for budget in self.stages:
            if budget.stage == stage:
                return budget
        raise KeyError(f"stage {stage!r} is not in the training plan (stages: "
                       f"{', '.join(b.stage for b in self.stages)})")

    def __contains__(self, stage: object) -> bool:
        return any(budget.stage == stage for budget in self.stages)


def split_in_proportion(total: int, weights: Sequence[float]) -> list[int]:
    """``total`` split in proportion to ``weights`` by largest remainders (ties to the earlier part):
    whole parts that add up to ``total`` exactly. ``split_in_proportion(310, [1, 1]) == [155, 155]``."""
    whole = sum(weights)
    exact = [total * w / whole for w in weights]
    parts = [math.floor(x) for x in exact]
    by_remainder = sorted(range(len(weights)), key=lambda i: (-(exact[i] - parts[i]), i))
    for i in by_remainder[:total - sum(parts)]:
        parts[i] += 1
    return parts


def plan_budget(stages: Sequence[StagePlan], protocol: "BudgetProtocol | str", *, epochs: int, steps_per_epoch: int,
                updates: int = 0) -> TrainingPlan:
    """Each stage's updates under ``protocol`` (see the module docstring).

    Args:
        stages: the method's stages, in training order.
        protocol: ``updates`` or ``paper``.
        epochs: the preset's epochs (a plain method's, and a stage's without its own).
        steps_per_epoch: batches per pass over the training data (per process).
        updates: ``Preset.updates``: U under ``updates`` (0: ``epochs × steps_per_epoch``).
    Raises:
        UserError: duplicate stage names, a U too small to give every stage of a model an update, or
            an explicit ``updates`` under the ``paper`` protocol.
    """
    protocol = BudgetProtocol.parse(protocol)
    names = [s.stage for s in stages]
    if len(set(names)) != len(names):
        raise UserError(f"training plan: stage names repeat ({', '.join(names)}); give each stage its own name")
    if steps_per_epoch < 1:
        raise UserError("training plan: the training data holds less than one batch")
    if protocol is BudgetProtocol.PAPER and updates:
        raise UserError(f"preset.updates={updates} applies to budget=updates only; drop it or set "
                        "preset.budget=updates")
    target = updates or epochs * steps_per_epoch
    if protocol is BudgetProtocol.PAPER:
        planned = {s.stage: (s.epochs or epochs) * steps_per_epoch * s.updates_per_batch for s in stages}
    else:
        planned = {}
        for model in dict.fromkeys(s.model for s in stages):
            mine = [s for s in stages if s.model == model]
            if target < len(mine):
                raise UserError(f"budget=updates: U={target} updates cannot give each of the {len(mine)} stages of "
                                f"model {model} an update; raise preset.updates or preset.epochs")
            shares = split_in_proportion(target, [s.weight or float(s.epochs or epochs) for s in mine])
            if min(shares) < 1:
                empty = mine[shares.index(min(shares))].stage
                raise UserError(f"budget=updates: stage {empty} of model {model} gets no update of U={target}; "
                                "give it a larger share or raise preset.updates")
            planned.update({s.stage: share for s, share in zip(mine, shares, strict=True)})
    budgets = tuple(StageBudget(s.stage, s.model, s.deployed, planned[s.stage], s.updates_per_batch, steps_per_epoch)
                    for s in stages)
    return TrainingPlan(protocol, target, steps_per_epoch, budgets)
