"""Several observation lengths of one window in one batch (TaPD's "all lengths in one pass").

A Batch of B windows is repeated L times along the batch dimension, **length-major**: rows
``l·B … l·B + B − 1`` hold all B windows at the l-th length. Every copy has the same end time
(the sample's last observed step), so row ``l·B + b`` at length τ_l and row ``(l+1)·B + b`` at
τ_{l+1} are the adjacent-length pair of one window that PKD aligns.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from lengthbench.backbones.base import LaneEncoding

__all__ = ["repeat_batch", "repeat_lanes", "stacked_lengths", "unstack"]


def repeat_batch(batch: dict, times: int) -> dict:
    """The Batch repeated ``times`` times along B (tensors ``[B, …] → [times·B, …]``; lists too)."""
    if times == 1:
        return dict(batch)
    out: dict = {}
    for key, value in batch.items():
        if isinstance(value, Tensor):
            out[key] = value.repeat(times, *([1] * (value.dim() - 1))) if value.dim() else value
        elif isinstance(value, list):
            out[key] = value * times
        else:
            out[key] = value
    return out


def repeat_lanes(lanes: LaneEncoding, times: int) -> LaneEncoding:
    """A lane encoding computed once per window, shared by its ``times`` length copies."""
    if times == 1:
        return lanes
    return LaneEncoding(tokens=lanes.tokens.repeat(times, 1, 1), mask=lanes.mask.repeat(times, 1))


def stacked_lengths(lengths: Sequence[int], batch_size: int, device: torch.device) -> Tensor:
    """``[L·B]`` long: each length repeated B times, length-major (matches ``repeat_batch``)."""
    return torch.tensor(list(lengths), dtype=torch.long, device=device).repeat_interleave(batch_size)


def unstack(x: Tensor, num_lengths: int) -> Tensor:
    """``[L·B, …] → [L, B, …]`` (inverse of the length-major stacking)."""
    return x.view(num_lengths, x.shape[0] // num_lengths, *x.shape[1:])
