"""Training presets: every value that shapes a run, recorded in its run record.

- ``smoke``: seconds; tiny data, tiny model, one epoch. For tests only: numbers mean nothing.
- ``quick``: the CPU demo on the built-in procedural data: a small DeMo, enough data and epochs
  that learned methods clearly beat constant velocity, a few minutes per model on 2 cores.
  Training at this size is limited by the number of updates, not by data: with batch 32 (155
  steps) Ori stayed behind constant velocity on sim-av2 (minFDE_6 15.45 vs 11.52 m, it
  under-predicted the speed of fast agents); batch 16 (the paper's batch, 310 steps, same compute)
  gives 8.36 m. Measured once each, seed 0, before any method comparison was run.
- ``bench``: the built-in benchmark (``leaderboards/sim-av2``, ``sim-av1``): the ``compact`` backbones
  (DeMo: width 16, one block per stage, no dropout, one state query per 5 future steps; 49,112
  parameters), batch 32, AdamW lr 4e-3, the default train split (sim-av2 8,000 scenes, sim-av1
  6,000), the val curve on; on sim-av1 256 epochs (``DATASET_SETTINGS``: its own doubling check
  failed at 128). Sized on Ori's val minFDE_6 at 50 steps (sim-av2, before any other
  method was run at this preset) by the doubling check in ``leaderboards/sizing`` and
  ``docs/benchmark.md``: each budget U its own full schedule, U and 2U compared on 5,000 val
  scenes (the 500 of the val split and 4,500 more of its seed; a 500-scene mean has a 6-9 %
  standard error, more than the 3 % criterion): ``epochs`` = 128 (U = 32,000 updates on sim-av2's
  250 steps per epoch; sim-av1 256 × 187 = 47,872, below): 16,000 → 32,000 gains 13.8 %, 32,000 → 64,000 none
  on the mean of two seeds (−0.7 %; seed 0 +2.4 %, seed 1 −3.8 %), so 32,000 is converged by the
  < 3 % criterion; lr 8e-3 is no better there (+1.1 %, s.e. 1.7 %; its own doubling −1.7 %), batch 16
  is worse (+8.2 %).
  An Ori step costs 0.10–0.13 s on one core at batch 32
  (``quick``'s small DeMo: 0.42–0.46 s at batch 16, same machine), so one seed of the 10 methods is
  about 33 Ori-runs of U updates (about 70 min each at U = 32,000 on one core beside another run;
  measured from the finished TaPD rows' wall times, docs/benchmark.md).
- ``paper``: the TaPD paper's settings (60 epochs, AdamW lr 6e-4, weight decay 0.01, batch 16,
  150 m radius, ``paper``-size DeMo). Warm-up (10 epochs), cosine floor (1e-5) and gradient
  clipping (5.0) are not given by the TaPD paper and follow DeMo's code.

The default preset is ``quick`` on built-in datasets and ``paper`` on real data.

**Budget** (``budget``, ``updates``; ``lengthbench.core.budget`` has the rules): ``smoke`` and
``quick`` are update-matched (``budget="updates"``): every deployed forecaster gets the same U
optimiser updates — ``updates``, or (0) ``epochs`` × the steps per epoch of a plain method (quick on
the built-in data: 5 × 62 = 310) — multi-stage methods split their forecaster's U across its
stages, auxiliary models (DTO's teacher, TaPD's TBM) get their own U, and LaKD's M updates per batch
count as M. ``paper`` follows the papers' schedules (``budget="paper"``: every stage its full
epochs, LaKD M updates per batch). ``--set preset.budget=paper`` (or ``=updates``) switches any
preset; the budget is part of the config hash, so both comparisons can be kept side by side. Every
stage's learning-rate schedule spans the stage's own updates: warm-up over the first
``warmup_epochs / epochs`` of them, then cosine decay to ``min_lr``.

**Val curve** (``val_curve``, on for ``smoke`` and ``quick``): at the end of every epoch the
trainer scores the model being trained on the run's val split at its deployed length (minADE_6 /
minFDE_6 at t_obs; IT's models at their own lengths), logs a line and keeps the curve in the
record (``record.training["models"][model]["val_curve"]``). It costs one forward pass of the val
split at one length per epoch (quick, estimated from a recorded run: about 7 s — a fifth of the 36 s
its 5-length evaluation took — per 75 s epoch of Ori on 2 cores; each record holds the measured
``val_seconds``) and leaves training bitwise unchanged (the RNG state is restored afterwards).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping, Optional

from lengthbench.core.budget import BudgetProtocol
from lengthbench.core.errors import UserError
from lengthbench.core.options import coerce

__all__ = ["Preset", "PRESETS", "get_preset", "default_preset_name"]


@dataclass(frozen=True)
class Preset:
    """Training and data settings shared by every method.

    Attributes:
        name: preset name.
        backbone_size: the backbone's size config (``tiny``, ``small``, ``paper``).
        epochs: training epochs per model (per stage for multi-stage methods, unless a method says otherwise).
        batch_size: samples per optimiser step (per process under DDP).
        lr, weight_decay: AdamW settings.
        warmup_epochs: linear warm-up length; then cosine decay to ``min_lr`` at ``epochs``.
        grad_clip: gradient-norm clip (0 disables).
        train_size, val_size: scenes per split for built-in datasets (None: the whole split).
        eval_batch_size: batch size for evaluation.
        checkpoint_every_steps: also checkpoint every N batches (0: only per epoch).
        amp: mixed precision on GPU.
        budget: ``updates`` (every deployed forecaster U updates) or ``paper`` (each stage its epochs).
        updates: U under ``budget="updates"`` (0: ``epochs`` × the steps per epoch of a plain method).
        val_curve: score the model on the val split at the end of every epoch (the record's curve).
    """

    name: str
    backbone_size: str
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    warmup_epochs: int
    min_lr: float
    grad_clip: float
    train_size: Optional[int]
    val_size: Optional[int]
    eval_batch_size: int = 64
    checkpoint_every_steps: int = 0
    amp: bool = False
    budget: str = BudgetProtocol.UPDATES.value
    updates: int = 0
    val_curve: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise UserError(f"preset {self.name}: epochs and batch_size must be at least 1")
        if not 0 <= self.warmup_epochs <= self.epochs:
            raise UserError(f"preset {self.name}: warmup_epochs must be in 0..epochs")
        if not self.lr > 0 or not 0 <= self.min_lr <= self.lr:
            raise UserError(f"preset {self.name}: lr must be positive and min_lr in 0..lr, got lr={self.lr}, "
                            f"min_lr={self.min_lr} (a smaller lr needs a smaller preset.min_lr too)")
        if not self.weight_decay >= 0 or not self.grad_clip >= 0:
            raise UserError(f"preset {self.name}: weight_decay and grad_clip must be 0 or more (grad_clip 0: no "
                            f"clipping), got {self.weight_decay} and {self.grad_clip}")
        for key in ("train_size", "val_size"):
            value = getattr(self, key)
            if value is not None and value < 1:
                raise UserError(f"preset {self.name}: {key} must be at least 1 scene (or none: the whole split), "
                                f"got {value}")
        if self.eval_batch_size < 1 or self.checkpoint_every_steps < 0:
            raise UserError(f"preset {self.name}: eval_batch_size must be at least 1 and checkpoint_every_steps "
                            "0 (per epoch) or more")
        budget = BudgetProtocol.parse(self.budget, f"preset {self.name}: budget")
        object.__setattr__(self, "budget", budget.value)  # a plain string in records and hashes
        if self.updates < 0:
            raise UserError(f"preset {self.name}: updates must be 0 (epochs x steps per epoch) or more")
        if self.updates and budget is BudgetProtocol.PAPER:
            raise UserError(f"preset {self.name}: updates={self.updates} applies to budget=updates only; "
                            "drop it or set preset.budget=updates")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Preset":
        """Apply settings (keys without the ``preset.`` prefix): strings from ``--set preset.key=value``
        are converted strictly (``core.options.coerce``), other values are taken as typed."""
        types = {f.name for f in fields(self)}
        values: dict[str, Any] = {}
        for key, raw in overrides.items():
            if key not in types or key == "name":
                raise UserError(f"--set preset.{key}: no such preset setting; settings: "
                                f"{', '.join(sorted(k for k in types if k != 'name'))}")
            current = getattr(self, key)
            if not isinstance(raw, str):
                values[key] = raw
                continue
            nullable = key.endswith("_size")  # train_size / val_size: None means the whole split
            values[key] = coerce(raw, 0 if current is None else current, f"--set preset.{key}", nullable=nullable)
        return replace(self, **values)


PRESETS: dict[str, Preset] = {
    "smoke": Preset(name="smoke", backbone_size="small", epochs=1, batch_size=8, lr=1e-3, weight_decay=0.01,
                    warmup_epochs=0, min_lr=1e-5, grad_clip=5.0, train_size=24, val_size=16, eval_batch_size=16),
    "quick": Preset(name="quick", backbone_size="small", epochs=5, batch_size=16, lr=2e-3, weight_decay=0.01,
                    warmup_epochs=1, min_lr=1e-5, grad_clip=5.0, train_size=1000, val_size=300, eval_batch_size=64),
    "bench": Preset(name="bench", backbone_size="compact", epochs=128, batch_size=32, lr=4e-3, weight_decay=0.01,
                    warmup_epochs=1, min_lr=1e-5, grad_clip=5.0, train_size=None, val_size=None, eval_batch_size=64),
    "paper": Preset(name="paper", backbone_size="paper", epochs=60, batch_size=16, lr=6e-4, weight_decay=0.01,
                    warmup_epochs=10, min_lr=1e-5, grad_clip=5.0, train_size=None, val_size=None,
                    eval_batch_size=32, checkpoint_every_steps=2000, amp=False, budget="paper", val_curve=False),
}


def default_preset_name(dataset_kind: str) -> str:
    return "quick" if dataset_kind == "sim" else "paper"


# Settings of a preset that differ on one dataset, each from a measurement (docs/benchmark.md):
# sim-av1's doubling check failed at 128 epochs (U = 23,936: U → 2U gained 6.0 % and 5.2 % at
# 20 steps on 5,000 val scenes, seeds 0 and 1, where the criterion allows 3 %), so its bench
# budget is 256 epochs (U = 47,872) — the runs `--set preset.epochs=256` trained, same config.
DATASET_SETTINGS: dict[tuple[str, str], dict[str, Any]] = {
    ("bench", "sim-av1"): {"epochs": 256},
}


def get_preset(name: str, dataset: Optional[str] = None) -> Preset:
    """The preset ``name``, with the settings it has on ``dataset`` (``DATASET_SETTINGS``)."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    settings = DATASET_SETTINGS.get((name, dataset or ""))
    return replace(PRESETS[name], **settings) if settings else PRESETS[name]
