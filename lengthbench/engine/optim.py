"""The optimiser's settings: DeMo's weight-decay grouping and the warm-up + cosine schedule."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from torch import nn

from lengthbench.core.presets import Preset

__all__ = ["param_groups", "LRSchedule", "warmup_cosine_lr"]

_NO_DECAY_TYPES = (nn.LayerNorm, nn.GroupNorm, nn.BatchNorm1d, nn.BatchNorm2d, nn.Embedding)
_DECAY_TYPES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.MultiheadAttention)


def param_groups(modules: Mapping[str, nn.Module], weight_decay: float) -> list[dict[str, Any]]:
    """DeMo's grouping: weight decay on Linear/Conv/MHA weights only; none on biases, norms,
    embeddings and raw ``nn.Parameter``s."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    seen: set[int] = set()
    for module in modules.values():
        for sub in module.modules():
            for name, param in sub.named_parameters(recurse=False):
                if not param.requires_grad or id(param) in seen:
                    continue
                seen.add(id(param))
                is_weight = name.endswith("weight") or name == "in_proj_weight"
                if isinstance(sub, _DECAY_TYPES) and is_weight:
                    decay.append(param)
                else:
                    no_decay.append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


@dataclass(frozen=True)
class LRSchedule:
    """Linear warm-up over ``warmup_epochs``, then cosine decay from ``lr`` to ``min_lr`` at ``epochs``."""

    lr: float
    min_lr: float
    warmup_epochs: int
    epochs: int

    @classmethod
    def for_stage(cls, preset: Preset, epochs: int) -> "LRSchedule":
        """The preset's schedule spanning a stage of ``epochs`` epochs (warm-up capped at them)."""
        return cls(lr=preset.lr, min_lr=preset.min_lr, warmup_epochs=min(preset.warmup_epochs, epochs), epochs=epochs)

    def at(self, epoch_float: float) -> float:
        return warmup_cosine_lr(epoch_float, self)


def warmup_cosine_lr(epoch_float: float, schedule: "LRSchedule | Preset") -> float:
    """Learning rate at a fractional epoch: linear warm-up, then cosine decay to ``min_lr``.

    ``schedule`` is an ``LRSchedule`` or a ``Preset`` (its whole-run schedule). DeMo steps its
    schedule per epoch; stepping it per optimiser step (fractional epochs) gives the same curve,
    sampled finer, which matters for the few epochs of the CPU presets.
    """
    if schedule.warmup_epochs > 0 and epoch_float < schedule.warmup_epochs:
        return schedule.lr * (epoch_float + 1e-3) / schedule.warmup_epochs
    span = max(schedule.epochs - schedule.warmup_epochs, 1e-9)
    progress = min(max((epoch_float - schedule.warmup_epochs) / span, 0.0), 1.0)
    return schedule.min_lr + 0.5 * (schedule.lr - schedule.min_lr) * (1.0 + math.cos(math.pi * progress))
