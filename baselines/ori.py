"""Ori: the backbone trained on the full standard history only, evaluated at every length.

This is the reference every length-adaptive method is compared against: the "observation
length shift" is Ori's error growth when the history it sees is shorter than the one it was
trained on (TaPD paper, Sec. 1; specs/baselines.md §0). Shorter inputs at evaluation are made
by truncating the oldest steps (``protocol.truncate``), exactly as for every other method.

Budget: one stage (``main``) updating the one deployed forecaster (``backbone``): U updates under
``budget=updates`` (quick: 310), the preset's epochs under ``budget=paper`` (quick: 5 × 62 = 310);
Ori is the "plain method" whose epochs × steps per epoch define U. Val curve at ``t_obs``.
"""

from __future__ import annotations

from lengthbench.core.budget import StagePlan
from lengthbench.core.method import Method, Prediction, backbone_prediction, build_backbone, truncated_loss
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask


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
        return (StagePlan("main", model="backbone"),)

    def fit(self, data, trainer: Trainer) -> None:
        full = self.protocol.t_obs
        trainer.plan(self.training_stages(), data.train)
        task = TrainTask(modules=self.modules(),
                         loss=lambda batch, epoch, step: truncated_loss(self.backbone, batch, full, self.protocol),
                         val_predict=self.predict, val_length=full)
        trainer.fit(task, data.train, stage="main")

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.backbone, batch, obs_len)

    def record_notes(self):
        return {"trained_lengths": [self.protocol.t_obs]}
