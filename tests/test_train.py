"""The trainer on a toy task: determinism, exact resume, NaN stop, weight-decay grouping, schedule,
a stage's budget (epochs under the paper protocol, U updates under the update-matched one), and the
seam methods use (the ``Trainer`` protocol, ``StepControl``)."""

from __future__ import annotations

import functools

import pytest
import torch
from fake_samples import FakeSamples
from torch import nn

from lengthbench.core.presets import PRESETS
from lengthbench.engine.checkpoint import load_checkpoint
from lengthbench.engine.optim import LRSchedule, param_groups, warmup_cosine_lr
from lengthbench.engine.trainer import EpochTrainer, TrainingDivergedError
from lengthbench.engine.trainer_protocol import StepControl, Trainer, TrainTask

PRESET = PRESETS["smoke"].with_overrides({"epochs": "3", "batch_size": "4", "warmup_epochs": "1"})
PAPER = PRESET.with_overrides({"budget": "paper"})


class Toy(nn.Module):
    """Predicts the focal future endpoint from the last two history steps (with dropout, so RNG matters)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Dropout(0.3), nn.ReLU(), nn.Linear(16, 2))
        self.norm = nn.LayerNorm(4)

    def loss(self, batch, epoch, step):
        hist = batch["agent_hist_pos"][:, 0, -2:].reshape(-1, 4)
        target = batch["agent_fut_pos"][:, 0, -1]
        return {"total": nn.functional.smooth_l1_loss(self.net(self.norm(hist)), target)}


class _Killed(Exception):
    pass


def _trainer(tmp_path, resume=False, preset=PRESET) -> EpochTrainer:
    return EpochTrainer(preset, tmp_path, torch.device("cpu"), seed=5, resume=resume, protocol_name="av2",
                        identity={"method": "toy"}, log=lambda s: None)


def _train(tmp_path, resume=False, epochs=None, data=None, killed_at_epoch=None, preset=PRESET):
    torch.manual_seed(123)  # identical initial weights for every call

    def on_epoch_start(epoch: int) -> None:
        if epoch == killed_at_epoch:
            raise _Killed

    model = Toy()
    task = TrainTask(modules={"toy": model}, loss=model.loss, on_epoch_start=on_epoch_start)
    _trainer(tmp_path, resume, preset).fit(task, data or FakeSamples(24), stage="main", epochs=epochs)
    return model


def _weights(model):
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def test_same_seed_same_weights(tmp_path) -> None:
    first = _train(tmp_path / "a")
    second = _train(tmp_path / "b")
    assert torch.equal(_weights(first), _weights(second))


def test_loader_processes_give_the_same_training(tmp_path, monkeypatch) -> None:
    """Batches collated by 2 loader processes (the CUDA default) train exactly like in-process ones."""
    reference = _train(tmp_path / "a")
    monkeypatch.setenv("LENGTHBENCH_LOADER_WORKERS", "2")
    assert torch.equal(_weights(_train(tmp_path / "b")), _weights(reference))


def test_loader_options_follow_the_device(monkeypatch) -> None:
    from lengthbench.data.sample import loader_options

    assert loader_options("cpu") == {"num_workers": 0, "pin_memory": False}
    assert loader_options("cuda") == {"num_workers": 2, "pin_memory": True}
    monkeypatch.setenv("LENGTHBENCH_LOADER_WORKERS", "x")
    with pytest.raises(ValueError, match="LENGTHBENCH_LOADER_WORKERS='x'"):
        loader_options("cpu")


def test_killed_run_resumes_to_identical_weights(tmp_path) -> None:
    uninterrupted = _train(tmp_path / "full")
    with pytest.raises(_Killed):  # killed as epoch 2 of 3 begins
        _train(tmp_path / "killed", killed_at_epoch=1)
    assert not (tmp_path / "killed" / "checkpoints" / "main" / "final.pt").exists()
    state = load_checkpoint(tmp_path / "killed" / "checkpoints" / "main" / "latest.pt")
    assert state["epoch"] == 1
    log = tmp_path / "killed" / "logs" / "main.csv"
    log.write_text(log.read_text() + "1,7,0.001,9.9\n")  # a step logged after the last checkpoint
    resumed = _train(tmp_path / "killed", resume=True)
    assert torch.equal(_weights(uninterrupted), _weights(resumed))
    steps = [int(line.split(",")[1]) for line in log.read_text().splitlines()[1:]]
    assert steps == list(range(1, 19)), "the log holds every step once, in order"


def test_finished_stage_is_loaded_not_retrained(tmp_path) -> None:
    trained = _train(tmp_path)
    logs = (tmp_path / "logs" / "main.csv").read_text()
    again = _train(tmp_path, resume=True)
    assert torch.equal(_weights(trained), _weights(again))
    assert (tmp_path / "logs" / "main.csv").read_text() == logs


def test_nan_loss_stops_with_step_and_keeps_checkpoint(tmp_path) -> None:
    model = Toy()
    calls = {"n": 0}

    def loss(batch, epoch, step):
        calls["n"] += 1
        value = model.loss(batch, epoch, step)["total"]
        return {"total": value * float("nan") if calls["n"] > 7 else value}

    trainer = EpochTrainer(PRESET, tmp_path, torch.device("cpu"), seed=0, log=lambda s: None)
    with pytest.raises(TrainingDivergedError, match="at step 7"):
        trainer.fit(TrainTask(modules={"toy": model}, loss=loss), FakeSamples(24), stage="main")
    assert (tmp_path / "checkpoints" / "main" / "latest.pt").exists()
    assert not (tmp_path / "checkpoints" / "main" / "final.pt").exists()


def test_checkpoint_of_another_run_is_refused(tmp_path) -> None:
    with pytest.raises(_Killed):
        _train(tmp_path, killed_at_epoch=1)
    other = EpochTrainer(PRESET, tmp_path, torch.device("cpu"), resume=True, protocol_name="av2",
                    identity={"method": "other"}, log=lambda s: None)
    model = Toy()
    with pytest.raises(ValueError, match="belongs to"):
        other.fit(TrainTask(modules={"toy": model}, loss=model.loss), FakeSamples(24))


def test_corrupt_checkpoint_is_a_clear_error(tmp_path) -> None:
    path = tmp_path / "bad.pt"
    path.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="not a readable lengthbench checkpoint"):
        load_checkpoint(path)


def test_weight_decay_grouping_follows_demo() -> None:
    model = Toy()
    extra = nn.Parameter(torch.zeros(3))
    model.register_parameter("raw", extra)
    decay, no_decay = param_groups({"m": model}, 0.01)
    decay_ids = {id(p) for p in decay["params"]}
    assert decay_ids == {id(model.net[0].weight), id(model.net[3].weight)}
    assert id(extra) in {id(p) for p in no_decay["params"]} and id(model.norm.weight) not in decay_ids


def test_warmup_cosine_schedule() -> None:
    preset = PRESETS["paper"]
    assert warmup_cosine_lr(5.0, preset) == pytest.approx(preset.lr * 5.001 / 10)
    assert warmup_cosine_lr(10.0, preset) == pytest.approx(preset.lr)
    assert warmup_cosine_lr(60.0, preset) == pytest.approx(preset.min_lr)
    assert warmup_cosine_lr(35.0, preset) == pytest.approx((preset.lr + preset.min_lr) / 2)


def test_step_log_is_csv_and_tensorboard_when_installed(tmp_path) -> None:
    _train(tmp_path)
    rows = (tmp_path / "logs" / "main.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["epoch", "step", "lr"] and len(rows) == 1 + 3 * (24 // 4)
    pytest.importorskip("tensorboard", reason="TensorBoard logging is optional (pip install tensorboard)")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "tensorboard" / "main"))
    events.Reload()
    assert {"lr", "total"} <= set(events.Tags()["scalars"])
    assert [e.step for e in events.Scalars("total")] == list(range(1, 19))


def _logged_lrs(tmp_path) -> list[float]:
    return [float(row["lr"]) for row in _trainer(tmp_path).log_rows("main")]


@pytest.mark.parametrize("epochs", [2, 3, 5], ids=["shorter", "preset", "longer"])
def test_a_stage_schedule_spans_its_own_updates(tmp_path, epochs) -> None:
    """Under budget=paper a stage of its own epochs takes epochs × steps updates; its warm-up is the
    preset's fraction of them (1 of 3 epochs) and its cosine decays to min_lr at its last update."""
    _train(tmp_path, epochs=epochs, preset=PAPER)
    lrs = _logged_lrs(tmp_path)
    steps = 24 // 4
    updates = epochs * steps
    assert len(lrs) == updates
    schedule = LRSchedule.for_stage(PAPER, updates)
    assert schedule.warmup_updates == round(updates / 3) and schedule.updates == updates
    assert lrs == pytest.approx([schedule.at(u) for u in range(updates)])
    assert lrs[schedule.warmup_updates - 1] == pytest.approx(PAPER.lr), "the warm-up ends at the peak rate"
    assert max(lrs) == pytest.approx(PAPER.lr) and schedule.at(updates) == pytest.approx(PAPER.min_lr)
    if epochs == PAPER.epochs:  # after the warm-up: the preset's own (per-epoch) cosine, sampled per update
        assert lrs[steps:] == pytest.approx([warmup_cosine_lr(u / steps, PAPER) for u in range(steps, updates)])


@pytest.mark.parametrize("epochs", [2, 5], ids=["shorter", "longer"])
def test_an_update_budget_gives_a_stage_u_updates_whatever_its_epochs(tmp_path, epochs) -> None:
    """Under budget=updates an unplanned stage is one deployed forecaster: U = epochs × steps of the preset."""
    _train(tmp_path, epochs=epochs)
    assert len(_logged_lrs(tmp_path)) == PRESET.epochs * (24 // 4)


def test_the_trainer_is_what_methods_see(tmp_path) -> None:
    trainer = _trainer(tmp_path)
    assert isinstance(trainer, Trainer) and trainer.default_epochs == PRESET.epochs
    assert trainer.log_rows("main") == []
    _train(tmp_path, epochs=1, preset=PAPER)
    rows = trainer.log_rows("main")
    assert [int(r["step"]) for r in rows] == list(range(1, 7)) and {"epoch", "lr", "updates", "total"} <= set(rows[0])


def test_a_custom_step_steps_through_the_control(tmp_path) -> None:
    """``custom_step`` gets a ``StepControl``: autocast, then one update per ``backward_and_step``."""
    torch.manual_seed(0)
    model = Toy()
    seen = []

    def two_updates(batch, epoch, step, control):
        assert isinstance(control, StepControl) and control.stage == "main" and control.step == step
        before = [p.detach().clone() for p in model.parameters()]
        for _ in range(2):
            with control.autocast():
                loss = model.loss(batch, epoch, step)["total"]
            hooked: list[bool] = []
            control.backward_and_step(loss, grad_hook=functools.partial(hooked.append, True))
            assert hooked == [True]
        seen.append(step)
        assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
        return {"total": float(loss.detach())}

    task = TrainTask(modules={"toy": model}, custom_step=two_updates, updates_per_batch=2)
    _trainer(tmp_path, preset=PAPER).fit(task, FakeSamples(24), epochs=1)
    assert seen == list(range(6))


def test_a_task_has_one_way_to_step() -> None:
    model = Toy()
    with pytest.raises(ValueError, match="exactly one"):
        TrainTask(modules={"toy": model})
    with pytest.raises(ValueError, match="exactly one"):
        TrainTask(modules={"toy": model}, loss=model.loss, custom_step=lambda *a: {})
