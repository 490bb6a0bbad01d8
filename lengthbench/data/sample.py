"""``Sample`` and ``Batch``: the fixed-size, agent-centric tensors every backbone reads.

A Sample is a ``dict[str, Tensor]`` produced by ``lengthbench.data.features.extract_sample`` from
a ``Scene``; a Batch is the same dict with a leading batch dimension ``B`` (``collate``).
Shapes below use N = max agents, M = max lanes, P = points per lane, T_h = the protocol's t_obs
(always the **full** standard history; truncation happens later, on the batch), T_f = t_fut.

Frame: origin at the focal agent's position at the last observed step, x-axis along its
heading there. The focal agent is always slot 0.

=====================  ==================  ====================================================
key                    shape / dtype       meaning
=====================  ==================  ====================================================
agent_hist_pos         [N, T_h, 2] f32     positions (zero where invalid)
agent_hist_heading     [N, T_h]    f32     heading relative to the frame, radians
agent_hist_vel         [N, T_h, 2] f32     velocity in the frame, m/s
agent_hist_valid       [N, T_h]    bool    observed at that step
agent_fut_pos          [N, T_f, 2] f32     future positions (targets), zero where invalid
agent_fut_valid        [N, T_f]    bool    future step observed (target mask)
agent_type             [N]         i64     0 vehicle/bus, 1 pedestrian, 2 (motor)cyclist, 3 other
agent_category         [N]         i64     av2 TrackCategory code (3 = focal)
agent_mask             [N]         bool    slot holds a real agent
lane_points            [M, P, 2]   f32     resampled centerline points
lane_valid             [M, P]      bool    point inside the map radius box
lane_mask              [M]         bool    slot holds a real lane
lane_type              [M]         i64     0 VEHICLE, 1 BIKE, 2 BUS
lane_intersection      [M]         bool    lane lies in an intersection
origin                 [2]         f64     frame origin in city coordinates
theta                  []          f64     frame rotation (focal heading), radians
kinematics_derived     []          bool    velocities/headings derived from positions (AV1),
                                           not measured per step (see protocol.truncate_batch)
=====================  ==================  ====================================================

Non-tensor metadata (``scenario_id``, ``city``) is carried in a Batch as lists under the same keys.
"""

from __future__ import annotations

import os
from typing import Any, Final, Sequence

import torch

__all__ = ["TENSOR_KEYS", "META_KEYS", "AGENT_TYPE_IDS", "LANE_TYPE_IDS", "collate", "cut_slots", "batch_size",
           "to_device", "loader_options"]

TENSOR_KEYS: Final = (
    "agent_hist_pos", "agent_hist_heading", "agent_hist_vel", "agent_hist_valid",
    "agent_fut_pos", "agent_fut_valid", "agent_type", "agent_category", "agent_mask",
    "lane_points", "lane_valid", "lane_mask", "lane_type", "lane_intersection",
    "origin", "theta", "kinematics_derived",
)
META_KEYS: Final = ("scenario_id", "city")

# DeMo's combined actor type: vehicle/bus=0, pedestrian=1, motorcyclist/cyclist=2, other=3.
AGENT_TYPE_IDS: Final = {
    "vehicle": 0, "bus": 0, "pedestrian": 1, "motorcyclist": 2, "cyclist": 2,
    "static": 3, "background": 3, "construction": 3, "riderless_bicycle": 3, "unknown": 3,
}
LANE_TYPE_IDS: Final = {"VEHICLE": 0, "BIKE": 1, "BUS": 2}

Batch = dict


def collate(samples: Sequence[dict], crop: bool = True) -> dict:
    """Stack Samples into a Batch (tensors gain a leading ``B``; metadata becomes lists).

    With ``crop`` (the default) the agent and lane dimensions are cut to the largest number of
    real agents / lanes in the batch, as DeMo's per-batch padding does. Samples keep real slots
    first, so only padding is removed; every backbone masks padding, so results do not change,
    only the cost (the built-in scenes use about a third of their slots).
    """
    if not samples:
        raise ValueError("collate: no samples")
    batch: dict = {}
    for key in TENSOR_KEYS:
        batch[key] = torch.stack([s[key] for s in samples])
    if crop:
        agents = max(int(batch["agent_mask"].sum(dim=1).max()), 1)
        lanes = max(int(batch["lane_mask"].sum(dim=1).max()), 1)
        batch = cut_slots(batch, agents, lanes)
    for key in META_KEYS:
        batch[key] = [s.get(key, "") for s in samples]
    return batch


def cut_slots(batch: dict, agents: int | None, lanes: int | None) -> dict:
    """``batch`` with its first ``agents`` agent slots and first ``lanes`` lane slots (None keeps
    all): every ``agent_*`` tensor ``[B, N, …]`` → ``[B, agents, …]``, every ``lane_*`` one
    ``[B, M, …]`` → ``[B, lanes, …]``; other entries as they are. Slots are sorted (focal first,
    then by distance), so the first ones are the nearest."""
    out = dict(batch)
    for key, value in batch.items():
        if key.startswith("agent_") and isinstance(value, torch.Tensor):
            out[key] = value[:, :agents]
        elif key.startswith("lane_") and isinstance(value, torch.Tensor):
            out[key] = value[:, :lanes]
    return out


def batch_size(batch: dict) -> int:
    return int(batch["agent_hist_pos"].shape[0])


def to_device(batch: dict, device: torch.device | str) -> dict:
    """Move every tensor of a Batch to ``device`` (metadata untouched)."""
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


LOADER_WORKERS_ENV: Final = "LENGTHBENCH_LOADER_WORKERS"


def loader_options(device: torch.device | str) -> dict[str, Any]:
    """``DataLoader`` settings for batches bound to ``device``.

    On CUDA, batches are collated by 2 worker processes (``LENGTHBENCH_LOADER_WORKERS`` overrides)
    into pinned memory, so the host prepares the next batch while the GPU computes and
    ``to_device``'s ``non_blocking`` copies really overlap. On the CPU collating in the training
    process is cheaper than handing batches between processes, so 0 workers unless overridden."""
    device = torch.device(device)
    default = 2 if device.type == "cuda" else 0
    raw = os.environ.get(LOADER_WORKERS_ENV, "")
    try:
        workers = int(raw) if raw.strip() else default
    except ValueError:
        raise ValueError(f"{LOADER_WORKERS_ENV}={raw!r}: give a whole number of loader processes (0: none)") from None
    if workers < 0:
        raise ValueError(f"{LOADER_WORKERS_ENV}={raw!r}: give 0 or more loader processes")
    return {"num_workers": workers, "pin_memory": device.type == "cuda"}

