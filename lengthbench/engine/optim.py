"""The optimiser's settings: DeMo's weight-decay grouping and the warm-up + cosine schedule (per update)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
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
    """Per optimiser update: linear warm-up over ``warmup_updates``, then cosine decay from ``lr`` to
    ``min_lr`` at ``updates`` (the stage's own number of updates)."""

    lr: float
    min_lr: float
    warmup_updates: int
    updates: int

    @classmethod
    def for_stage(cls, preset: Preset, updates: int) -> "LRSchedule":
        """The preset's schedule stretched over a stage of ``updates`` updates: warm-up over the same
        fraction of them as the preset's ``warmup_epochs`` of its ``epochs``, then cosine decay."""
        warmup = round(updates * preset.warmup_epochs / preset.epochs)
        return cls(lr=preset.lr, min_lr=preset.min_lr, warmup_updates=min(warmup, updates), updates=updates)

    def scaled(self, factor: float) -> "LRSchedule":
        """The same schedule with its peak and floor multiplied by ``factor`` (> 0)."""
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"LRSchedule.scaled: the factor must be positive and finite, got {factor}")
        return self if factor == 1.0 else replace(self, lr=self.lr * factor, min_lr=self.min_lr * factor)

    def at(self, update: int) -> float:
        """The learning rate of update ``update`` (0-based): ``lr · (u + 1) / warmup`` during the warm-up, then
        the cosine from ``lr`` at the warm-up's end towards ``min_lr`` at ``updates``."""
        if update < self.warmup_updates:
            return self.lr * (update + 1) / self.warmup_updates
        return _cosine(update - self.warmup_updates, self.updates - self.warmup_updates, self.lr, self.min_lr)


def _cosine(done: float, span: float, lr: float, min_lr: float) -> float:
    progress = min(max(done / max(span, 1e-9), 0.0), 1.0)
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * progress))


def warmup_cosine_lr(epoch_float: float, preset: Preset) -> float:
    """A preset's whole-run schedule at a fractional epoch (its warm-up and decay in epochs, as DeMo
    writes it): linear warm-up over ``warmup_epochs``, then cosine decay to ``min_lr`` at ``epochs``.
    Training uses ``LRSchedule`` (per update, over each stage's own updates); this is the reference curve."""
    if preset.warmup_epochs > 0 and epoch_float < preset.warmup_epochs:
        return preset.lr * (epoch_float + 1e-3) / preset.warmup_epochs
    return _cosine(epoch_float - preset.warmup_epochs, preset.epochs - preset.warmup_epochs, preset.lr, preset.min_lr)
