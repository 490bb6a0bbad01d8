"""``evaluate`` averages per sample, never per batch: for any batch size — including ones that leave
an unequal last batch — every length's mean is the mean of the per-sample values over the scored
samples, the count is the number of scored samples, and the per-sample arrays, means and backfill
means are those of one batch holding everything (computed here without ``evaluate``).

The method predicts a fixed future (standing still, and 1 m/step along x) and backfills standing
at the origin, so every sample's error differs (fake samples move at their own velocity); one
sample's future is partly unobserved, so it is not scored.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fake_samples import FakeSamples
from torch.utils.data import Dataset

from lengthbench.core.method import Method, MethodContext, Prediction
from lengthbench.core.metrics import forecast_metrics
from lengthbench.core.protocol import AV2, truncate_batch
from lengthbench.data.sample import collate
from lengthbench.engine.evaluate import EVAL_KS, backfill_metrics, evaluate, pad_modes

SIZE = 7
LENGTHS = (10, 50)
UNSCORED = 3


class FixedFutures(Method):
    name = "fixed-futures"
    needs_training = False

    def fit(self, data, trainer) -> None:
        pass

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        size, steps = batch["agent_hist_pos"].shape[0], batch["agent_hist_pos"].shape[2]
        still = torch.zeros(size, AV2.t_fut, 2)
        moving = torch.zeros(size, AV2.t_fut, 2)
        moving[..., 0] = torch.arange(1, AV2.t_fut + 1, dtype=torch.float32)
        # probabilities that depend on the sample (its last observed speed), so brier varies too
        speed = batch["agent_hist_vel"][:, 0, -1].norm(dim=-1)
        p = torch.sigmoid(speed - 3.0)
        prob = torch.stack([p, 1 - p], dim=1)
        backfill = torch.zeros(size, 2, steps, 2)
        backfill[:, 1, :, 0] = 1.0
        return Prediction(traj=torch.stack([still, moving], dim=1), prob=prob, backfill=backfill,
                          backfill_prob=torch.tensor([[0.7, 0.3]]).expand(size, 2))


class PartlyUnobserved(Dataset):
    """Fake samples; sample ``UNSCORED``'s focal future misses its last step (so it is not scored)."""

    def __init__(self) -> None:
        self.samples = [dict(s) for s in FakeSamples(SIZE, seed=4)]
        valid = self.samples[UNSCORED]["agent_fut_valid"].clone()
        valid[0, -1] = False
        self.samples[UNSCORED]["agent_fut_valid"] = valid

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        return self.samples[index]


def _reference(method: Method, data: Dataset) -> tuple[dict, dict, dict]:
    """Per-sample values, their means over scored samples, and backfill means, from one batch."""
    batch = collate([data[i] for i in range(len(data))])
    scored = batch["agent_fut_valid"][:, 0].all(dim=1)
    per_sample, means, backfill = {}, {}, {}
    with torch.no_grad():
        for length in LENGTHS:
            prediction = method.predict(truncate_batch(batch, length, AV2), length)
            padded = pad_modes(prediction, max(EVAL_KS))
            values = forecast_metrics(padded.traj, padded.prob, batch["agent_fut_pos"][:, 0], ks=EVAL_KS)
            per_sample[length] = {k: v[scored].double().numpy() for k, v in values.items()}
            means[length] = {k: float(v.mean()) for k, v in per_sample[length].items()}
            if length < AV2.t_obs:
                values, mask = backfill_metrics(prediction.backfill, prediction.backfill_prob,
                                                batch["agent_hist_pos"][:, 0], batch["agent_hist_valid"][:, 0], length)
                backfill[length] = {k: float(v[mask].double().mean()) for k, v in values.items()}
    return per_sample, means, backfill


@pytest.fixture(scope="module")
def reference():
    data = PartlyUnobserved()
    return data, _reference(FixedFutures(MethodContext(protocol=AV2)), data)


def test_the_reference_is_not_degenerate(reference) -> None:
    """Per-batch averaging would show: the samples' errors differ, one sample is not scored."""
    _, (per_sample, _, _) = reference
    for length in LENGTHS:
        assert len(per_sample[length]["minFDE_6"]) == SIZE - 1
        assert np.ptp(per_sample[length]["minFDE_6"]) > 1.0 and np.ptp(per_sample[length]["brier_minFDE_6"]) > 1.0


@pytest.mark.parametrize("batch_size", [1, 2, 3, 4, SIZE, SIZE + 5])  # 2, 3, 4 leave an unequal last batch
def test_means_are_per_sample_means_for_any_batch_size(batch_size: int, reference, one_thread) -> None:
    data, (per_sample, means, backfill) = reference
    result = evaluate(FixedFutures(MethodContext(protocol=AV2)), data, AV2, LENGTHS, batch_size=batch_size)
    ids = [data[i]["scenario_id"] for i in range(SIZE) if i != UNSCORED]
    assert result.per_sample["scenario_id"].tolist() == ids
    for length in LENGTHS:
        metrics = result.metrics[length]
        assert int(metrics["count"]) == SIZE - 1
        assert set(means[length]) <= set(metrics)
        for key, expected in means[length].items():
            values = result.per_sample[f"{length}/{key}"]
            np.testing.assert_allclose(values, per_sample[length][key], rtol=1e-6, atol=1e-9, err_msg=key)
            assert metrics[key] == pytest.approx(float(values.mean()), rel=1e-9, abs=1e-12), (length, key)
            assert metrics[key] == pytest.approx(expected, rel=1e-6), (length, key)
    assert set(result.backfill) == set(backfill)
    for length, expected in backfill.items():
        assert int(result.backfill[length]["count"]) == SIZE
        for key, value in expected.items():
            assert result.backfill[length][key] == pytest.approx(value, rel=1e-6), (length, key)
