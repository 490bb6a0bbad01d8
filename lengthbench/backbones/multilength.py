"""Several observation lengths of the same windows in one batch.

Methods that train on many lengths at once (TaPD's OAF/TBM, FLN, DTO, CLLS) repeat a Batch of
B full-history windows V times along the batch dimension, **view-major**: rows
``v·B … v·B + B − 1`` hold all B windows in view ``v``. Every copy ends at the same time (the
sample's last observed step), so row ``v·B + b`` and row ``w·B + b`` are two views of one window
with the same agent slots — what feature distillation between lengths aligns. Because masking
equals truncation in every backbone, one pass over the stacked batch equals one pass per view.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from lengthbench.backbones.base import LaneEncoding
from lengthbench.core.protocol import TruncationProtocol, truncate_batch

__all__ = ["lengths_grid", "repeat_batch", "repeat_lanes", "truncated_views", "unstack"]


def lengths_grid(lengths: Sequence[int], batch_size: int, device: torch.device | None = None) -> Tensor:
    """``[V, B]`` long: view ``v`` gives every sample the length ``lengths[v]``."""
    values = torch.tensor([int(v) for v in lengths], dtype=torch.long, device=device)
    return values.view(-1, 1).expand(-1, batch_size).contiguous()


def repeat_batch(batch: dict, times: int) -> dict:
    """The Batch repeated ``times`` times along B (tensors ``[B, …] → [times·B, …]``; lists too)."""
    if times == 1:
        return dict(batch)
    out: dict = {}
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.dim():
            out[key] = value.repeat(times, *([1] * (value.dim() - 1)))
        elif isinstance(value, list):
            out[key] = value * times
        else:
            out[key] = value
    return out


def repeat_lanes(lanes: LaneEncoding, times: int) -> LaneEncoding:
    """A lane encoding computed once per window (it does not depend on the history length),
    shared by the window's ``times`` copies."""
    if times == 1:
        return lanes
    return LaneEncoding(tokens=lanes.tokens.repeat(times, 1, 1), mask=lanes.mask.repeat(times, 1))


def truncated_views(batch: dict, view_lengths: Tensor, protocol: TruncationProtocol) -> tuple[dict, Tensor]:
    """Stack the views of ``batch`` and truncate each row to its length.

    Args:
        batch: a Batch with ``B`` samples (full history).
        view_lengths: ``[V, B]`` long, the observation length of each copy of each sample
            (``lengths_grid`` for the same length per view).
    Returns:
        ``(stacked, obs_len)``: a Batch of ``V·B`` rows, view-major, each row truncated by
        ``truncate_batch`` to its length, and ``obs_len`` ``[V·B]``.
    """
    views = view_lengths.shape[0]
    obs_len = view_lengths.reshape(-1)
    return truncate_batch(repeat_batch(batch, views), obs_len, protocol), obs_len


def unstack(x: Tensor, num_views: int) -> Tensor:
    """``[V·B, …] → [V, B, …]`` (inverse of the view-major stacking)."""
    return x.view(num_views, x.shape[0] // num_views, *x.shape[1:])
