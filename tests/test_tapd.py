"""TaPD units: α schedule, PKD (teacher detached, padding excluded), the stacked-lengths forward,
the norm routing (``norm_len``), the TBM (DeMo's encoder module, its state-dict names), its
completion (observed steps kept, continuous junction), stage losses, options as enums.

A tiny protocol (8 history, 6 future steps) and the ``small`` DeMo keep every test fast.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers_batch import random_batch

from lengthbench.backbones.multilength import lengths_grid, repeat_batch, unstack
from lengthbench.core.method import MethodContext
from lengthbench.core.protocol import TruncationProtocol, truncate_batch
from lengthbench.core.registry import METHODS
from tapd.completion import complete_history, finite_difference_velocity, focal_backfill
from tapd.modes import FinetuneNorm, LengthReduction
from tapd.oaf import OAF
from tapd.pkd import pkd_loss
from tapd.schedule import AlphaSchedule, alpha_schedule, code_alpha, paper_alpha
from tapd.tbm import TBMOutput, prefix_targets, tbm_loss

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))


def tiny_context(**options) -> MethodContext:
    return MethodContext(protocol=TINY, dataset="fake", backbone="demo", backbone_size="small", options=dict(options))


def tiny_method(name: str = "tapd", **options):
    torch.manual_seed(0)
    return METHODS.get(name)(tiny_context(**options))


def tiny_batch(batch_size: int = 2, agents: int = 5, lanes: int = 4, seed: int = 0) -> dict:
    return random_batch(batch_size, agents=agents, lanes=lanes, points=20, t_hist=TINY.t_obs, t_fut=TINY.t_fut,
                        seed=seed)


# ---------------------------------------------------------------- α schedule
@pytest.mark.parametrize("epoch, expected", [(0, 0.0), (5, 0.5), (10, 1.0)], ids=["e=0", "e=E/2", "e=E"])
def test_paper_alpha_follows_the_cosine_formula(epoch: int, expected: float) -> None:
    assert paper_alpha(epoch, 10) == pytest.approx(expected)
    assert alpha_schedule("paper", 10)(epoch) == pytest.approx(0.5 * (1 - math.cos(epoch * math.pi / 10)))


@pytest.mark.parametrize("epoch, expected", [(0, 0.05), (5, 0.275), (10, 0.5), (40, 0.5)])
def test_code_alpha_ramps_then_stays_flat(epoch: int, expected: float) -> None:
    assert code_alpha(epoch) == pytest.approx(expected)


def test_unknown_alpha_schedule_is_refused() -> None:
    with pytest.raises(ValueError, match="choose one of"):
        alpha_schedule("linear", 10)


# ---------------------------------------------------------------- PKD
def test_pkd_teacher_side_gets_no_gradient() -> None:
    features = torch.randn(3 * 2, 4, 8, requires_grad=True)  # L=3 lengths, B=2, N=4, D=8
    mask = torch.ones(6, 4, dtype=torch.bool)
    pkd_loss(features, mask, 3).backward()
    grads = unstack(features.grad, 3)
    assert torch.count_nonzero(grads[2]) == 0  # the longest length is only ever a teacher
    assert torch.count_nonzero(grads[0]) > 0 and torch.count_nonzero(grads[1]) > 0


def test_pkd_student_gradient_comes_only_from_its_own_pair() -> None:
    features = torch.randn(2 * 1, 3, 4, requires_grad=True)
    pkd_loss(features, torch.ones(2, 3, dtype=torch.bool), 2).backward()
    expected = torch.sign(features[0] - features[1]).detach() / (3 * 4)
    torch.testing.assert_close(features.grad[0], expected)


def test_pkd_padded_agents_do_not_contribute() -> None:
    features = torch.randn(2 * 2, 5, 8)
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[:, 3:] = False  # two padded slots
    base = pkd_loss(features, mask, 2)
    noisy = features.clone()
    noisy[:, 3:] += 100.0 * torch.randn(4, 2, 8)
    torch.testing.assert_close(pkd_loss(noisy, mask, 2), base)
    # and the value is the mean over real agents of the channel-mean |diff|
    diff = (features[:2, :3] - features[2:, :3]).abs().mean(-1)
    torch.testing.assert_close(base, diff.mean())


def test_pkd_with_one_length_is_zero() -> None:
    assert float(pkd_loss(torch.randn(2, 3, 4), torch.ones(2, 3, dtype=torch.bool), 1)) == 0.0


# ---------------------------------------------------------------- OAF: one batched pass = separate passes
def test_stacked_lengths_forward_equals_separate_forwards() -> None:
    torch.manual_seed(0)
    oaf = OAF(tiny_context(), TINY.lengths).eval()
    batch = tiny_batch(2)
    with torch.no_grad():
        stacked = oaf.forward_lengths(batch)
        tokens = unstack(stacked.encoding.agent_tokens, 4)
        traj, logits = unstack(stacked.output.traj, 4), unstack(stacked.output.logits, 4)
        for i, length in enumerate(TINY.lengths):
            output, encoding = oaf(truncate_batch(batch, length, TINY), length)
            torch.testing.assert_close(traj[i], output.traj, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(logits[i], output.logits, atol=1e-4, rtol=1e-4)
            mask = encoding.agent_mask
            torch.testing.assert_close(tokens[i][mask], encoding.agent_tokens[mask], atol=1e-4, rtol=1e-4)


def test_stacked_rows_are_length_major() -> None:
    lengths = lengths_grid((2, 4), 3).reshape(-1)
    assert lengths.tolist() == [2, 2, 2, 4, 4, 4]
    batch = repeat_batch({"x": torch.arange(3), "id": ["a", "b", "c"]}, 2)
    assert batch["x"].tolist() == [0, 1, 2, 0, 1, 2] and batch["id"] == ["a", "b", "c"] * 2


def test_norm_len_uses_the_named_lengths_norms() -> None:
    torch.manual_seed(0)
    oaf = OAF(tiny_context(), TINY.lengths).eval()
    with torch.no_grad():  # make the norms of different lengths differ
        for module in oaf.modules():
            if hasattr(module, "is_length_specific") and module.is_length_specific:
                module.weight.uniform_(0.5, 1.5)
    batch = tiny_batch(2)
    with torch.no_grad():
        overridden, _ = oaf(batch, 8, norm_len=4)
        plain, _ = oaf(batch, 8)
        assert not torch.allclose(overridden.traj, plain.traj)
        for module in oaf.modules():  # copy length 4's norms into length 8's slot
            if hasattr(module, "is_length_specific") and module.is_length_specific:
                module.weight[3] = module.weight[1]
                if module.bias is not None:
                    module.bias[3] = module.bias[1]
        reference, _ = oaf(batch, 8)
    torch.testing.assert_close(overridden.traj, reference.traj)
    assert all(not m._forward_pre_hooks for m in oaf.modules())  # an argument, not hooks


# ---------------------------------------------------------------- TBM and completion
def _fake_tbm_output(batch: dict, obs_len: int, offsets: torch.Tensor | None = None) -> TBMOutput:
    """A TBM output with given (or random) offsets on a batch truncated to obs_len."""
    pos, valid = batch["agent_hist_pos"], batch["agent_hist_valid"]
    size, agents, steps, _ = pos.shape
    anchor = valid.to(torch.int8).argmax(-1)
    anchor_pos = pos.gather(2, anchor[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    if offsets is None:
        offsets = torch.randn(size, agents, 6, steps - 1, 2)
    return TBMOutput(offsets=offsets, logits=torch.randn(size, agents, offsets.shape[2]), anchor=anchor,
                     anchor_pos=anchor_pos, agent_mask=batch["agent_mask"] & valid.any(-1),
                     obs_len=torch.full((size,), obs_len, dtype=torch.long))


def test_completion_keeps_observed_steps_and_is_continuous_at_the_junction() -> None:
    batch = tiny_batch(3, agents=6)
    obs_len, steps = 4, TINY.t_obs
    start = steps - obs_len
    truncated = truncate_batch(batch, obs_len, TINY)
    output = _fake_tbm_output(truncated, obs_len)
    completed = complete_history(truncated, output, hz=10.0)
    for key in ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading", "agent_hist_valid"):
        assert torch.equal(completed[key][:, :, start:], truncated[key][:, :, start:]), key
    exists = truncated["agent_hist_valid"][:, :, start] & truncated["agent_mask"]
    assert exists.any() and (~exists).any()
    top = output.logits.argmax(-1)
    first_offset = output.offsets[torch.arange(3)[:, None], torch.arange(6)[None], top][:, :, 0]  # [B, N, 2]
    junction_gap = completed["agent_hist_pos"][:, :, start - 1] - truncated["agent_hist_pos"][:, :, start]
    # every backfilled agent (focal and others) meets its observed path at the junction: the step
    # before it is exactly the observed position plus the first predicted offset
    torch.testing.assert_close(junction_gap[exists], first_offset[exists])
    # backfilled agents are valid on the whole prefix, the others are left unfilled
    assert completed["agent_hist_valid"][:, :, :start][exists].all()
    assert torch.equal(completed["agent_hist_valid"][~exists], truncated["agent_hist_valid"][~exists])
    assert torch.equal(completed["agent_hist_pos"][~exists], truncated["agent_hist_pos"][~exists])


def test_zero_offsets_give_a_jump_free_standstill_prefix() -> None:
    batch = tiny_batch(2)
    truncated = truncate_batch(batch, 2, TINY)
    output = _fake_tbm_output(truncated, 2, offsets=torch.zeros(2, 5, 6, TINY.t_obs - 1, 2))
    completed = complete_history(truncated, output, hz=10.0)
    focal = completed["agent_hist_pos"][:, 0]
    torch.testing.assert_close(focal[:, :6], focal[:, 6:7].expand(-1, 6, -1))
    assert torch.equal(completed["agent_hist_vel"][:, 0, :5], torch.zeros(2, 5, 2))


def test_true_offsets_reconstruct_the_true_past() -> None:
    batch = tiny_batch(2, agents=6)
    obs_len, start = 4, TINY.t_obs - 4
    truncated = truncate_batch(batch, obs_len, TINY)
    probe = _fake_tbm_output(truncated, obs_len)
    targets, valid = prefix_targets(batch, probe)
    output = _fake_tbm_output(truncated, obs_len, offsets=targets.unsqueeze(2).repeat(1, 1, 6, 1, 1))
    completed = complete_history(truncated, output, hz=10.0)
    truth = batch["agent_hist_valid"][:, :, :start] & completed["agent_hist_valid"][:, :, :start]
    assert truth.any()
    torch.testing.assert_close(completed["agent_hist_pos"][:, :, :start][truth],
                               batch["agent_hist_pos"][:, :, :start][truth])
    losses = tbm_loss(output, targets, valid, 1)
    assert float(losses["reg"]) == 0.0 and float(losses["focal_reg"]) == 0.0


@pytest.mark.parametrize("obs_len", [2, 4, 6])
def test_on_derived_kinematics_the_true_past_completes_to_the_native_full_input(obs_len: int) -> None:
    """AV1-style data (velocities and headings backward differences of positions): with the true
    past as the hypothesis, the completed batch equals the untruncated one as the model sees it at
    the full length: completed steps by backward differences, the junction step's forward-difference
    substitute replaced by its backward difference, the window's first step taking the second's."""
    batch = tiny_batch(2, agents=6, seed=3)
    real = batch["agent_mask"].bool()
    batch["agent_hist_valid"] = real.unsqueeze(-1).expand_as(batch["agent_hist_valid"]).clone()
    pos = batch["agent_hist_pos"]
    vel = torch.zeros_like(pos)
    vel[:, :, 1:] = (pos[:, :, 1:] - pos[:, :, :-1]) * 10.0  # the reader: zero where no predecessor
    heading = torch.where(torch.arange(TINY.t_obs) >= 1, torch.atan2(vel[..., 1], vel[..., 0]), torch.zeros(()))
    batch["agent_hist_vel"], batch["agent_hist_heading"] = vel * real[..., None, None], heading * real[..., None]
    batch["kinematics_derived"] = torch.ones(2, dtype=torch.bool)
    native = truncate_batch(batch, TINY.t_obs, TINY)  # the full-length input (its first step takes the second's)
    truncated = truncate_batch(batch, obs_len, TINY)
    probe = _fake_tbm_output(truncated, obs_len)
    targets, _ = prefix_targets(batch, probe)
    output = _fake_tbm_output(truncated, obs_len, offsets=targets.unsqueeze(2).repeat(1, 1, 6, 1, 1))
    completed = complete_history(truncated, output, hz=10.0)
    for key in ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading"):
        torch.testing.assert_close(completed[key][real], native[key][real], msg=key)
    assert torch.equal(completed["agent_hist_valid"], native["agent_hist_valid"])
    start = TINY.t_obs - obs_len
    assert not torch.equal(truncated["agent_hist_vel"][:, :, start][real], native["agent_hist_vel"][:, :, start][real])
    measured = dict(truncated, kinematics_derived=torch.zeros(2, dtype=torch.bool))  # AV2-style: unchanged
    kept = complete_history(measured, output, hz=10.0)
    assert torch.equal(kept["agent_hist_vel"][:, :, start:], truncated["agent_hist_vel"][:, :, start:])


def test_completed_velocities_are_finite_differences() -> None:
    pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [6.0, 0.0]])
    vel = finite_difference_velocity(pos, hz=10.0)
    torch.testing.assert_close(vel[:, 0], torch.tensor([10.0, 15.0, 25.0, 30.0]))


def test_focal_backfill_copies_observed_steps_and_sorts_hypotheses() -> None:
    batch = truncate_batch(tiny_batch(2), 4, TINY)
    output = _fake_tbm_output(batch, 4)
    hyps, prob = focal_backfill(batch, output)
    assert hyps.shape == (2, 6, TINY.t_obs, 2) and prob.shape == (2, 6)
    assert torch.equal(hyps[:, :, 4:], batch["agent_hist_pos"][:, :1, 4:].expand(-1, 6, -1, -1))
    assert bool((prob[:, :-1] >= prob[:, 1:]).all())
    torch.testing.assert_close(prob.sum(-1), torch.ones(2))


# ---------------------------------------------------------------- stages and inference
def test_stage_losses_train_only_their_module() -> None:
    method = tiny_method("tapd")
    method._alpha = lambda epoch: 0.5
    batch = tiny_batch(2)
    stage1 = method.stage1_loss(batch, 0, 0)
    assert {"pred", "pkd", "alpha", "total", "pred_L2", "pred_L8"} <= set(stage1)
    torch.testing.assert_close(stage1["total"].detach(), stage1["pred"] + 0.5 * stage1["pkd"])
    torch.testing.assert_close(stage1["pred"], sum(stage1[f"pred_L{n}"] for n in TINY.lengths))
    stage1["total"].backward()
    assert all(p.grad is None for p in method.tbm.parameters())

    method.oaf.zero_grad(set_to_none=True)
    stage2 = method.stage2_loss(batch, 0, 0)
    stage2["total"].backward()
    assert all(p.grad is None for p in method.oaf.parameters())
    assert any(p.grad is not None for p in method.tbm.parameters())

    method.tbm.zero_grad(set_to_none=True)
    method.tbm.train()  # stage 3 must freeze it itself: no dropout, no running-statistics update
    before = {k: v.clone() for k, v in method.tbm.state_dict().items()}
    stage3 = method.stage3_loss(batch, 0, 0)
    assert not method.tbm.training
    assert all(torch.equal(before[k], v) for k, v in method.tbm.state_dict().items())
    assert "pkd" not in stage3 and {"pred_L2", "pred_L8"} <= set(stage3)
    stage3["total"].backward()
    assert all(p.grad is None for p in method.tbm.parameters())
    assert any(p.grad is not None for p in method.oaf.parameters())


@pytest.mark.parametrize("finetune_norm", ["observed", "full"])
def test_stage3_norm_choice_runs(finetune_norm: str) -> None:
    method = tiny_method("tapd", finetune_norm=finetune_norm)
    assert torch.isfinite(method.stage3_loss(tiny_batch(2), 0, 0)["total"])


@pytest.mark.parametrize("finetune_norm", ["observed", "full"])
def test_finetune_pkd_adds_stage_1_s_pkd_on_the_completed_inputs(finetune_norm: str) -> None:
    """The public code's stage 3 (``finetune_pkd``): mean prediction loss + α·PKD over adjacent
    lengths' encodings of the completed inputs; off by default (the paper's Stage 3 text) and then
    left out of the run's config, so the records trained before the option keep their hash."""
    method = tiny_method("tapd", finetune_norm=finetune_norm, finetune_pkd=True)
    method._alpha = alpha_schedule("paper", 10)  # set by fit()
    terms = method.stage3_loss(tiny_batch(2), 5, 0)
    preds = torch.stack([terms[f"pred_L{n}"] for n in TINY.lengths])
    assert float(terms["alpha"]) == pytest.approx(0.5) and float(terms["pkd"]) > 0
    torch.testing.assert_close(terms["total"].detach(), preds.mean() + 0.5 * terms["pkd"])
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.runner import build_method

    def options(*set_options):
        spec = RunConfig.parse(method="tapd", dataset="sim-av2", preset="smoke", set_options=list(set_options))
        return build_method(spec)[3]["options"]

    assert "finetune_pkd" not in options() and "finetune_pkd" not in options("finetune_pkd=false")
    assert options("finetune_pkd=true")["finetune_pkd"] is True


def test_tapd_ps_has_no_pkd_term_and_no_tbm() -> None:
    method = tiny_method("tapd-ps")
    assert method.tbm is None and set(method.modules()) == {"oaf"}
    assert "pkd" not in method.stage1_loss(tiny_batch(2), 0, 0)


def test_predict_backfills_below_t_obs_only() -> None:
    method = tiny_method("tapd")
    method.train_mode(False)
    batch = tiny_batch(2)
    with torch.no_grad():
        short = method.predict(truncate_batch(batch, 2, TINY), 2)
        full = method.predict(batch, 8)
    assert short.traj.shape == (2, 6, TINY.t_fut, 2) and short.backfill.shape == (2, 6, TINY.t_obs, 2)
    torch.testing.assert_close(short.prob.sum(-1), torch.ones(2))
    assert full.backfill is None
    oaf_only = tiny_method("tapd-oaf")
    oaf_only.train_mode(False)
    with torch.no_grad():
        assert oaf_only.predict(truncate_batch(batch, 2, TINY), 2).backfill is None


def test_inference_module_holds_what_the_path_uses() -> None:
    method = tiny_method("tapd")
    short, full = method.inference_module(2), method.inference_module(8)
    def count(module: torch.nn.Module) -> int:
        return sum(p.numel() for p in module.parameters())
    assert count(short) == count(method.oaf) + count(method.tbm)
    assert count(full) == count(method.oaf)


def test_train_lengths_set_the_norms_and_pkd_pairs() -> None:
    context = MethodContext(protocol=TINY, backbone_size="small", train_lengths=(4, 6, 8))
    method = METHODS.get("tapd")(context)
    notes = method.record_notes()
    assert notes["trained_lengths"] == [4, 6, 8] and notes["pkd"]["pairs"] == [[4, 6], [6, 8]]
    assert notes["tbm"]["lengths"] == [4, 6] and method.oaf.backbone.encoder.norm.lengths == (4, 6, 8)


def test_bad_options_and_lengths_are_user_errors() -> None:
    with pytest.raises(ValueError, match="finetune_norm"):
        tiny_method("tapd", finetune_norm="sometimes")
    with pytest.raises(ValueError, match="has no option"):
        tiny_method("tapd-ps", alpha_schedule="code")
    with pytest.raises(ValueError, match="TBM needs a training length below"):
        METHODS.get("tapd")(MethodContext(protocol=TINY, backbone_size="small", train_lengths=(8,)))


def test_modes_are_enums_and_the_cli_strings_still_work() -> None:
    method = tiny_method("tapd", alpha_schedule="code", length_reduction="mean", finetune_norm="full")
    assert method.options["alpha_schedule"] is AlphaSchedule.CODE and method.options["alpha_schedule"] == "code"
    assert method.options["length_reduction"] is LengthReduction.MEAN
    assert method.options["finetune_norm"] is FinetuneNorm.FULL
    notes = method.record_notes()
    assert notes["length_reduction"] == "mean" and type(notes["finetune"]["norm"]) is str
    with pytest.raises(ValueError, match="alpha_schedule=linear: choose one of paper, code"):
        tiny_method("tapd", alpha_schedule="linear")
    with pytest.raises(ValueError, match="length_reduction=median: choose one of sum, mean"):
        tiny_method("tapd-ps", length_reduction="median")
    assert float(LengthReduction.SUM.reduce(torch.tensor([1.0, 2.0]))) == 3.0
    assert float(LengthReduction.MEAN.reduce([torch.tensor(1.0), torch.tensor(2.0)])) == 1.5


def test_tbm_composes_demos_encoder_module_under_the_same_names() -> None:
    """The TBM's encoder is ``DeMoSceneEncoder`` with the short lengths' norms and a unidirectional
    agent Mamba; its state-dict names are what they were when it was a mixin (``encoder.<DeMo name>``)."""
    from lengthbench.backbones.modules.demo_encoder import DeMoSceneEncoder

    method = tiny_method("tapd")
    encoder = method.tbm.encoder
    assert type(encoder) is DeMoSceneEncoder and encoder.encoder_config.norm_lengths == (2, 4, 6)
    assert not encoder.encoder_config.agent_bimamba and encoder.norm.lengths == (2, 4, 6)
    heads = {key.split(".")[1] for key in method.tbm.state_dict() if key.startswith("encoder.")}
    assert heads == {"hist_embed_mlp", "hist_embed_mamba", "norm_f", "lane_embed", "pos_embed", "blocks", "norm",
                     "actor_type_embed", "lane_type_embed"}
    oaf_encoder = method.oaf.backbone.encoder.encoder_config
    assert (oaf_encoder.hidden, oaf_encoder.scene_blocks) == (encoder.encoder_config.hidden,
                                                               encoder.encoder_config.scene_blocks)
