"""Constant velocity: uses only the observed steps, one mode with probability 1."""

from __future__ import annotations

import torch

from baselines.cv import ConstantVelocity
from lengthbench.core.method import MethodContext
from lengthbench.core.metrics import forecast_metrics
from lengthbench.core.protocol import AV2, truncate_batch
from lengthbench.engine.evaluate import pad_modes


def _batch(velocity=(2.0, 0.5), steps=50):
    t = torch.arange(-steps + 1, 1, dtype=torch.float32)  # last observed step at t = 0
    pos = torch.stack([t * velocity[0], t * velocity[1]], dim=-1)  # [T, 2]
    hist = pos.view(1, 1, steps, 2).repeat(2, 3, 1, 1)
    return {"agent_hist_pos": hist, "agent_hist_vel": torch.zeros_like(hist),
            "agent_hist_heading": torch.zeros(2, 3, steps),
            "agent_hist_valid": torch.ones(2, 3, steps, dtype=torch.bool)}


def test_constant_velocity_extrapolates_exactly() -> None:
    method = ConstantVelocity(MethodContext(protocol=AV2))
    prediction = method.predict(_batch(), 50)
    assert prediction.traj.shape == (2, 1, 60, 2) and torch.equal(prediction.prob, torch.ones(2, 1))
    expected = torch.arange(1, 61, dtype=torch.float32)[:, None] * torch.tensor([2.0, 0.5])
    torch.testing.assert_close(prediction.traj[0, 0], expected)


def test_uses_only_observed_steps() -> None:
    batch = _batch()
    batch["agent_hist_pos"][:, :, :45] += 100.0  # garbage in the hidden steps must not matter
    method = ConstantVelocity(MethodContext(protocol=AV2))
    clean = method.predict(truncate_batch(_batch(), 5, AV2), 5)
    dirty = method.predict(truncate_batch(batch, 5, AV2), 5)
    torch.testing.assert_close(clean.traj, dirty.traj)


def test_single_observed_step_means_standing_still() -> None:
    method = ConstantVelocity(MethodContext(protocol=AV2))
    prediction = method.predict(truncate_batch(_batch(), 1, AV2), 1)
    assert torch.equal(prediction.traj[0, 0], torch.zeros(60, 2))


def test_padded_k6_metrics_equal_k1() -> None:
    method = ConstantVelocity(MethodContext(protocol=AV2))
    prediction = pad_modes(method.predict(_batch(), 50), 6)
    gt = torch.randn(2, 60, 2).cumsum(1)
    values = forecast_metrics(prediction.traj, prediction.prob, gt)
    for name in ("minADE", "minFDE", "MR"):
        torch.testing.assert_close(values[f"{name}_6"], values[f"{name}_1"])
    torch.testing.assert_close(values["brier_minFDE_6"], values["minFDE_1"])
