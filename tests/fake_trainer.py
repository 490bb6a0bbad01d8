"""A base for test trainers that implement ``engine.trainer_protocol.Trainer`` by hand."""

from __future__ import annotations


class QuietTrainer:
    """The protocol's trivial parts: one epoch per stage by default, no log, no step rows.
    Subclasses implement ``fit(task, data, stage, epochs)``."""

    @property
    def default_epochs(self) -> int:
        return 1

    def log(self, message: str) -> None:
        pass

    def log_rows(self, stage: str) -> list:
        return []
