"""TaPD's modes that are not the α schedule (``tapd.schedule.AlphaSchedule``): how per-length
losses are reduced, and which norms normalise a completed history."""

from __future__ import annotations

from enum import unique
from typing import Sequence

import torch
from torch import Tensor

from lengthbench.core.method import Choice

__all__ = ["LengthReduction", "FinetuneNorm"]


@unique
class LengthReduction(Choice):
    """The option ``length_reduction``: ``sum`` over the trained lengths (the paper's Σ_τ) or ``mean``
    (the public code)."""

    SUM = "sum"
    MEAN = "mean"

    def reduce(self, values: "Tensor | Sequence[Tensor]") -> Tensor:
        """``[L]`` (or L scalars) → the sum or the mean."""
        stacked = values if isinstance(values, Tensor) else torch.stack(list(values))
        return stacked.sum() if self is LengthReduction.SUM else stacked.mean()


@unique
class FinetuneNorm(Choice):
    """The option ``finetune_norm``: which length-specific norms normalise a TBM-completed history
    in stage 3 and at inference — those of the ``observed`` length, or of the ``full`` one (H)."""

    OBSERVED = "observed"
    FULL = "full"
