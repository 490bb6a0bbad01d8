"""IT (isolated training): one backbone per training length, each evaluated at its own length.

Each model is trained only on histories truncated to its length (the TaPD paper's "IT" row).
For a length that was not trained, the model of the nearest trained length serves (ties go to
the longer one); the run record lists which model served each evaluated length.

Budget: one stage per training length (``len<L>``), each updating its own deployed forecaster
(``len<L>``): every one gets the full U under ``budget=updates`` (quick: 310 each, 5 × 310 in all)
and the preset's epochs under ``budget=paper`` (the same 310 at quick). Each model's val curve is
scored at its own length.
"""

from __future__ import annotations

from torch import nn

from lengthbench.core.budget import StagePlan
from lengthbench.core.method import Method, Prediction, backbone_prediction, build_backbone, truncated_loss
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask


@register_method("it")
class IsolatedTraining(Method):
    name = "it"
    label = "IT"
    order = 20

    def __init__(self, context) -> None:
        super().__init__(context)
        self.backbones = nn.ModuleDict({str(length): build_backbone(context) for length in context.train_lengths})

    def modules(self):
        return {f"len{length}": model for length, model in self.backbones.items()}

    def serving_length(self, obs_len: int) -> int:
        return self.protocol.nearest_length(obs_len, self.context.train_lengths)

    def training_stages(self) -> tuple[StagePlan, ...]:
        """One deployed forecaster per training length, each its own stage."""
        return tuple(StagePlan(f"len{length}", model=f"len{length}") for length in self.context.train_lengths)

    def fit(self, data, trainer: Trainer) -> None:
        trainer.plan(self.training_stages(), data.train)
        for length in self.context.train_lengths:
            model = self.backbones[str(length)]
            task = TrainTask(modules={f"len{length}": model},
                             loss=lambda batch, epoch, step, m=model, n=length: truncated_loss(m, batch, n,
                                                                                                self.protocol),
                             val_predict=lambda batch, obs_len, m=model: backbone_prediction(m, batch, obs_len),
                             val_length=length)
            trainer.fit(task, data.train, stage=f"len{length}")

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.backbones[str(self.serving_length(obs_len))], batch, obs_len)

    def inference_module(self, obs_len: int) -> nn.Module:
        model = self.backbones[str(self.serving_length(obs_len))]
        method = self

        class _Inference(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.model = model

            def forward(self, batch):
                return method.predict(batch, obs_len).traj

        return _Inference()

    def record_notes(self):
        lengths = range(1, self.protocol.t_obs + 1)
        return {"trained_lengths": list(self.context.train_lengths),
                "serving_model_by_length": {str(n): self.serving_length(n) for n in lengths}}
