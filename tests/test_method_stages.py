"""Which model serves which length, and what a stage leaves untouched — checked on the stages as the
methods run them, not on their loss functions alone.

* IT: the prediction at length L comes from the model trained at L (for an untrained length, from
  the model trained at the nearest trained length, ties to the longer one). A trainer that
  records which lengths each stage's model saw, and then gives each stage's model its own
  distinguishable weights, tells which model was trained at which length.
* TaPD: in a real stage-3 run (``oaf_finetune``, the ``EpochTrainer`` optimising on fake samples)
  the TBM's state — parameters and buffers — is bitwise unchanged while the OAF does change.
"""

from __future__ import annotations

from typing import Optional

import pytest
import torch
from fake_samples import FakeSamples
from fake_trainer import QuietTrainer
from helpers_batch import random_batch
from torch import nn

from lengthbench.core.method import MethodContext, backbone_prediction
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import TruncationProtocol, truncate_batch
from lengthbench.core.registry import METHODS
from lengthbench.data.sample import collate
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import EpochTrainer
from lengthbench.engine.trainer_protocol import TrainTask

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
SHAPE = dict(agents=4, lanes=6, t_obs=TINY.t_obs, t_fut=TINY.t_fut)


@pytest.fixture(autouse=True)
def tiny_sizes(tiny_backbones):
    """Every test here builds the ``tiny`` backbones on one thread (``conftest.tiny_backbones``)."""


def _nearest(length: int, trained: tuple[int, ...]) -> int:
    """The trained length closest to ``length``, ties to the longer one (written out independently)."""
    best = None
    for candidate in sorted(trained, reverse=True):  # longer first: a tie keeps the longer
        if best is None or abs(candidate - length) < abs(best - length):
            best = candidate
    return best


class LengthRecorder(QuietTrainer):
    """A ``Trainer`` that, per stage, runs the loss once with a hook recording the ``obs_len`` each
    trainable module is called with, then "trains" it: every trainable module gets weights of its
    own (a seeded perturbation per stage), so models of different stages are told apart."""

    def __init__(self, batch: dict) -> None:
        self.batch = batch
        self.seen: dict[int, set[int]] = {}  # id(module) -> the lengths its forward saw in training
        self.modules: dict[int, nn.Module] = {}
        self.stages = 0

    def fit(self, task: TrainTask, data, stage: str = "main", epochs: Optional[int] = None) -> None:
        handles = []
        for module in task.modules.values():
            self.modules[id(module)] = module
            seen = self.seen.setdefault(id(module), set())

            def hook(mod, args, kwargs, seen=seen):
                obs_len = args[1] if len(args) > 1 else kwargs["obs_len"]
                values = obs_len.reshape(-1).tolist() if isinstance(obs_len, torch.Tensor) else [obs_len]
                seen.update(int(v) for v in values)

            handles.append(module.register_forward_pre_hook(hook, with_kwargs=True))
        try:
            task.loss(self.batch, 0, 0)["total"].backward()
        finally:
            for handle in handles:
                handle.remove()
        self.stages += 1
        generator = torch.Generator().manual_seed(1000 + self.stages)
        with torch.no_grad():
            for module in task.modules.values():
                for param in module.parameters():
                    param.grad = None
                    param.add_(0.2 * torch.randn(param.shape, generator=generator, dtype=param.dtype))


@pytest.mark.parametrize("train_lengths", [(2, 4, 6, 8), (2, 6)], ids=["all", "2,6"])
@pytest.mark.parametrize("backbone", ["demo", "hivt"])
def test_it_predicts_at_each_length_with_the_model_trained_at_it(backbone: str, train_lengths) -> None:
    torch.manual_seed(0)
    context = MethodContext(protocol=TINY, dataset="sim-av2", backbone=backbone, backbone_size="tiny",
                            train_lengths=train_lengths)
    method = METHODS.get("it")(context)
    data = FakeSamples(4, seed=1, **SHAPE)
    trainer = LengthRecorder(collate([data[i] for i in range(len(data))]))
    method.fit(TrainData(train=data, val=None), trainer)

    trained_at: dict[int, nn.Module] = {}
    for key, lengths in trainer.seen.items():
        assert len(lengths) == 1, f"one IT model was trained at several lengths: {sorted(lengths)}"
        (length,) = lengths
        assert length not in trained_at, f"two IT models were trained at length {length}"
        trained_at[length] = trainer.modules[key]
    assert sorted(trained_at) == sorted(train_lengths)
    models = {id(m): m for m in method.modules().values()}
    assert set(models) == {id(m) for m in trained_at.values()}, "the saved models are not the trained ones"

    method.train_mode(False)
    batch = random_batch(batch_size=2, agents=4, lanes=3, points=6, t_hist=TINY.t_obs, t_fut=TINY.t_fut, seed=3)
    serving = method.record_notes()["serving_model_by_length"]
    with torch.no_grad():
        for length in range(1, TINY.t_obs + 1):
            truncated = truncate_batch(batch, length, TINY)
            served = method.predict(truncated, length).traj
            expected = _nearest(length, tuple(train_lengths))
            assert serving[str(length)] == expected, f"the record names the wrong model for length {length}"
            for trained, model in trained_at.items():
                own = backbone_prediction(model, truncated, length).traj
                if trained == expected:
                    assert torch.equal(served, own), f"length {length}: not the model trained at {expected}"
                else:  # the models are distinguishable, so equality above identifies the model
                    assert not torch.allclose(served, own), f"length {length}: models {trained} and {expected} agree"
            module = method.inference_module(length).eval()
            assert torch.equal(module(truncated), served)
            inference_params = {id(p) for p in module.parameters()}
            assert inference_params == {id(p) for p in trained_at[expected].parameters()}


class StageSnapshots:
    """The ``Trainer`` protocol around a real ``EpochTrainer``; snapshots every module's state before
    and after each stage."""

    def __init__(self, trainer: EpochTrainer, modules: dict[str, nn.Module]) -> None:
        self._trainer, self._modules = trainer, modules
        self.before: dict[str, dict[str, dict]] = {}
        self.after: dict[str, dict[str, dict]] = {}
        self.tasks: dict[str, TrainTask] = {}

    @property
    def default_epochs(self) -> int:
        return self._trainer.default_epochs

    def _state(self) -> dict[str, dict]:
        return {name: {k: v.detach().clone() for k, v in m.state_dict().items()} for name, m in self._modules.items()}

    def plan(self, stages, data):
        return self._trainer.plan(stages, data)

    def fit(self, task, data, stage="main", epochs=None) -> None:
        self.tasks[stage] = task
        self.before[stage] = self._state()
        self._trainer.fit(task, data, stage=stage, epochs=epochs)
        self.after[stage] = self._state()

    def log(self, message: str) -> None:
        self._trainer.log(message)

    def log_rows(self, stage: str) -> list:
        return self._trainer.log_rows(stage)


def _changed_keys(a: dict, b: dict) -> list[str]:
    return sorted(k for k in a if not torch.equal(a[k], b[k]))


@pytest.mark.parametrize("backbone", ["demo", "hivt"])
def test_tapd_stage3_trains_the_oaf_and_leaves_the_tbm_bitwise_unchanged(backbone: str, tmp_path) -> None:
    torch.manual_seed(0)
    method = METHODS.get("tapd")(MethodContext(protocol=TINY, dataset="sim-av2", backbone=backbone,
                                               backbone_size="tiny"))
    preset = PRESETS["smoke"].with_overrides({"batch_size": "4", "eval_batch_size": "4", "epochs": "2"})
    trainer = EpochTrainer(preset, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2",
                           identity={"method": "tapd", "backbone": backbone}, log=lambda s: None)
    probe = StageSnapshots(trainer, {"oaf": method.oaf, "tbm": method.tbm})
    method.fit(TrainData(train=FakeSamples(8, seed=1, **SHAPE), val=None), probe)
    assert list(probe.tasks) == ["oaf_pretrain", "tbm", "oaf_finetune"]
    # U = 2 epochs × 2 steps = 4 OAF updates, half of them fine-tuning: stage 3 really optimised
    assert len(trainer.log_rows("oaf_finetune")) == 2 and len(trainer.log_rows("tbm")) == 4

    before, after = probe.before["oaf_finetune"], probe.after["oaf_finetune"]
    assert _changed_keys(before["oaf"], after["oaf"]), "stage 3 did not train the OAF"
    assert not _changed_keys(before["tbm"], after["tbm"]), (
        f"stage 3 changed the TBM: {_changed_keys(before['tbm'], after['tbm'])[:6]}")
    # the snapshots do see training: stage 2 changes the TBM (and not the OAF)
    assert _changed_keys(probe.before["tbm"]["tbm"], probe.after["tbm"]["tbm"])
    assert not _changed_keys(probe.before["tbm"]["oaf"], probe.after["tbm"]["oaf"])
    # what stage 3 leaves is what predicts: the saved TBM is the stage-2 TBM
    final = method.state_dict()["tbm"]
    assert not _changed_keys(probe.after["tbm"]["tbm"], {k: v for k, v in final.items()})
