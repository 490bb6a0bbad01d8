"""IT (isolated training): one backbone per training length, each evaluated at its own length.

Each model is trained only on histories truncated to its length (the TaPD paper's "IT" row).
For a length that was not trained, the model of the nearest trained length serves (ties go to
the longer one); the run record lists which model served each evaluated length.

The full-length model is Ori's. The paper's IT row equals Ori's at 50 steps (0.658 / 1.278 on
Argoverse 2): a model trained on full histories only *is* Ori. When the runs folder holds a
complete Ori record of the same config and seed whose training is the one this stage plans, the
model is taken from it (its training counts kept in this record, ``adopted_from``): one Ori run
less per seed. Otherwise it is built first after the run's seeding (Ori's initialisation) and
trained as Ori (``baselines.ori.fit_as_ori``: Ori's loss and batches), which gives what Ori's run
would with the same code (bit for bit on one CPU process, tested). The other lengths' models are
built after it and trained on their own batch orders.

Budget: one stage per training length (``len<L>``), each updating its own deployed forecaster
(``len<L>``): every one gets the full U under ``budget=updates`` (quick: 310 each, 5 × 310 in all)
and the preset's epochs under ``budget=paper`` (the same 310 at quick). Each model's val curve is
scored at its own length.
"""

from __future__ import annotations

from torch import nn

from baselines.ori import fit_as_ori
from lengthbench.core.budget import StagePlan
from lengthbench.core.method import Method, Prediction, backbone_prediction, build_backbone, truncated_loss
from lengthbench.core.registry import register_method
from lengthbench.engine.trainer_protocol import Trainer, TrainTask


@register_method("it")
class IsolatedTraining(Method):
    name = "it"
    label = "IT"
    order = 20
    recipe_version = 1  # the full-length model built first and trained as Ori (module docstring)

    def __init__(self, context) -> None:
        super().__init__(context)
        full = self.protocol.t_obs
        # the full-length model first: it gets Ori's initialisation (module docstring)
        built = {length: build_backbone(context) for length in sorted(context.train_lengths, key=lambda n: n != full)}
        self.backbones = nn.ModuleDict({str(length): built[length] for length in context.train_lengths})
        self.full_length_source = "not trained yet"

    def modules(self):
        return {f"len{length}": model for length, model in self.backbones.items()}

    def serving_length(self, obs_len: int) -> int:
        return self.protocol.nearest_length(obs_len, self.context.train_lengths)

    def training_stages(self) -> tuple[StagePlan, ...]:
        """One deployed forecaster per training length, each its own stage."""
        return tuple(StagePlan(f"len{length}", model=f"len{length}") for length in self.context.train_lengths)

    def fit(self, data, trainer: Trainer) -> None:
        plan = trainer.plan(self.training_stages(), data.train)
        for length in self.context.train_lengths:
            model = self.backbones[str(length)]
            if length == self.protocol.t_obs:
                self.full_length_source = fit_as_ori(f"len{length}", model, data, trainer, self.context, plan,
                                                     "auto", role=f"IT's {length}-step model")
                continue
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
        notes = {"trained_lengths": list(self.context.train_lengths),
                 "serving_model_by_length": {str(n): self.serving_length(n) for n in lengths}}
        if self.protocol.t_obs in self.context.train_lengths:
            notes["full_length_model"] = self.full_length_source
        return notes
