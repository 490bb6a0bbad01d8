"""Truncation protocols and the one truncation function."""

from __future__ import annotations

import pytest
import torch

from lengthbench.core.protocol import (
    AV1,
    AV2,
    TruncationProtocol,
    get_protocol,
    keep_mask,
    parse_lengths,
    truncate,
    truncate_batch,
)


def test_protocol_constants() -> None:
    assert (AV2.hz, AV2.step, AV2.t_obs, AV2.t_fut, AV2.lengths) == (10, 10, 50, 60, (10, 20, 30, 40, 50))
    assert (AV1.hz, AV1.step, AV1.t_obs, AV1.t_fut, AV1.lengths) == (10, 5, 20, 30, (5, 10, 15, 20))
    assert get_protocol("sim-av2") is AV2 and get_protocol("av1") is AV1
    with pytest.raises(ValueError, match="choose one of"):
        get_protocol("nuscenes")


def test_protocol_validates_itself() -> None:
    with pytest.raises(ValueError, match="1..20"):
        TruncationProtocol("x", hz=10, step=5, t_obs=20, t_fut=30, lengths=(5, 25))
    with pytest.raises(ValueError, match="ascending"):
        TruncationProtocol("x", hz=10, step=5, t_obs=20, t_fut=30, lengths=(10, 5))


def _history(batch=2, agents=3, steps=50):
    history = torch.randn(batch, agents, steps, 2) + 1.0
    valid = torch.rand(batch, agents, steps) > 0.2
    return history, valid


@pytest.mark.parametrize("obs_len", [0, 51, -3], ids=lambda n: f"obs_len={n}")
def test_truncate_rejects_impossible_lengths(obs_len: int) -> None:
    history, valid = _history()
    with pytest.raises(ValueError, match=r"1\.\.50"):
        truncate(history, valid, obs_len, AV2)


def test_truncate_full_length_changes_nothing() -> None:
    history, valid = _history()
    new_history, new_valid = truncate(history, valid, AV2.t_obs, AV2)
    assert torch.equal(new_history, history) and torch.equal(new_valid, valid)


@pytest.mark.parametrize("obs_len", [1, 10, 33, 49])
def test_truncate_keeps_exactly_the_newest_steps(obs_len: int) -> None:
    history, valid = _history()
    new_history, new_valid = truncate(history, valid, obs_len, AV2)
    hidden = slice(0, 50 - obs_len)
    assert not new_valid[:, :, hidden].any()
    assert (new_history[:, :, hidden] == 0).all()
    assert torch.equal(new_history[:, :, 50 - obs_len:], history[:, :, 50 - obs_len:])
    assert torch.equal(new_valid[:, :, 50 - obs_len:], valid[:, :, 50 - obs_len:])


def test_truncate_per_sample_lengths_equal_separate_calls() -> None:
    history, valid = _history(batch=3)
    lengths = torch.tensor([5, 50, 20])
    stacked, stacked_valid = truncate(history, valid, lengths, AV2)
    for b, n in enumerate(lengths.tolist()):
        single, single_valid = truncate(history[b:b + 1], valid[b:b + 1], n, AV2)
        assert torch.equal(stacked[b:b + 1], single) and torch.equal(stacked_valid[b:b + 1], single_valid)
    with pytest.raises(ValueError, match="impossible"):
        truncate(history, valid, torch.tensor([0, 10, 10]), AV2)


def test_truncate_batch_masks_every_history_key() -> None:
    history, valid = _history()
    batch = {"agent_hist_pos": history, "agent_hist_vel": history * 2, "agent_hist_heading": history[..., 0],
             "agent_hist_valid": valid, "agent_fut_pos": torch.ones(2, 3, 60, 2)}
    out = truncate_batch(batch, 10, AV2)
    assert (out["agent_hist_heading"][:, :, :40] == 0).all() and (out["agent_hist_vel"][:, :, :40] == 0).all()
    assert out["agent_fut_pos"] is batch["agent_fut_pos"]
    assert batch["agent_hist_valid"][:, :, :40].any(), "input batch must not be modified"


def test_keep_mask_shapes() -> None:
    assert keep_mask(2, 4, batch_size=1).tolist() == [[False, False, True, True]]
    assert keep_mask(torch.tensor([1, 4]), 4).tolist() == [[False, False, False, True], [True] * 4]


@pytest.mark.parametrize(
    "text, expected",
    [("10,20", (10, 20)), ("1-3", (1, 2, 3)), ("20, 10,10", (10, 20)), ("48-50,1", (1, 48, 49, 50))],
)
def test_parse_lengths(text: str, expected: tuple) -> None:
    assert parse_lengths(text, AV2) == expected


@pytest.mark.parametrize("text", ["0", "-5", "2.5", "51", "abc", "", "30-10"])
def test_parse_lengths_rejects(text: str) -> None:
    with pytest.raises(ValueError):
        parse_lengths(text, AV2)


def _derived_batch(derived: bool) -> dict:
    valid = torch.tensor([[[True, True, True, False, True, True]]])  # [B=1, N=1, T=6]
    vel = torch.arange(1.0, 7.0).view(1, 1, 6, 1).repeat(1, 1, 1, 2) * valid.unsqueeze(-1)
    heading = torch.arange(1.0, 7.0).view(1, 1, 6) / 10 * valid
    return {"agent_hist_pos": vel.clone(), "agent_hist_vel": vel, "agent_hist_heading": heading,
            "agent_hist_valid": valid, "kinematics_derived": torch.tensor([derived])}


@pytest.mark.parametrize("obs_len, expected", [
    (6, [2, 2, 3, 0, 6, 6]),  # step 0: no predecessor → step 1's; step 4 after the gap → step 5's
    (4, [0, 0, 0, 0, 6, 6]),  # oldest visible step 2: its successor 3 is unobserved → zero
    (3, [0, 0, 0, 0, 6, 6]),
    (2, [0, 0, 0, 0, 6, 6]),  # step 4 is the oldest visible one: step 5's values
], ids=["full", "oldest-before-gap", "gap-is-oldest", "two-steps"])
def test_derived_kinematics_take_the_next_visible_step_where_the_previous_is_hidden(obs_len, expected) -> None:
    out = truncate_batch(_derived_batch(True), obs_len)
    assert out["agent_hist_vel"][0, 0, :, 0].tolist() == expected
    assert out["agent_hist_heading"][0, 0].tolist() == pytest.approx([v / 10 for v in expected])
    again = truncate_batch(out, obs_len)  # idempotent: truncating twice changes nothing
    assert torch.equal(again["agent_hist_vel"], out["agent_hist_vel"])


def test_measured_kinematics_are_only_masked() -> None:
    out = truncate_batch(_derived_batch(False), 4)
    assert out["agent_hist_vel"][0, 0, :, 0].tolist() == [0, 0, 3, 0, 5, 6]
