"""Several observation lengths of the same windows in one batch: stack, split, slice.

Methods that train on many lengths at once (TaPD's OAF/TBM, FLN, DTO, CLLS) repeat a Batch of
B full-history windows V times along the batch dimension, **view-major**: rows
``v·B … v·B + B − 1`` hold all B windows in view ``v``. Every copy ends at the same time (the
sample's last observed step), so row ``v·B + b`` and row ``w·B + b`` are two views of one window
with the same agent slots — what feature distillation between lengths aligns. Because masking
equals truncation in every backbone, one pass over the stacked batch equals one pass per view.

``stack_views`` builds the stacked batch (``StackedViews``); its ``split`` turns any row-leading
tensor back into ``[V, B, …]``, ``view_batch``/``view_output`` slice one view's rows out of the
batch or a decoder output, and ``per_view_losses`` runs a loss on each view. ``concat_batches``
stacks batches that were built separately (TaPD's completed histories next to native ones).
``encode_lanes_once`` encodes the lanes once for all views (they do not depend on the length): every
stacked pass uses it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence, TypeVar

import torch
from torch import Tensor

from lengthbench.backbones.base import DecoderOutput, LaneEncoding
from lengthbench.core.protocol import TruncationProtocol, truncate_batch

__all__ = ["StackedViews", "stack_views", "lengths_grid", "repeat_batch", "repeat_lanes", "unstack",
           "slice_batch", "slice_output", "concat_batches", "per_view_losses", "sum_terms"]

T = TypeVar("T")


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


def unstack(x: Tensor, num_views: int) -> Tensor:
    """``[V·B, …] → [V, B, …]`` (inverse of the view-major stacking)."""
    return x.view(num_views, x.shape[0] // num_views, *x.shape[1:])


def slice_batch(batch: Mapping[str, Any], rows: slice) -> dict:
    """The rows ``rows`` of a Batch (row-leading tensors and lists; scalars kept)."""
    return {k: (v[rows] if (isinstance(v, Tensor) and v.dim()) or isinstance(v, list) else v) for k, v in batch.items()}


def slice_output(output: DecoderOutput, rows: slice) -> DecoderOutput:
    """The decoder output of a block of rows (every batch-leading tensor sliced, lists of them too)."""
    values = {}
    for item in dataclasses.fields(output):
        value = getattr(output, item.name)
        if isinstance(value, Tensor):
            value = value[rows]
        elif isinstance(value, list):
            value = [v[rows] for v in value]
        values[item.name] = value
    return dataclasses.replace(output, **values)


def concat_batches(batches: Sequence[Mapping[str, Any]]) -> dict:
    """Batches with the same keys stacked along B, in order (tensors concatenated, lists joined)."""
    first = batches[0]
    out: dict = {}
    for key, value in first.items():
        if isinstance(value, Tensor) and value.dim():
            out[key] = torch.cat([b[key] for b in batches])
        elif isinstance(value, list):
            out[key] = [item for b in batches for item in b[key]]
        else:
            out[key] = value
    return out


def sum_terms(terms: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
    """Loss terms added key by key (the keys of the first; in order)."""
    total: dict[str, Tensor] = {}
    for part in terms:
        for key, value in part.items():
            total[key] = total[key] + value if key in total else value
    return total


@dataclass(frozen=True)
class StackedViews:
    """V views of B windows in one batch of ``R = V·B`` view-major rows.

    Attributes:
        batch: the ``R``-row Batch, each row truncated to its length (what the model sees, and the
            loss targets).
        full: the same rows before truncation (targets of what truncation hid, e.g. the TBM's).
        obs_len: ``[R]`` long, each row's observation length.
        num_views: V.
        windows: the B windows as given (full history, not repeated).
    """

    batch: dict
    full: dict
    obs_len: Tensor
    num_views: int
    windows: dict

    @property
    def size(self) -> int:
        """B, the windows per view."""
        return int(self.obs_len.shape[0]) // self.num_views

    def rows(self, view: int) -> slice:
        return slice(view * self.size, (view + 1) * self.size)

    def split(self, x: Tensor) -> Tensor:
        """``[R, …] → [V, B, …]``."""
        return unstack(x, self.num_views)

    def view_batch(self, view: int) -> dict:
        return slice_batch(self.batch, self.rows(view))

    def view_output(self, output: DecoderOutput, view: int) -> DecoderOutput:
        return slice_output(output, self.rows(view))

    def per_view_losses(self, loss: Callable[[dict, DecoderOutput], T], output: DecoderOutput) -> list[T]:
        """``[loss(view v's batch, view v's output) for v]``."""
        return per_view_losses(loss, self.batch, output, self.num_views)

    def encode_lanes_once(self, encoder: Any) -> LaneEncoding:
        """The views' lane encoding (``[R, M, D]`` tokens, ``[R, M]`` mask): ``encoder.encode_lanes``
        of the B windows once, repeated for every view; pass it as ``lanes=``. Lanes do not depend
        on the observation length, so this equals encoding them per row — same outputs and
        gradients, also through the lane encoder's BatchNorm in training mode (V identical copies
        leave the batch mean and variance unchanged; only its running variance's n/(n−1) factor
        differs, by about 1/n); a lane-encoder dropout draws one mask per window instead of one per
        view — at 1/V of the cost."""
        return repeat_lanes(encoder.encode_lanes(self.windows), self.num_views)


def per_view_losses(loss: Callable[[dict, DecoderOutput], T], batch: dict, output: DecoderOutput,
                    views: int) -> list[T]:
    """``loss`` on each view of a view-major stacked ``batch`` and its ``output``."""
    size = int(batch["agent_hist_pos"].shape[0]) // views
    blocks = [slice(v * size, (v + 1) * size) for v in range(views)]
    return [loss(slice_batch(batch, rows), slice_output(output, rows)) for rows in blocks]


def stack_views(batch: dict, lengths: Sequence[int] | Tensor, protocol: TruncationProtocol) -> StackedViews:
    """Stack the views of ``batch`` and truncate each row to its length.

    Args:
        batch: a Batch with ``B`` samples (full history).
        lengths: V lengths, one per view (every sample of a view gets it), or a ``[V, B]`` long
            grid with each copy's own length (e.g. drawn per sample).
        protocol: the truncation protocol.
    """
    size = int(batch["agent_hist_pos"].shape[0])
    if not isinstance(lengths, Tensor):
        lengths = lengths_grid(lengths, size, batch["agent_hist_pos"].device)
    views = int(lengths.shape[0])
    obs_len = lengths.reshape(-1)
    full = repeat_batch(batch, views)
    return StackedViews(batch=truncate_batch(full, obs_len, protocol), full=full, obs_len=obs_len, num_views=views,
                        windows=batch)
