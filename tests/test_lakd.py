"""LaKD: the virtual-gate importance is the gate gradient, the soft mask scales exactly the rows of
important units by (1 − Î·ξ) and nothing else, ξ = 0 when L_reg ≥ 0, ξ gates on the pure regression
NLL (so it switches on once that NLL is negative), M optimiser steps per batch with the mask built
from earlier copies only, ξ per epoch and caveats in the record notes (kept across a resume), and a
CLI smoke run."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import math

import pytest
import torch
from fake_samples import FakeSamples
from helpers_batch import random_batch
from torch import nn

import baselines.lakd as lakd_module
from baselines.lakd import (
    LaKD,
    LengthPool,
    SoftMask,
    VirtualGates,
    dataset_gamma,
    focal_min_error,
    latent_kl,
    normalise_importance,
    regression_key,
    soft_mask_xi,
)
from lengthbench.backbones.demo import CONFIGS
from lengthbench.core.budget import plan_budget
from lengthbench.core.errors import UserError
from lengthbench.core.method import MethodContext, truncated_loss
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import AV2, TruncationProtocol
from lengthbench.core.registry import DATASETS
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import EpochTrainer
from tests.tiny_models import TINY_DEMO

TINY_PROTOCOL = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
TINY = TINY_DEMO
# The smoke preset, shrunk further so that the CLI smoke test stays within seconds.
SMOKE_SMALLER = ["--set", "preset.train_size=8", "--set", "preset.batch_size=4", "--set", "preset.val_size=4",
                 "--set", "preset.eval_batch_size=4"]
PRESET = PRESETS["smoke"].with_overrides({"batch_size": "4"})
# The paper's schedule (each epoch whole, M updates per batch): the per-epoch tests below need whole epochs.
PAPER = PRESET.with_overrides({"budget": "paper"})


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def context(monkeypatch) -> MethodContext:
    monkeypatch.setitem(CONFIGS, "tiny", TINY)
    return MethodContext(protocol=TINY_PROTOCOL, dataset="sim-av2", backbone_size="tiny")


def tiny_batch(seed: int = 0) -> dict:
    return random_batch(batch_size=4, agents=5, lanes=6, points=10, t_hist=8, t_fut=6, seed=seed)


@pytest.mark.parametrize("l_reg, gamma, xi", [(0.3, -1.35, 0.0), (0.0, -1.35, 0.0), (-0.5, -1.35, 0.675),
                                             (-2.0, -1.35, 1.0), (-0.5, -1.0, 0.5), (-0.5, 2.0, 0.0)],
                         ids=["positive", "zero", "negative", "saturated", "av1-gamma", "positive-gamma"])
def test_xi(l_reg, gamma, xi) -> None:
    assert soft_mask_xi(l_reg, gamma) == pytest.approx(xi)


def test_gamma_per_dataset() -> None:
    assert dataset_gamma("auto", "av2") == -1.35 and dataset_gamma("auto", "av1") == -1.0
    assert dataset_gamma("-0.65", "av2") == -0.65
    with pytest.raises(UserError):
        dataset_gamma("steep", "av2")


def test_regression_key_is_the_backbones_pure_nll(context) -> None:
    assert LaKD(context).reg_key == "final_nll"
    assert regression_key("auto", "demo") == "final_nll" and regression_key("auto", "hivt") == "final_laplace"
    assert regression_key("mode_laplace", "demo") == "mode_laplace"
    with pytest.raises(UserError, match="reg_key"):
        regression_key("auto", "unknown-backbone")


def _confident_output(output, target: torch.Tensor, scale: float):
    """The decoder output with every mode on the target and Laplace scale ``scale`` (graph kept)."""
    traj = output.traj * 0.0 + target[:, None]
    mode_traj = output.mode_traj * 0.0 + target[:, None]
    return dataclasses.replace(output, traj=traj, mode_traj=mode_traj, scale=output.scale * 0.0 + scale,
                               mode_scale=output.mode_scale * 0.0 + scale,
                               logits=output.logits * 0.0, mode_logits=output.mode_logits * 0.0)


def test_xi_gates_on_the_regression_nll_not_on_demos_laplace_term(context) -> None:
    """Best mode exact, scale 0.25: the regression NLL is ln 0.5 < 0, so ξ = min(1.35·0.69, 1) > 0;
    DeMo's final_laplace adds 0.5 × the soft cross-entropy (0.5·ln 6) and stays positive (ξ would be 0)."""
    method = LaKD(context)
    method.backbone.eval()
    batch = tiny_batch()
    target = batch["agent_fut_pos"][:, 0]
    with torch.no_grad():
        output = _confident_output(method.backbone(batch, 8), target, 0.25)
        terms = method.backbone.loss(batch, output)
    l_reg = float(terms[method.reg_key])
    assert l_reg == pytest.approx(math.log(0.5), abs=1e-5)
    assert soft_mask_xi(l_reg, method.gamma) == pytest.approx(min(-1.35 * math.log(0.5), 1.0), abs=1e-5)
    assert float(terms["final_laplace"]) > 0 and soft_mask_xi(float(terms["final_laplace"]), method.gamma) == 0.0


def test_xi_switches_on_in_train_step_once_the_nll_is_negative(context, monkeypatch) -> None:
    method = LaKD(context)
    method.gates = VirtualGates(method.backbone)
    method.mask = SoftMask(method.gates)
    decode = method.backbone.decode
    batch = tiny_batch()
    monkeypatch.setattr(method.backbone, "decode", lambda encoding, **kw: _confident_output(
        decode(encoding, **kw), batch["agent_fut_pos"][:, 0], 0.25))
    trainer = RecordingControl(method)
    values = method.train_step(batch, 0, 0, trainer)
    expected = min(-1.35 * math.log(0.5), 1.0)
    assert values["final_nll"] == pytest.approx(math.log(0.5), abs=1e-5)
    assert values["xi"] == pytest.approx(expected, abs=1e-5)
    second = trainer.calls[1]  # copy 2: scaled by 1 − ξ·Î from copy 1's importance
    name, importance = next(iter(second["accumulated"].items()))
    key = _param_name(method, method.gates.units[name][0])
    assert torch.allclose(second["after"][key], second["before"][key] * (1 - expected * importance)[:, None])


def test_copy_total_is_the_backbones_total_plus_kl(context) -> None:
    """Keys outside the backbone's total (``final_nll``) are not trained on; α = 1 keeps the total."""
    torch.manual_seed(0)
    method = LaKD(context)
    method.backbone.eval()
    batch = tiny_batch()
    with torch.no_grad():
        terms, error, focal = method.copy_losses(batch, 4, None, record=False)
        own = truncated_loss(method.backbone, batch, 4, TINY_PROTOCOL)
        torch.testing.assert_close(terms["total"], own["total"])
        worse, _, _ = method.copy_losses(batch, 2, (error - 1.0, focal + 1.0), record=False)
        own = truncated_loss(method.backbone, batch, 2, TINY_PROTOCOL)
        assert float(worse["kl"]) > 0
        torch.testing.assert_close(worse["total"], own["total"] + worse["kl"])


def test_gate_importance_is_the_mean_absolute_per_sample_gate_gradient() -> None:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.GELU(), nn.Linear(4, 2))
    x = torch.randn(5, 7, 3)
    gates = VirtualGates(model)
    with gates.recording():
        out = model(x)
    (out.pow(2).sum() + out.sum()).backward()
    virtual = gates.take()

    g1 = torch.ones(5, 1, 4, requires_grad=True)
    g2 = torch.ones(5, 1, 2, requires_grad=True)
    out = model[2](model[1](model[0](x) * g1)) * g2
    (out.pow(2).sum() + out.sum()).backward()
    assert torch.allclose(virtual["0"], g1.grad.abs().mean(0).squeeze(0), atol=1e-6)
    assert torch.allclose(virtual["2"], g2.grad.abs().mean(0).squeeze(0), atol=1e-6)
    normalised = normalise_importance(virtual["0"])
    assert bool(((normalised > 0) & (normalised < 1)).all())


def test_soft_mask_scales_exactly_the_rows_of_important_units(context) -> None:
    method = LaKD(context)
    method.gates = gates = VirtualGates(method.backbone)
    terms, _, _ = method.copy_losses(tiny_batch(), 4, None, record=True)
    terms["total"].backward()
    raw = gates.take()
    assert raw and set(raw) == gates.seen
    assert not any(name.startswith(("time_decoder", "dense_predictor", "time_embedding")) for name in raw)
    assert "encoder.blocks.0.attn" in raw and "encoder.hist_embed_mamba.0.mixer.in_proj" in raw

    before = {name: p.grad.clone() for name, p in method.backbone.named_parameters() if p.grad is not None}
    mask = SoftMask(gates)
    torch.manual_seed(1)
    mask.update({name: torch.rand_like(value) for name, value in raw.items()})
    xi = 0.6
    mask.apply(xi)
    scaled: set[int] = set()
    for name, importance in mask.accumulated.items():
        weight, bias = gates.units[name]
        scale = 1 - importance * xi
        assert torch.allclose(weight.grad, before[_param_name(method, weight)] * scale[:, None])
        scaled.add(id(weight))
        if bias is not None:
            assert torch.allclose(bias.grad, before[_param_name(method, bias)] * scale)
            scaled.add(id(bias))
    untouched = [p for p in method.backbone.parameters() if p.grad is not None and id(p) not in scaled]
    assert untouched, "the decoder's parameters must be left alone"
    for param in untouched:
        assert torch.equal(param.grad, before[_param_name(method, param)])
    snapshot = {n: p.grad.clone() for n, p in method.backbone.named_parameters() if p.grad is not None}
    mask.apply(0.0)  # xi = 0 (L_reg >= 0): nothing changes
    assert all(torch.equal(p.grad, snapshot[n]) for n, p in method.backbone.named_parameters() if p.grad is not None)


def _param_name(method: LaKD, param: torch.Tensor) -> str:
    return next(n for n, p in method.backbone.named_parameters() if p is param)


class RecordingControl:
    """Stands in for the trainer's ``StepControl``: backward, grad hook, step; remembers gradients
    around the hook."""

    stage, step = "main", 0
    updates_left = 3  # a budget with room for every copy of the batch

    def __init__(self, method: LaKD) -> None:
        self.method = method
        self.optimizer = torch.optim.SGD(method.backbone.parameters(), lr=1e-3)
        self.calls: list[dict] = []

    def autocast(self):
        return contextlib.nullcontext()

    def backward_and_step(self, loss, grad_hook=None) -> None:
        optimizer = self.optimizer
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = dict(self.method.backbone.named_parameters())
        accumulated = {k: v.clone() for k, v in self.method.mask.accumulated.items()}
        grads = {n: p.grad.clone() for n, p in params.items() if p.grad is not None}
        grad_hook()
        self.calls.append({"accumulated": accumulated, "before": grads,
                           "after": {n: p.grad.clone() for n, p in params.items() if p.grad is not None}})
        optimizer.step()


def test_m_steps_per_batch_and_the_mask_comes_from_earlier_copies(context, monkeypatch) -> None:
    monkeypatch.setattr(lakd_module, "soft_mask_xi", lambda l_reg, gamma: 0.5)
    method = LaKD(context)
    method.gates = VirtualGates(method.backbone)
    method.mask = SoftMask(method.gates)
    trainer = RecordingControl(method)
    values = method.train_step(tiny_batch(), 0, 0, trainer)
    assert len(trainer.calls) == 3 and values["xi"] == 0.5
    first, second = trainer.calls[0], trainer.calls[1]
    assert not first["accumulated"] and all(torch.equal(first["after"][n], g) for n, g in first["before"].items())
    assert second["accumulated"]
    for name, importance in second["accumulated"].items():
        weight = method.gates.units[name][0]
        key = _param_name(method, weight)
        assert torch.allclose(second["after"][key], second["before"][key] * (1 - 0.5 * importance)[:, None])


def test_focal_error_and_latent_kl() -> None:
    target = torch.zeros(1, 3, 2)
    traj = torch.stack([torch.full((3, 2), 1.0), torch.full((3, 2), 2.0)]).unsqueeze(0)  # [1, 2, 3, 2]
    valid = torch.tensor([[True, True, False]])
    assert float(focal_min_error(traj, target, valid)) == pytest.approx(2.0)  # sqrt(2 steps * 2)
    v = torch.randn(3, 8)
    assert float(latent_kl(v, v, torch.ones(3, dtype=torch.bool))) == pytest.approx(0.0, abs=1e-6)
    assert float(latent_kl(v, torch.zeros(3, 8), torch.tensor([True, False, False]))) > 0
    assert float(latent_kl(v, torch.zeros(3, 8), torch.zeros(3, dtype=torch.bool))) == 0.0


@pytest.mark.parametrize("preset, updates, batches", [(PAPER, 2 * 3, 2), (PRESET, 2, 1)], ids=["paper", "updates"])
def test_fit_takes_m_optimizer_steps_per_batch(context, tmp_path, monkeypatch, preset, updates, batches) -> None:
    """Paper: 2 batches × M = 3 copies. Updates: U = 1 epoch × 2 steps = 2 updates, one batch of 2 copies."""
    method = LaKD(context)
    run = EpochTrainer(preset, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2", log=lambda s: None)
    steps = []
    original = torch.optim.AdamW.step
    monkeypatch.setattr(torch.optim.AdamW, "step", lambda self, *a, **k: (steps.append(1), original(self, *a, **k))[1])
    method.fit(TrainData(train=FakeSamples(8, t_obs=8, t_fut=6, lanes=5, points=10), val=None), run)
    assert len(steps) == updates and len(run.log_rows("main")) == batches
    assert run.training_record()["models"]["backbone"]["updates"] == updates
    assert method.gates is None  # hooks removed after training
    assert method.predict(tiny_batch(), 3).traj.shape == (4, 6, 6, 2)


def test_record_notes_hold_xi_per_epoch_and_a_caveat_when_the_mask_never_activates(context, tmp_path) -> None:
    method = LaKD(context)
    run = EpochTrainer(PAPER.with_overrides({"epochs": "2"}), tmp_path, torch.device("cpu"), seed=0,
                       protocol_name="av2",
                  log=lambda s: None)
    method.fit(TrainData(train=FakeSamples(8, t_obs=8, t_fut=6, lanes=5, points=10), val=None), run)
    notes = method.record_notes()
    assert notes["lakd_xi_per_epoch"] == [0.0, 0.0]  # an untrained model's NLL is positive
    assert len(notes["lakd_l_reg_per_epoch"]) == 2 and min(notes["lakd_l_reg_per_epoch"]) > 0
    assert notes["lakd_mask_activated"] is False
    assert len(notes["caveats"]) == 1 and "never activated" in notes["caveats"][0]
    assert "'final_nll'" in notes["caveats"][0]


class _Killed(Exception):
    pass


def test_xi_history_survives_a_resume(context, tmp_path, monkeypatch) -> None:
    """Killed at the first step of epoch 2, resumed from the epoch-1 checkpoint: epoch 1's ξ stays."""
    data = TrainData(train=FakeSamples(8, t_obs=8, t_fut=6, lanes=5, points=10), val=None)  # 2 steps per epoch
    preset = PAPER.with_overrides({"epochs": "2"})
    monkeypatch.setattr(lakd_module, "soft_mask_xi", lambda l_reg, gamma: 0.25)
    first = LaKD(context)
    step = first.train_step

    def dies_in_epoch_2(batch, epoch, *args):
        if epoch == 1:
            raise _Killed
        return step(batch, epoch, *args)

    first.train_step = dies_in_epoch_2
    with pytest.raises(_Killed):
        first.fit(data, EpochTrainer(preset, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2",
                                     log=lambda s: None))
    monkeypatch.setattr(lakd_module, "soft_mask_xi", lambda l_reg, gamma: 0.5)
    resumed = LaKD(context)
    resumed.fit(data, EpochTrainer(preset, tmp_path, torch.device("cpu"), seed=0, resume=True, protocol_name="av2",
                              log=lambda s: None))
    notes = resumed.record_notes()
    assert notes["lakd_xi_per_epoch"] == pytest.approx([0.25, 0.5])
    assert notes["lakd_mask_activated"] is True and "caveats" not in notes


def _sim_missing() -> str:
    if "sim-av2" not in DATASETS:
        return "dataset sim-av2 is not registered yet"
    if importlib.util.find_spec("lengthbench.data.sim.generate") is None:
        return "sim-av2's generator (lengthbench.data.sim.generate) is not written yet"
    return ""


@pytest.mark.skipif(bool(_sim_missing()), reason=_sim_missing() or "sim-av2 ready")
def test_smoke_run_writes_a_record_with_every_length(tmp_path) -> None:
    from lengthbench.cli import main

    code = main(["run", "--method", "lakd", "--dataset", "sim-av2", "--preset", "smoke", "--runs-dir",
                 str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache"), *SMOKE_SMALLER])
    assert code == 0
    records = ResultStore(tmp_path / "runs").find(method="lakd")
    assert len(records) == 1 and set(records[0].metrics) == set(AV2.lengths)


def test_length_pool_is_a_choice(context) -> None:
    uniform = LaKD(dataclasses.replace(context, options={"length_pool": "uniform"}))
    assert uniform.options["length_pool"] is LengthPool.UNIFORM and uniform.pool == tuple(range(2, 9))
    with pytest.raises(UserError, match="length_pool=window: choose one of protocol, uniform"):
        LaKD(dataclasses.replace(context, options={"length_pool": "window"}))


def test_the_xi_history_comes_from_the_trainers_step_log(context) -> None:
    """LaKD asks the trainer for its step log (``log_rows``), never for its folder."""

    class StubTrainer:
        default_epochs = 1

        def __init__(self, rows):
            self.rows = rows

        def plan(self, stages, data):
            return plan_budget(stages, "paper", epochs=1, steps_per_epoch=1)

        def fit(self, task, data, stage="main", epochs=None):
            assert task.custom_step is not None and stage == "main"

        def log(self, message):
            pass

        def log_rows(self, stage):
            return self.rows

    method = LaKD(context)
    rows = [{"epoch": "0", "step": "1", "xi": "0.5", "final_nll": "-0.4"},
            {"epoch": "0", "step": "2", "xi": "0.0", "final_nll": "0.2"},
            {"epoch": "1", "step": "3", "xi": "0.25", "final_nll": "-0.1"}]
    data = TrainData(train=None, val=None)
    method.fit(data, StubTrainer(rows))
    notes = method.record_notes()
    assert notes["lakd_xi_per_epoch"] == pytest.approx([0.25, 0.25]) and notes["lakd_mask_activated"] is True
    method.fit(data, StubTrainer([]))
    assert method.record_notes()["lakd_xi_per_epoch"] is None
