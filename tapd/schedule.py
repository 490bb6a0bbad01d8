"""The PKD weight α over the pre-training epochs (TaPD paper, Stage 1).

``paper`` (default): cosine annealing, exactly the paper's formula
``α(e) = ½ (1 − cos(e π / E))`` with ``e`` the current epoch and ``E`` the number of
pre-training (stage-1) epochs — the stage's planned length, fractional when an update budget ends
inside an epoch (``budget=updates``). The paper does not say whether ``e`` counts from 0 or 1; we use
the trainer's 0-based epoch index (PyTorch Lightning's ``current_epoch``, which the public code's
trainer also reads), so α = 0 during the first epoch and α → 1 as e → E. α is constant within an
epoch (the paper's schedule is per epoch).

``code``: the public code's variant (``zhouhao94/TaPD``, ``align_weight_start/end/warmup_epochs``
= 0.05 / 0.5 / 10): ``0.05 + ½ (0.5 − 0.05)(1 − cos(π e / 10))`` for ``e < 10``, then 0.5 flat.
"""

from __future__ import annotations

import math
from enum import unique
from typing import Callable, Final

from lengthbench.core.method import Choice

__all__ = ["AlphaSchedule", "paper_alpha", "code_alpha", "ALPHA_SCHEDULES", "alpha_schedule"]


@unique
class AlphaSchedule(Choice):
    """The option ``alpha_schedule``: ``paper`` (the paper's cosine over E) or ``code`` (the public code's ramp)."""

    PAPER = "paper"
    CODE = "code"


CODE_ALPHA_START: Final = 0.05
CODE_ALPHA_END: Final = 0.5
CODE_ALPHA_WARMUP_EPOCHS: Final = 10


def paper_alpha(epoch: float, total_epochs: float) -> float:
    """``½ (1 − cos(e π / E))``, with ``e`` clipped to ``[0, E]``."""
    if total_epochs <= 0:
        raise ValueError(f"paper_alpha: total_epochs must be positive, got {total_epochs}")
    e = min(max(float(epoch), 0.0), float(total_epochs))
    return 0.5 * (1.0 - math.cos(e * math.pi / total_epochs))


def code_alpha(epoch: float, total_epochs: float | None = None) -> float:
    """The public code's ramp 0.05 → 0.5 over the first 10 epochs, then 0.5 (``total_epochs`` unused)."""
    e = max(float(epoch), 0.0)
    if e >= CODE_ALPHA_WARMUP_EPOCHS:
        return CODE_ALPHA_END
    ramp = 0.5 * (1.0 - math.cos(math.pi * e / CODE_ALPHA_WARMUP_EPOCHS))
    return CODE_ALPHA_START + (CODE_ALPHA_END - CODE_ALPHA_START) * ramp


ALPHA_SCHEDULES: Final[dict[AlphaSchedule, Callable[..., float]]] = {
    AlphaSchedule.PAPER: paper_alpha, AlphaSchedule.CODE: code_alpha}


def alpha_schedule(name: "AlphaSchedule | str", total_epochs: float) -> Callable[[int], float]:
    """``epoch -> α`` for a schedule (``paper`` | ``code``) over ``total_epochs`` stage-1 epochs."""
    fn = ALPHA_SCHEDULES[AlphaSchedule.parse(name, "alpha_schedule")]
    return lambda epoch: fn(epoch, total_epochs)
