"""The evaluator reports the paper-convention minADE beside the official one at every length."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fake_samples import FakeSamples

from lengthbench.core.method import Method, MethodContext, Prediction
from lengthbench.core.metrics import metric_keys
from lengthbench.core.protocol import AV2
from lengthbench.engine.evaluate import evaluate


class TwoModes(Method):
    """Two fixed futures (standing still; moving 1 m/step along x) and a backfill of 6 hypotheses."""

    name = "two-modes"
    needs_training = False

    def fit(self, data, trainer) -> None:  # nothing to train
        pass

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        size = batch["agent_hist_pos"].shape[0]
        still = torch.zeros(size, AV2.t_fut, 2)
        moving = torch.zeros(size, AV2.t_fut, 2)
        moving[..., 0] = torch.arange(1, AV2.t_fut + 1, dtype=torch.float32)
        traj = torch.stack([still, moving], dim=1)
        prob = torch.tensor([[0.6, 0.4]]).expand(size, 2)
        offsets = torch.linspace(-2.0, 2.0, 6)[None, :, None, None]
        backfill = batch["agent_hist_pos"][:, 0][:, None] + offsets  # [B, 6, T_h, 2]
        return Prediction(traj=traj, prob=prob, backfill=backfill, backfill_prob=torch.full((size, 6), 1 / 6))


def _ade(traj: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.linalg.norm(traj - gt[:, None], axis=-1).mean(axis=-1)  # [B, K]


def test_every_length_has_both_minade_conventions_in_means_and_per_sample(one_thread) -> None:
    data = FakeSamples(10, seed=3)
    lengths = (10, 30, 50)
    result = evaluate(TwoModes(MethodContext(protocol=AV2)), data, AV2, lengths, batch_size=4)
    gt = np.stack([s["agent_fut_pos"][0].numpy() for s in data]).astype(np.float64)
    prediction = TwoModes(MethodContext(protocol=AV2)).predict({"agent_hist_pos": torch.zeros(10, 1, 50, 2)}, 50)
    ade = _ade(prediction.traj.double().numpy(), gt)
    fde = np.linalg.norm(prediction.traj.double().numpy()[:, :, -1] - gt[:, None, -1], axis=-1)
    for length in lengths:
        metrics = result.metrics[length]
        assert set(metric_keys((1, 6))) <= set(metrics) and "minADE_1_indep" not in metrics
        indep = result.per_sample[f"{length}/minADE_6_indep"]
        official = result.per_sample[f"{length}/minADE_6"]
        # the paper's min over modes, independently of FDE; the official ADE of the lowest-FDE mode
        np.testing.assert_allclose(indep, ade.min(axis=1), rtol=1e-6)
        np.testing.assert_allclose(official, ade[np.arange(10), fde.argmin(axis=1)], rtol=1e-6)
        assert metrics["minADE_6_indep"] == pytest.approx(float(indep.mean()), rel=1e-12)
        assert metrics["minADE_6_indep"] <= metrics["minADE_6"]
        assert len(indep) == len(result.per_sample["scenario_id"]) == int(metrics["count"]) == 10


def test_backfill_metrics_carry_the_paper_minade(one_thread) -> None:
    result = evaluate(TwoModes(MethodContext(protocol=AV2)), FakeSamples(6, seed=4), AV2, (10, 50), batch_size=6)
    assert 50 not in result.backfill, "nothing is hidden at the full length"
    fill = result.backfill[10]
    assert {"minADE_6", "minFDE_6", "minADE_6_indep", "minADE_1"} <= set(fill)
    assert fill["minADE_6_indep"] <= fill["minADE_6"] + 1e-12


@pytest.mark.parametrize("method_name", ["ori", "tapd"])
def test_the_lengths_of_a_batch_share_each_models_lane_encoding(method_name, monkeypatch, tiny_backbones) -> None:
    """Evaluation encodes a batch's lanes once per model (not once per length) and scores exactly
    as encoding them for every length does."""
    from lengthbench.backbones.modules.demo_encoder import DeMoSceneEncoder
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.runner import build_method

    method = build_method(RunConfig.parse(method=method_name, dataset="sim-av2", preset="smoke",
                                          set_options=["preset.backbone_size=tiny"]))[0]
    data, lengths = FakeSamples(8), (10, 30, 50)
    calls = []
    original = DeMoSceneEncoder._encode_lanes
    monkeypatch.setattr(DeMoSceneEncoder, "_encode_lanes", lambda self, batch: calls.append(id(self)) or
                        original(self, batch))
    shared = evaluate(method, data, AV2, lengths, batch_size=4, progress=None)
    encoders = len(set(calls))
    assert len(calls) == 2 * encoders  # 2 batches, once per model each
    monkeypatch.setattr("lengthbench.engine.evaluate.LANE_MEMO_KEY", "no memo")
    calls.clear()
    alone = evaluate(method, data, AV2, lengths, batch_size=4, progress=None)
    assert len(calls) > 2 * encoders
    assert shared.metrics == alone.metrics


class _RepeatedNames(FakeSamples):
    """Samples that share one scenario id, with the unique ``sample_ids`` a cache gives them."""

    def __init__(self, size: int, seed: int = 0) -> None:
        super().__init__(size, seed)
        for sample in self.samples:
            sample["scenario_id"] = "182738434"
        self.sample_ids = np.array([f"182738434#{i}" for i in range(size)])


def test_per_sample_ids_are_the_datasets_sample_ids_where_it_has_them(one_thread) -> None:
    """A split that repeats a scenario id (procedural AV1 names, by chance) still gives per-sample
    files with one id per sample, in the dataset's order: runs stay pairable."""
    data = _RepeatedNames(6, seed=5)
    result = evaluate(TwoModes(MethodContext(protocol=AV2)), data, AV2, (50,), batch_size=4)
    assert result.per_sample["scenario_id"].tolist() == data.sample_ids.tolist()
    plain = evaluate(TwoModes(MethodContext(protocol=AV2)), FakeSamples(3, seed=5), AV2, (50,), batch_size=2)
    assert plain.per_sample["scenario_id"].tolist() == [s["scenario_id"] for s in FakeSamples(3, seed=5)]
