"""forecast_metrics against the av2 package's official per-actor functions and hand cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2_metrics

from lengthbench.metrics import MetricAccumulator, forecast_metrics, metric_keys


def av2_reference(traj: np.ndarray, prob: np.ndarray, gt: np.ndarray, k: int, threshold: float = 2.0) -> dict:
    """Official definitions, sample by sample: best of the top-k modes by FDE (av2/AV1 convention)."""
    out = {f"minADE_{k}": [], f"minFDE_{k}": [], f"MR_{k}": [], f"brier_minFDE_{k}": [], f"minADE_{k}_indep": []}
    for b in range(traj.shape[0]):
        top = np.argsort(-prob[b], kind="stable")[:k]
        forecasts = traj[b, top]
        p = prob[b, top] / prob[b, top].sum()
        ade = av2_metrics.compute_ade(forecasts, gt[b])
        fde = av2_metrics.compute_fde(forecasts, gt[b])
        missed = av2_metrics.compute_is_missed_prediction(forecasts, gt[b], miss_threshold_m=threshold)
        brier = av2_metrics.compute_brier_fde(forecasts, gt[b], p, normalize=False)
        best = int(np.argmin(fde))
        out[f"minADE_{k}"].append(ade[best])
        out[f"minFDE_{k}"].append(fde[best])
        out[f"MR_{k}"].append(float(missed[best]))
        out[f"brier_minFDE_{k}"].append(brier[best])
        out[f"minADE_{k}_indep"].append(ade.min())
    return {key: np.asarray(v) for key, v in out.items()}


@pytest.mark.parametrize("seed", [0, 1, 2, 3], ids=lambda s: f"seed{s}")
def test_matches_av2_on_random_inputs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    batch, modes, steps = 64, 6, 60
    gt = np.cumsum(rng.normal(size=(batch, steps, 2)), axis=1)
    traj = gt[:, None] + rng.normal(scale=rng.uniform(0.1, 4.0), size=(batch, modes, steps, 2)).cumsum(axis=2) * 0.3
    logits = rng.normal(size=(batch, modes))
    prob = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    ours = forecast_metrics(torch.from_numpy(traj), torch.from_numpy(prob), torch.from_numpy(gt), ks=(1, 6))
    assert list(ours) == metric_keys((1, 6))
    for k in (1, 6):
        ref = av2_reference(traj, prob, gt, k)
        for key, value in ref.items():
            if key.startswith("brier") and k != 6:
                continue
            np.testing.assert_allclose(ours[key].numpy(), value, atol=1e-5, err_msg=key)


def test_float32_inputs_agree_with_float64_reference() -> None:
    rng = np.random.default_rng(7)
    gt = rng.normal(size=(16, 30, 2)) * 10
    traj = gt[:, None] + rng.normal(size=(16, 6, 30, 2))
    prob = rng.dirichlet(np.ones(6), size=16)
    ours = forecast_metrics(torch.tensor(traj, dtype=torch.float32), torch.tensor(prob, dtype=torch.float32),
                            torch.tensor(gt, dtype=torch.float32))
    ref = av2_reference(traj, prob, gt, 6)
    np.testing.assert_allclose(ours["minFDE_6"].numpy(), ref["minFDE_6"], atol=1e-4)


def _straight_case():
    # gt moves 1 m per step along x for 4 steps; two modes: one offset by 3 m in y, one ending 1 m short.
    gt = torch.tensor([[[1.0, 0], [2, 0], [3, 0], [4, 0]]])
    offset = gt + torch.tensor([0.0, 3.0])
    short = torch.tensor([[1.0, 0], [2, 0], [3, 0], [3, 0]])
    traj = torch.stack([offset[0], short], dim=0)[None]  # [1, 2, 4, 2]
    return traj, gt


@pytest.mark.parametrize(
    "prob, expected",
    [
        # most probable = offset mode: K=1 uses it (ADE 3, FDE 3, miss); K=2 picks the short mode by FDE.
        ([0.7, 0.3], {"minADE_1": 3.0, "minFDE_1": 3.0, "MR_1": 1.0, "minADE_2": 0.25, "minFDE_2": 1.0,
                      "MR_2": 0.0, "brier_minFDE_2": 1.0 + 0.7 ** 2}),
        ([0.2, 0.8], {"minADE_1": 0.25, "minFDE_1": 1.0, "MR_1": 0.0, "minADE_2": 0.25, "minFDE_2": 1.0,
                      "MR_2": 0.0, "brier_minFDE_2": 1.0 + 0.2 ** 2}),
    ],
    ids=["offset-mode-most-probable", "short-mode-most-probable"],
)
def test_hand_computed(prob, expected) -> None:
    traj, gt = _straight_case()
    out = forecast_metrics(traj, torch.tensor([prob]), gt, ks=(1, 2))
    for key, value in expected.items():
        assert out[key].item() == pytest.approx(value), key


def test_best_mode_is_chosen_by_endpoint_not_by_ade() -> None:
    gt = torch.zeros(1, 3, 2)
    good_ade_bad_end = torch.tensor([[0.0, 0], [0, 0], [0, 2.5]])  # ADE 0.833, FDE 2.5
    bad_ade_good_end = torch.tensor([[0.0, 1.5], [0, 1.5], [0, 0.5]])  # ADE 1.167, FDE 0.5
    traj = torch.stack([good_ade_bad_end, bad_ade_good_end])[None]
    out = forecast_metrics(traj, torch.tensor([[0.5, 0.5]]), gt, ks=(2,))
    assert out["minFDE_2"].item() == pytest.approx(0.5)
    assert out["minADE_2"].item() == pytest.approx(3.5 / 3)
    assert out["minADE_2_indep"].item() == pytest.approx(2.5 / 3)


@pytest.mark.parametrize(
    "traj_shape, prob_shape, gt_shape, ks",
    [((2, 6, 10, 2), (2, 5), (2, 10, 2), (1, 6)), ((2, 6, 10, 2), (2, 6), (2, 9, 2), (1, 6)),
     ((2, 6, 10), (2, 6), (2, 10, 2), (1,)), ((2, 3, 10, 2), (2, 3), (2, 10, 2), (1, 6)),
     ((2, 6, 10, 2), (2, 6), (2, 10, 2), (0,))],
    ids=["prob-K-mismatch", "gt-T-mismatch", "traj-not-4d", "K-larger-than-modes", "K-zero"],
)
def test_bad_shapes_raise_with_shapes_in_message(traj_shape, prob_shape, gt_shape, ks) -> None:
    with pytest.raises(ValueError, match=r"traj \("):
        forecast_metrics(torch.zeros(traj_shape), torch.ones(prob_shape), torch.zeros(gt_shape), ks=ks)


def test_accumulator_means_merge_and_masks() -> None:
    first, second = MetricAccumulator(), MetricAccumulator()
    first.update({"minFDE_6": torch.tensor([1.0, 2.0, 3.0])})
    second.update({"minFDE_6": torch.tensor([10.0, 20.0])}, mask=torch.tensor([True, False]))
    merged = MetricAccumulator.from_state(first.state()).merge(second)
    assert merged.means()["minFDE_6"] == pytest.approx(16.0 / 4)
    assert merged.count == 4
