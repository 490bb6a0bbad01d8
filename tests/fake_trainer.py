"""A base for test trainers that implement ``engine.trainer_protocol.Trainer`` by hand."""

from __future__ import annotations

from lengthbench.core.budget import TrainingPlan, plan_budget


class QuietTrainer:
    """The protocol's trivial parts: one epoch per stage by default, a plan of one batch per epoch
    (paper schedules), no log, no step rows. Subclasses implement ``fit(task, data, stage, epochs)``."""

    def plan(self, stages, data) -> TrainingPlan:
        return plan_budget(stages, "paper", epochs=self.default_epochs, steps_per_epoch=1)

    @property
    def default_epochs(self) -> int:
        return 1

    def log(self, message: str) -> None:
        pass

    def log_rows(self, stage: str) -> list:
        return []

    def adopt(self, stage: str, counts, source: str) -> None:
        self.adopted = {**getattr(self, "adopted", {}), stage: source}
