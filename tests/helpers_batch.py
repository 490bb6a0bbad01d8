"""Random Batches with the keys of ``lengthbench.data.sample`` for backbone tests."""

from __future__ import annotations

import math

import torch

__all__ = ["random_batch", "slice_history", "select_samples"]


def random_batch(batch_size: int = 3, agents: int = 8, lanes: int = 12, points: int = 20, t_hist: int = 50,
                 t_fut: int = 60, seed: int = 0) -> dict:
    """A Batch of plausible random scenes (agent-centric: focal at the origin at the last step).

    Per sample: the focal agent (slot 0) is valid everywhere; some agents appear mid-history, one
    disappears before the last step, the last agent slot and the last lane slots are padding, and
    some lane points are invalid.
    """
    g = torch.Generator().manual_seed(seed)
    B, N, M, P, T = batch_size, agents, lanes, points, t_hist
    heading = torch.rand(B, N, 1, generator=g) * 2 * math.pi - math.pi
    speed = torch.rand(B, N, 1, generator=g) * 10
    turn = (torch.rand(B, N, 1, generator=g) - 0.5) * 0.02
    steps = torch.arange(T + t_fut, dtype=torch.float32).view(1, 1, -1)
    ang = heading + turn * steps
    vel = torch.stack([ang.cos(), ang.sin()], -1) * speed.unsqueeze(-1) + 0.3 * torch.randn(B, N, T + t_fut, 2,
                                                                                            generator=g)
    pos = torch.cumsum(vel * 0.1, dim=2)
    start = torch.randn(B, N, 1, 2, generator=g) * 30
    start[:, 0] = 0
    pos = pos - pos[:, :, T - 1: T] + start  # agents at `start` at the last observed step, focal at 0
    ang[:, 0] = ang[:, 0] - ang[:, 0, T - 1: T]

    first = torch.randint(0, T, (B, N), generator=g)
    first[:, 0] = 0
    first[:, 1] = 0
    valid = torch.arange(T + t_fut).view(1, 1, -1) >= first.unsqueeze(-1)
    valid[:, 2, T - 3:] = False  # leaves before the last observed step
    valid[:, 3, T + 20:] = False  # future partly unobserved
    agent_mask = torch.ones(B, N, dtype=torch.bool)
    agent_mask[:, -1] = False
    valid[:, -1] = False

    pos = pos * valid.unsqueeze(-1)
    lane_start = torch.randn(B, M, 1, 2, generator=g) * 40
    lane_dir = torch.randn(B, M, 1, 2, generator=g)
    lane_dir = lane_dir / lane_dir.norm(dim=-1, keepdim=True)
    lane_points = lane_start + lane_dir * torch.arange(P, dtype=torch.float32).view(1, 1, -1, 1) * 2.0
    lane_points = lane_points + 0.2 * torch.randn(B, M, P, 2, generator=g)
    lane_valid = torch.rand(B, M, P, generator=g) > 0.1
    lane_mask = torch.ones(B, M, dtype=torch.bool)
    lane_mask[:, -2:] = False
    lane_valid[:, -2:] = False
    lane_points = lane_points * lane_mask[..., None, None]

    return {
        "agent_hist_pos": pos[:, :, :T].contiguous(),
        "agent_hist_heading": (ang[:, :, :T] * valid[:, :, :T]).contiguous(),
        "agent_hist_vel": (vel[:, :, :T] * valid[:, :, :T, None]).contiguous(),
        "agent_hist_valid": valid[:, :, :T].contiguous(),
        "agent_fut_pos": pos[:, :, T:].contiguous(),
        "agent_fut_valid": valid[:, :, T:].contiguous(),
        "agent_type": torch.randint(0, 4, (B, N), generator=g),
        "agent_category": torch.full((B, N), 1, dtype=torch.long),
        "agent_mask": agent_mask,
        "lane_points": lane_points,
        "lane_valid": lane_valid,
        "lane_mask": lane_mask,
        "lane_type": torch.randint(0, 3, (B, M), generator=g),
        "lane_intersection": torch.zeros(B, M, dtype=torch.bool),
        "origin": torch.zeros(B, 2, dtype=torch.float64),
        "theta": torch.zeros(B, dtype=torch.float64),
        "kinematics_derived": torch.zeros(B, dtype=torch.bool),
        "scenario_id": [f"scene-{i}" for i in range(B)],
        "city": ["sim"] * B,
    }


def slice_history(batch: dict, obs_len: int) -> dict:
    """The batch with its history tensors physically cut to the newest ``obs_len`` steps."""
    out = dict(batch)
    for key in ("agent_hist_pos", "agent_hist_heading", "agent_hist_vel", "agent_hist_valid"):
        out[key] = batch[key][:, :, -obs_len:].contiguous()
    return out


def select_samples(batch: dict, index) -> dict:
    """The sub-batch of the given sample indices (tensors and metadata lists)."""
    idx = torch.as_tensor(index).view(-1)
    return {k: (v[idx] if isinstance(v, torch.Tensor) else [v[int(i)] for i in idx]) for k, v in batch.items()}


OUTPUT_FIELDS = ("traj", "logits", "scale", "mode_traj", "mode_logits", "mode_scale", "dense_traj", "others_traj")


def assert_outputs_close(a, b, atol: float = 1e-5) -> None:
    """Two ``DecoderOutput``s agree on every prediction field."""
    for name in OUTPUT_FIELDS:
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=atol, rtol=1e-5, msg=name)


def check_lane_encoding_reuse(model) -> None:
    """Encoding with a precomputed lane encoding equals encoding from scratch."""
    batch = random_batch()
    with torch.no_grad():
        lanes = model.encode_lanes(batch)
        for length in (50, 7):
            a = model.encode(batch, length, lanes=lanes).agent_tokens
            torch.testing.assert_close(a, model.encode(batch, length).agent_tokens)


def check_masking_equals_truncation(model, obs_len: int) -> None:
    """A batch masked to ``obs_len`` (``truncate``) encodes and decodes exactly like the batch whose
    history was physically cut to ``obs_len`` steps."""
    batch = random_batch(seed=obs_len)
    with torch.no_grad():
        masked_enc = model.encode(batch, obs_len)
        cut_enc = model.encode(slice_history(batch, obs_len), obs_len)
        torch.testing.assert_close(masked_enc.agent_tokens, cut_enc.agent_tokens, atol=1e-5, rtol=1e-5)
        assert torch.equal(masked_enc.agent_mask, cut_enc.agent_mask)
        assert_outputs_close(model.decode(masked_enc), model.decode(cut_enc))

