"""FLN: nearest-length routing of norms and embedding, the loss summed (not averaged) over the lengths,
no distillation gradient into the long branch, a training run on fake samples, and a CLI smoke run."""

from __future__ import annotations

import importlib.util

import pytest
import torch
from fake_samples import FakeSamples
from helpers_batch import random_batch

from baselines.fln import FLN, masked_token_mse, prob_kl
from lengthbench.backbones.demo import CONFIGS
from lengthbench.backbones.layers.norms import LengthNorm
from lengthbench.backbones.multilength import stack_views
from lengthbench.core.method import MethodContext
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import AV2, TruncationProtocol, truncate_batch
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


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def context(monkeypatch) -> MethodContext:
    monkeypatch.setitem(CONFIGS, "tiny", TINY)
    return MethodContext(protocol=TINY_PROTOCOL, dataset="sim-av2", backbone_size="tiny")


def tiny_batch(seed: int = 0) -> dict:
    return random_batch(batch_size=4, agents=5, lanes=6, points=10, t_hist=8, t_fut=6, seed=seed)


def length_norms(method: FLN) -> list[LengthNorm]:
    return [m for m in method.net.modules() if isinstance(m, LengthNorm) and m.is_length_specific]


@pytest.mark.parametrize("obs_len, served", [(1, 2), (2, 2), (3, 4), (5, 6), (7, 8), (8, 8)],
                         ids=["below", "exact", "tie-3", "tie-5", "near-8", "full"])
def test_nearest_trained_length_serves(context, obs_len, served) -> None:
    method = FLN(context)
    assert method.serving_length(obs_len) == served
    index = method.net.length_index(torch.tensor([obs_len]))
    assert method.lengths[int(index)] == served


def test_only_the_nearest_lengths_norm_and_embedding_act(context) -> None:
    method = FLN(context)
    method.train_mode(False)
    assert len(length_norms(method)) >= 3  # norm_f, scene-block norms, final norm
    batch = tiny_batch()

    def predict() -> torch.Tensor:
        with torch.no_grad():
            return method.predict(batch, 3).traj  # served by length 4 = index 1

    base = predict()
    for row, should_change in ((0, False), (1, True), (2, False), (3, False)):
        final_norm = method.net.backbone.encoder.norm.weight
        for name, param in (("embedding", method.net.embedding.weight), ("final norm", final_norm)):
            saved = param.detach().clone()
            with torch.no_grad():
                param[row] += 0.5
            changed = not torch.allclose(predict(), base)
            with torch.no_grad():
                param.copy_(saved)
            assert changed == should_change, f"{name} row {row}"


def test_loss_is_the_sum_over_lengths_of_the_per_length_losses(context) -> None:
    """Σ_L L_backbone(L) + λ·Σ_{L<max}(MSE + KL), each length run on its own (eval mode: no dropout)."""
    torch.manual_seed(0)
    method = FLN(context)
    method.train_mode(False)
    batch = tiny_batch()
    with torch.no_grad():
        terms = method.training_losses(batch)
        per_length, tokens, masks, logits = [], [], [], []
        for length in method.lengths:
            truncated = truncate_batch(batch, length, TINY_PROTOCOL)
            raw = method.net.encode_raw(truncated, length)
            output = method.net.decode(method.net.embed(raw))
            per_length.append(method.net.loss(truncated, output))
            tokens.append(raw.agent_tokens), masks.append(raw.agent_mask), logits.append(output.logits)
    assert len(per_length) == 4
    for key in ("final_reg", "mode_cls", "others_reg", "final_laplace"):
        torch.testing.assert_close(terms[key], sum(p[key] for p in per_length), atol=1e-4, rtol=1e-4)
    assert float(terms["final_reg"]) > 2.0 * float(per_length[-1]["final_reg"])  # summed, not averaged
    feat = sum(masked_token_mse(tokens[v], tokens[-1], masks[v] & masks[-1]) for v in range(3))
    kl = sum(prob_kl(logits[-1], logits[v]) for v in range(3))
    torch.testing.assert_close(terms["distill_feat"], feat, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(terms["distill_kl"], kl, atol=1e-5, rtol=1e-4)
    lam = float(method.options["lambda_distill"])
    torch.testing.assert_close(terms["total"], sum(p["total"] for p in per_length) + lam * (feat + kl),
                               atol=1e-4, rtol=1e-4)


def test_long_branch_gets_no_distillation_gradient(context) -> None:
    method = FLN(context)
    losses = method.training_losses(tiny_batch())
    assert losses["distill_feat"].item() > 0 and losses["distill_kl"].item() > 0
    (losses["distill_feat"] + losses["distill_kl"]).backward()
    longest = len(method.lengths) - 1
    embedding_grad = method.net.embedding.weight.grad
    assert torch.count_nonzero(embedding_grad[longest]) == 0
    assert torch.count_nonzero(embedding_grad[0]) > 0
    for norm in length_norms(method):
        assert torch.count_nonzero(norm.weight.grad[longest]) == 0
    assert any(torch.count_nonzero(norm.weight.grad[0]) > 0 for norm in length_norms(method))


def test_helpers_stack_views_and_losses() -> None:
    batch = tiny_batch()
    views = stack_views(batch, (2, 8), TINY_PROTOCOL)
    stacked, obs_len = views.batch, views.obs_len
    assert stacked["agent_hist_pos"].shape[0] == 8 and obs_len.tolist() == [2] * 4 + [8] * 4
    assert not stacked["agent_hist_valid"][:4, :, :-2].any()
    assert torch.equal(stacked["lane_points"][4:], batch["lane_points"]) and len(stacked["scenario_id"]) == 8
    x = torch.randn(2, 3, 4)
    mask = torch.tensor([[True, False, True], [False, False, False]])
    assert float(masked_token_mse(x, x + 1, mask)) == pytest.approx(1.0)
    logits = torch.randn(5, 6)
    assert float(prob_kl(logits, logits)) == pytest.approx(0.0, abs=1e-6)
    assert float(prob_kl(logits, torch.zeros(5, 6))) > 0


def test_fit_then_predict_every_length(context, tmp_path) -> None:
    method = FLN(context)
    run = EpochTrainer(PRESET, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2", log=lambda s: None)
    method.fit(TrainData(train=FakeSamples(4, t_obs=8, t_fut=6, lanes=5, points=10), val=None), run)
    method.train_mode(False)
    for length in range(1, 9):
        prediction = method.predict(tiny_batch(), length)
        assert torch.allclose(prediction.prob.sum(-1), torch.ones(4))
    assert method.record_notes()["serving_length_by_obs_len"]["5"] == 6


def _sim_missing() -> str:
    if "sim-av2" not in DATASETS:
        return "dataset sim-av2 is not registered yet"
    if importlib.util.find_spec("lengthbench.data.sim.generate") is None:
        return "sim-av2's generator (lengthbench.data.sim.generate) is not written yet"
    return ""


@pytest.mark.skipif(bool(_sim_missing()), reason=_sim_missing() or "sim-av2 ready")
def test_smoke_run_writes_a_record_with_every_length(tmp_path) -> None:
    from lengthbench.cli import main

    code = main(["run", "--method", "fln", "--dataset", "sim-av2", "--preset", "smoke", "--runs-dir",
                 str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache"), *SMOKE_SMALLER])
    assert code == 0
    records = ResultStore(tmp_path / "runs").find(method="fln")
    assert len(records) == 1 and set(records[0].metrics) == set(AV2.lengths)
