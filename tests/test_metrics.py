"""forecast_metrics against the av2 package's official per-actor functions and hand cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2_metrics

from lengthbench.core.metrics import (
    INDEPENDENT,
    OFFICIAL,
    MetricAccumulator,
    ade_convention,
    forecast_metrics,
    metric_keys,
    paper_key,
)


def av2_reference(traj: np.ndarray, prob: np.ndarray, gt: np.ndarray, k: int, threshold: float = 2.0) -> dict:
    """Official definitions, sample by sample: best of the top-k modes by FDE (av2/AV1 convention),
    plus the paper's minADE (min over the top-k modes of av2's per-mode ADE) for k > 1."""
    out = {f"minADE_{k}": [], f"minFDE_{k}": [], f"MR_{k}": [], f"brier_minFDE_{k}": []}
    if k > 1:
        out[f"minADE_{k}_indep"] = []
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
        if k > 1:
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


# Modes over 3 steps against a ground truth at the origin, given as the distance at each step (an
# offset along y): (per-step distances, ADE, FDE).
GOOD_ADE_BAD_END = ([0.0, 0.0, 2.5], 2.5 / 3, 2.5)
BAD_ADE_GOOD_END = ([1.5, 1.5, 0.5], 3.5 / 3, 0.5)
CLOSE_ALL_ALONG = ([0.1, 0.1, 0.1], 0.1, 0.1)
END_1_CLOSE_START = ([0.0, 0.0, 1.0], 1.0 / 3, 1.0)
END_1_FAR_START = ([1.0, 1.0, 1.0], 1.0, 1.0)


@pytest.mark.parametrize(
    "modes, prob, k, official, indep, min_fde",
    [
        # the lowest-FDE mode is not the lowest-ADE mode: official takes its ADE, the paper the other mode's
        ([GOOD_ADE_BAD_END, BAD_ADE_GOOD_END], [0.5, 0.5], 2, 3.5 / 3, 2.5 / 3, 0.5),
        ([BAD_ADE_GOOD_END, GOOD_ADE_BAD_END], [0.6, 0.4], 2, 3.5 / 3, 2.5 / 3, 0.5),
        # the mode best in both is the least probable one: outside the top 2, it decides K = 3 alone
        ([GOOD_ADE_BAD_END, BAD_ADE_GOOD_END, CLOSE_ALL_ALONG], [0.5, 0.3, 0.2], 2, 3.5 / 3, 2.5 / 3, 0.5),
        ([GOOD_ADE_BAD_END, BAD_ADE_GOOD_END, CLOSE_ALL_ALONG], [0.5, 0.3, 0.2], 3, 0.1, 0.1, 0.1),
        # equal endpoint errors: official takes the more probable mode, the paper still the lower ADE
        ([END_1_CLOSE_START, END_1_FAR_START], [0.3, 0.7], 2, 1.0, 1.0 / 3, 1.0),
        ([END_1_CLOSE_START, END_1_FAR_START], [0.7, 0.3], 2, 1.0 / 3, 1.0 / 3, 1.0),
    ],
    ids=["endpoint-mode-is-not-ade-mode", "same-modes-other-order", "best-mode-outside-top-k",
         "one-mode-best-in-both", "fde-tie-probable-mode-has-worse-ade", "fde-tie-probable-mode-has-better-ade"],
)
def test_official_and_paper_minade_by_hand(modes, prob, k, official, indep, min_fde) -> None:
    gt = torch.zeros(1, 3, 2)
    traj = torch.tensor([[[[0.0, d] for d in distances] for distances, _, _ in modes]], dtype=torch.float64)
    out = forecast_metrics(traj, torch.tensor([prob], dtype=torch.float64), gt.double(), ks=(k,))
    assert out[f"minADE_{k}"].item() == pytest.approx(official)
    assert out[f"minADE_{k}_indep"].item() == pytest.approx(indep)
    assert out[f"minFDE_{k}"].item() == pytest.approx(min_fde), "minFDE is the same in both conventions"
    # the paper's definition, literally: min over the top-k modes of each mode's ADE
    top = sorted(range(len(modes)), key=lambda i: -prob[i])[:k]
    assert out[f"minADE_{k}_indep"].item() == pytest.approx(min(modes[i][1] for i in top))


def test_k1_has_one_minade_for_both_conventions() -> None:
    """With one mode the min over modes is that mode's ADE, so there is no ``minADE_1_indep``."""
    traj, gt = _straight_case()
    out = forecast_metrics(traj, torch.tensor([[0.7, 0.3]]), gt, ks=(1, 2))
    assert "minADE_1_indep" not in out and "minADE_1_indep" not in metric_keys((1, 6))
    assert out["minADE_1"].item() == pytest.approx(3.0)  # the most probable mode's ADE, by either definition
    assert out["minADE_2_indep"].item() == pytest.approx(0.25)


def test_paper_minade_never_exceeds_official() -> None:
    rng = np.random.default_rng(11)
    gt = torch.from_numpy(rng.normal(size=(256, 20, 2)).cumsum(axis=1))
    traj = gt[:, None] + torch.from_numpy(rng.normal(size=(256, 6, 20, 2)).cumsum(axis=2))
    out = forecast_metrics(traj, torch.softmax(torch.from_numpy(rng.normal(size=(256, 6))), dim=1), gt)
    assert bool((out["minADE_6_indep"] <= out["minADE_6"] + 1e-12).all())
    assert bool((out["minADE_6_indep"] < out["minADE_6"] - 1e-6).any()), "the conventions differ on random data"


@pytest.mark.parametrize(
    "key, convention, paper",
    [("minADE_6", OFFICIAL, "minADE_6_indep"), ("minADE_6_indep", INDEPENDENT, "minADE_6_indep"),
     ("minADE_1", None, "minADE_1"), ("minFDE_6", None, "minFDE_6"), ("MR_6", None, "MR_6"),
     ("brier_minFDE_6", None, "brier_minFDE_6")],
    ids=["official-minADE", "paper-minADE", "K1-minADE", "minFDE", "MR", "brier"],
)
def test_conventions_of_keys(key, convention, paper) -> None:
    assert ade_convention(key) == convention
    assert paper_key(key) == paper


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
