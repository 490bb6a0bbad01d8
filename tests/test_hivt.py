"""HiVT backbone: sizes, outputs, attention maps, loss, masking equals truncation, rotation invariance."""

from __future__ import annotations

import math

import pytest
import torch
from helpers_batch import (
    OUTPUT_FIELDS,
    assert_outputs_close,
    check_lane_encoding_reuse,
    check_masking_equals_truncation,
    random_batch,
    select_samples,
    slice_history,
)

from lengthbench.backbones import HIVT_CONFIGS, HiVT, build_hivt
from lengthbench.backbones.base import DecoderOutput
from lengthbench.backbones.layers.hivt_temporal import temporal_attention_mask
from lengthbench.backbones.layers.norms import LengthNorm

LENGTHS = (10, 20, 30, 40, 50)
HIVT64_PAPER_PARAMS = 662_000  # HiVT paper, Table "HiVT-64: 662K"


pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------- sizes
def released_hivt_params(d: int, t_hist: int = 20, t_fut: int = 30, modes: int = 6, temporal: int = 4,
                         global_layers: int = 3) -> int:
    """Parameters of ZikangZhou/HiVT's released model (models/*.py), counted from its module definitions."""
    lin = lambda a, b: a * b + b  # noqa: E731
    ln = 2 * d
    single = lin(2, d) + ln + lin(d, d) + ln + lin(d, d) + ln
    multi = 2 * (lin(2, d) + ln + lin(d, d)) + ln + lin(d, d) + ln
    ffn = lin(d, 4 * d) + lin(4 * d, d)
    aa = single + multi + 7 * lin(d, d) + 2 * ln + ffn + t_hist * d
    temporal_layer = (3 * d * d + 3 * d) + lin(d, d) + ffn + 2 * ln
    temporal_enc = temporal * temporal_layer + ln + t_hist * d + d + (t_hist + 1) * d  # padding, cls, pos tokens
    al = multi + 7 * lin(d, d) + 2 * ln + ffn + (2 + 3 + 2) * d
    glob = multi + global_layers * (9 * lin(d, d) + 2 * ln + ffn) + ln + lin(d, modes * d)
    decoder = (lin(2 * d, d) + ln) + 2 * (lin(d, d) + ln + lin(d, 2 * t_fut)) + (
        lin(2 * d, d) + ln + lin(d, d) + ln + lin(d, 1))
    return aa + temporal_enc + al + glob + decoder


@pytest.mark.parametrize("size, dim", [("paper", 64), ("paper128", 128)])
def test_paper_sizes_match_hivt(size: str, dim: int) -> None:
    model = build_hivt(size, t_fut=30, t_hist=20)  # HiVT's AV1 setting
    ours = sum(p.numel() for p in model.parameters())
    # Ours = the released model minus its padding token [20, D] (masked steps are no-ops here) and
    # two lane-category rows (lane type 3 + intersection 2 instead of AV1's 2 + 3 + 2).
    assert ours == released_hivt_params(dim) - 20 * dim - 2 * dim
    print(f"\nHiVT {size} (AV1, t_hist 20): {ours:,} parameters; released code {released_hivt_params(dim):,}")
    if size == "paper":
        assert ours == 651_961
        assert abs(ours - HIVT64_PAPER_PARAMS) / HIVT64_PAPER_PARAMS < 0.02  # paper: "662K"
    assert model.config.loc_scale == 1.0  # HiVT's parameterisation; only ``small`` rescales its locations
    assert build_hivt("paper").config.hidden == 64 and build_hivt("small").config.hidden == 32


def test_registered_as_hivt() -> None:
    from lengthbench.core.registry import BACKBONES

    assert BACKBONES.get("hivt") is build_hivt
    model = BACKBONES.get("hivt")("small", t_fut=30, norm_lengths=(5, 10, 15, 20))
    assert model.t_fut == 30 and model.config.norm_lengths == (5, 10, 15, 20)
    with pytest.raises(ValueError, match="unknown HiVT size"):
        build_hivt("huge")


@pytest.fixture(scope="module")
def small_model() -> HiVT:
    torch.manual_seed(0)
    return build_hivt("small", norm_lengths=LENGTHS).eval()


# ---------------------------------------------------------------- outputs
def test_output_shapes_and_attention(small_model) -> None:
    batch = random_batch()
    with torch.no_grad():
        out = small_model(batch, 30, return_attention=True)
    assert isinstance(out, DecoderOutput)
    assert out.traj.shape == out.mode_traj.shape == out.scale.shape == (3, 6, 60, 2)
    assert out.logits.shape == (3, 6) and out.dense_traj.shape == (3, 60, 2)
    assert out.others_traj.shape == (3, 7, 60, 2) and out.mode_tokens.shape == (3, 6, 32)
    assert (out.scale > 0).all() and torch.allclose(out.prob.sum(-1), torch.ones(3))
    cfg = small_model.config
    assert len(out.attention) == 1 + cfg.num_global_layers
    assert all(a.shape == (3, cfg.num_heads, 8, 8 + 12) for a in out.attention)
    lane_map, *global_maps = out.attention
    sums = lane_map.sum(-1)  # agents observed now with a lane in range: a distribution over lanes
    assert torch.allclose(sums[sums > 0], torch.ones_like(sums[sums > 0]), atol=1e-5)
    assert lane_map[..., :8].abs().max() == 0 and lane_map[..., -2:].abs().max() == 0  # no agents, no padded lanes
    for attn in global_maps:
        assert attn[..., 8:].abs().max() == 0  # global interaction reads agents only
        assert torch.allclose(attn[:, :, 0].sum(-1), torch.ones(3, cfg.num_heads), atol=1e-5)  # the focal queries
        assert attn[..., 2].abs().max() == 0 and attn[..., 7].abs().max() == 0  # agent 2 gone by now, slot 7 padding
    assert small_model(batch, 30).attention is None


def test_encoding_fields(small_model) -> None:
    batch = random_batch()
    with torch.no_grad():
        enc = small_model.encode(batch, torch.tensor([50, 5, 1]))
    assert enc.agent_tokens.shape == enc.agent_history.shape == (3, 8, 32)
    assert enc.lane_tokens.shape == (3, 12, 32) and enc.focal.shape == (3, 32)
    assert enc.obs_len.tolist() == [50, 5, 1]
    assert enc.agent_mask[:, 0].all() and not enc.agent_mask[:, -1].any()
    assert not enc.lane_mask[:, -2:].any()
    assert (enc.agent_history[~enc.agent_mask] == 0).all()


def test_lane_encoding_can_be_reused(small_model) -> None:
    check_lane_encoding_reuse(small_model)


# ---------------------------------------------------------------- masking equals truncation
@pytest.mark.parametrize("trim", [True, False], ids=["trimmed", "all-steps-masked"])
@pytest.mark.parametrize("obs_len", [1, 2, 3, 7, 10, 24, 49, 50])
def test_masking_equals_truncation(small_model, obs_len, trim, monkeypatch) -> None:
    """``trim=False`` keeps every hidden step in the tensors, so the masks alone must hide them."""
    monkeypatch.setattr(small_model, "trim_hidden_steps", trim)
    check_masking_equals_truncation(small_model, obs_len)


def test_mixed_length_batch_equals_separate_forwards(small_model) -> None:
    batch = random_batch(seed=11)
    lengths = torch.tensor([3, 50, 18])
    with torch.no_grad():
        mixed = small_model(batch, lengths, return_attention=True)
        for i, length in enumerate(lengths.tolist()):
            alone = small_model(slice_history(select_samples(batch, [i]), length), length, return_attention=True)
            for name in OUTPUT_FIELDS:
                torch.testing.assert_close(getattr(mixed, name)[i:i + 1], getattr(alone, name), atol=1e-5,
                                           rtol=1e-5, msg=name)
            for a, b in zip(mixed.attention, alone.attention, strict=True):
                torch.testing.assert_close(a[i:i + 1], b, atol=1e-6, rtol=1e-5)


def test_temporal_mask_hides_masked_steps_and_never_empties_a_row() -> None:
    valid = torch.tensor([[False, True, False, True]])
    blocked = temporal_attention_mask(valid)[0]  # [5, 5], True = not allowed
    allowed = ~blocked
    assert allowed[4].tolist() == [False, True, False, True, True]  # [CLS] reads the valid steps and itself
    assert allowed[3].tolist() == [False, True, False, True, False]  # causal, valid keys only
    assert allowed[2].tolist() == [False, True, True, False, False]  # a masked query may read itself
    assert allowed.any(dim=-1).all()


def test_fully_masked_agents_give_finite_outputs_and_gradients() -> None:
    torch.manual_seed(0)
    model = build_hivt("small", norm_lengths=LENGTHS).train()
    batch = random_batch(seed=4)
    batch["agent_hist_valid"][:, 4] = False  # a real agent never observed
    batch["agent_hist_valid"][1, 0] = False  # sample 1: even the focal agent
    for key in ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading"):
        batch[key] = batch[key] * batch["agent_hist_valid"].reshape(*batch["agent_hist_valid"].shape,
                                                                   *([1] * (batch[key].dim() - 3)))
    out = model(batch, torch.tensor([1, 20, 50]), return_attention=True)
    for name in OUTPUT_FIELDS:
        assert torch.isfinite(getattr(out, name)).all(), name
    assert all(torch.isfinite(a).all() for a in out.attention)
    terms = model.loss(batch, out)
    terms["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# ---------------------------------------------------------------- loss
def test_loss_terms_and_backward() -> None:
    torch.manual_seed(0)
    model = build_hivt("small").train()
    batch = random_batch()
    terms = model.loss(batch, model(batch, torch.tensor([50, 20, 10])))
    assert set(terms) == {"final_laplace", "final_cls", "others_reg", "total"}
    assert all(torch.isfinite(v) for v in terms.values())
    torch.testing.assert_close(terms["total"], terms["final_laplace"] + terms["final_cls"] + terms["others_reg"])
    terms["total"].backward()
    assert not [n for n, p in model.named_parameters() if p.grad is None]


def test_loss_is_hivts_laplace_nll_and_soft_cross_entropy() -> None:
    """A hand-made output: one mode hits the target, so the NLL and soft targets are known."""
    model = build_hivt("small", t_fut=4)
    batch = random_batch(batch_size=1, t_fut=4)
    target = batch["agent_fut_pos"][0, 0]
    traj = target.expand(6, 4, 2).clone()
    traj[1:] += torch.arange(1, 6).view(5, 1, 1).float()  # mode k is off by k·√2 m at every step
    scale = torch.full((1, 6, 4, 2), 2.0)
    logits = torch.zeros(1, 6)
    out = DecoderOutput(traj=traj[None], logits=logits, scale=scale, mode_traj=traj[None], mode_logits=logits,
                        mode_scale=scale, dense_traj=traj[None, 0], others_traj=torch.zeros(1, 7, 4, 2))
    terms = model.loss(batch, out)
    torch.testing.assert_close(terms["final_laplace"], torch.log(torch.tensor(4.0)))  # log(2b), zero error
    soft = torch.softmax(-torch.arange(6).float() * math.sqrt(2.0), dim=0)  # ΣL2 / #steps = k·√2
    torch.testing.assert_close(terms["final_cls"], -(soft * torch.log(torch.full((6,), 1 / 6))).sum())


def test_other_agents_without_targets_do_not_count() -> None:
    torch.manual_seed(0)
    model = build_hivt("small").eval()
    batch = random_batch()
    with torch.no_grad():
        out = model(batch, 50)
        base = model.loss(batch, out)["others_reg"]
        out.others_traj[:, -1] += 1e3  # padding slot: no target
        out.others_traj[:, 1] += 1e3  # agent 2: not observed at the current step
        assert model.loss(batch, out)["others_reg"] == base


def test_loss_decreases_on_a_tiny_batch() -> None:
    torch.manual_seed(0)
    model = build_hivt("small", t_fut=12).train()
    batch = random_batch(batch_size=2, agents=5, lanes=6, t_hist=20, t_fut=12, seed=3)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    values = []
    for _ in range(12):
        terms = model.loss(batch, model(batch, 20))
        optimizer.zero_grad()
        terms["total"].backward()
        optimizer.step()
        values.append(float(terms["total"].detach()))
    assert values[-1] < 0.7 * values[0], values


# ---------------------------------------------------------------- invariances and norms
def _rotate_scene(batch: dict, angle: float, shift: tuple[float, float]) -> dict:
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]])
    off = torch.tensor(shift)
    out = dict(batch)
    hist_valid = batch["agent_hist_valid"].unsqueeze(-1)
    out["agent_hist_pos"] = (batch["agent_hist_pos"] @ rot.T + off) * hist_valid
    out["agent_hist_vel"] = batch["agent_hist_vel"] @ rot.T
    out["agent_hist_heading"] = (batch["agent_hist_heading"] + angle) * batch["agent_hist_valid"]
    out["agent_fut_pos"] = (batch["agent_fut_pos"] @ rot.T + off) * batch["agent_fut_valid"].unsqueeze(-1)
    out["lane_points"] = (batch["lane_points"] @ rot.T + off) * batch["lane_valid"].unsqueeze(-1)
    return out


def test_predictions_are_rotation_and_translation_invariant(small_model) -> None:
    """HiVT's local frames: rotating and shifting the whole scene rotates and shifts the predictions."""
    batch = random_batch(seed=7)
    angle, shift = 0.7, (3.0, -5.0)
    moved = _rotate_scene(batch, angle, shift)
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]])
    with torch.no_grad():
        a, b = small_model(batch, 12), small_model(moved, 12)
    torch.testing.assert_close(b.logits, a.logits, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.traj, a.traj @ rot.T + torch.tensor(shift), atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(b.scale, a.scale, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.others_traj, a.others_traj @ rot.T, atol=1e-3, rtol=1e-4)


def test_length_norms_sit_in_the_history_dependent_parts() -> None:
    model = build_hivt("small", norm_lengths=LENGTHS)
    specific = {name for name, m in model.named_modules() if isinstance(m, LengthNorm) and m.is_length_specific}
    assert "local_encoder.temporal_encoder.norm" in specific
    assert {f"local_encoder.temporal_encoder.layers.{i}.norm{j}" for i in range(2) for j in (1, 2)} <= specific
    assert {"local_encoder.al_layer.norm1", "global_interactor.norm"} <= specific
    assert not any(n.startswith(("decoder", "local_encoder.aa_layer")) for n in specific)
    assert build_hivt("small", norm_lengths=(20,)).local_encoder.temporal_encoder.norm.weight.shape == (32,)


def test_length_specific_model_with_copied_norms_equals_the_shared_one() -> None:
    torch.manual_seed(0)
    shared = build_hivt("small").eval()
    specific = build_hivt("small", norm_lengths=LENGTHS).eval()
    state = {}
    for key, value in shared.state_dict().items():
        target = specific.state_dict()[key]
        state[key] = value.unsqueeze(0).expand_as(target).clone() if target.dim() == value.dim() + 1 else value
    specific.load_state_dict(state)
    batch = random_batch(seed=2)
    lengths = torch.tensor([50, 13, 2])
    with torch.no_grad():
        assert_outputs_close(shared(batch, lengths), specific(batch, lengths))


@pytest.mark.parametrize("bad", [0, 51, torch.tensor([1, 2]), 2.5], ids=["zero", "too-long", "wrong-size", "float"])
def test_impossible_lengths_are_refused(small_model, bad) -> None:
    with pytest.raises(ValueError):
        small_model.encode(random_batch(), bad)


def test_history_longer_than_the_positional_table_is_refused() -> None:
    model = build_hivt("small", t_hist=20)
    with pytest.raises(ValueError, match="at most 20 history steps"):
        model.encode(random_batch(), 30)
    assert HIVT_CONFIGS["small"].t_hist == 50


def test_methods_build_hivt_with_the_protocols_history_length(tiny_backbones) -> None:
    """On AV1 the positional table has 20 (+ [CLS]) rows, not AV2's 50: no parameter no input reaches."""
    from lengthbench.core.method import MethodContext, build_backbone
    from lengthbench.core.protocol import AV1, AV2

    for protocol in (AV1, AV2):
        backbone = build_backbone(MethodContext(protocol=protocol, dataset=f"sim-{protocol.name}", backbone="hivt",
                                                backbone_size="tiny"))
        assert backbone.config.t_hist == protocol.t_obs
