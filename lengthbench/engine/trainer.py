"""The one trainer every method uses: ``EpochTrainer``, the loop behind the ``Trainer`` protocol.

A method describes *what* to optimise with a ``TrainTask`` (``lengthbench.engine.trainer_protocol``);
``EpochTrainer.fit`` does the rest: AdamW with DeMo's weight-decay grouping (``optim``), linear
warm-up then cosine decay over the stage's epochs, gradient clipping, optional AMP on GPU, single
process or several under ``torchrun`` (``distributed``), checkpoints every epoch (and every N
steps) holding everything needed to resume exactly (``checkpoint``), CSV logs (``step_log``),
progress bars on a TTY, and a clear stop on a NaN/inf loss.

Multi-stage methods call ``fit`` once per stage with a distinct ``stage`` name; a stage whose
final checkpoint exists is loaded, not retrained, so ``--resume`` continues a killed run in
whatever stage it died. Each rank takes a disjoint slice of one seeded permutation per epoch,
like ``DistributedSampler``.
"""

from __future__ import annotations

import math
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterable, Optional

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from lengthbench.core.errors import UserError
from lengthbench.core.presets import Preset
from lengthbench.data.sample import collate, to_device
from lengthbench.engine.checkpoint import (
    CHECKPOINT_VERSION,
    StageCheckpoints,
    atomic_torch_save,
    load_checkpoint,
    rng_state,
)
from lengthbench.engine.distributed import ReplicaSync, dist_info, gather_to_rank0, init_distributed_from_env
from lengthbench.engine.optim import LRSchedule, param_groups, warmup_cosine_lr
from lengthbench.engine.step_log import StepLog
from lengthbench.engine.trainer_protocol import TrainTask

__all__ = [
    "EpochTrainer", "Trainer", "TrainTask", "TrainingDivergedError", "seed_everything",
    # re-exported from the modules they live in, for the runner and the efficiency probes:
    "CHECKPOINT_VERSION", "atomic_torch_save", "load_checkpoint", "dist_info", "init_distributed_from_env",
    "param_groups", "warmup_cosine_lr",
]


class TrainingDivergedError(UserError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


# Rank r > 0 draws from seed + r·stride (rank 0 keeps the single-process stream).
RANK_SEED_STRIDE = 1_000_003


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _EpochOrder:
    """The deterministic sample order of one epoch: a permutation seeded by (seed, stage, epoch),
    sliced per rank, so a resumed run replays exactly the batches it had not seen."""

    def __init__(self, size: int, seed: int, stage: str, rank: int, world: int) -> None:
        self.size, self.seed, self.stage, self.rank, self.world = size, seed, stage, rank, world

    def indices(self, epoch: int) -> list[int]:
        stage_key = sum(ord(c) * 31**i for i, c in enumerate(self.stage)) % 2**31
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + stage_key * 1009 + epoch)
        order = torch.randperm(self.size, generator=generator).tolist()
        per_rank = len(order) // self.world  # equal shares: every rank takes the same number of steps
        return order[self.rank * per_rank:(self.rank + 1) * per_rank]


def _progress(iterable: Iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True)


class _Stage:
    """The state of one ``fit`` call: its optimiser, scaler and parameters (a ``StepControl``)."""

    def __init__(self, trainer: "EpochTrainer", stage: str, modules: dict[str, nn.Module]) -> None:
        preset = trainer.preset
        self.trainer, self.stage, self.modules, self.step = trainer, stage, modules, 0
        self.params = [p for m in modules.values() for p in m.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(param_groups(modules, preset.weight_decay), lr=preset.lr)
        # AMP is bfloat16 autocast: bf16 has fp32's exponent range, so no loss scaling (and no
        # GradScaler, whose per-rank skipped steps would let replicas diverge) is needed.
        self.use_amp = preset.amp and trainer.device.type == "cuda"
        self.scaler: Optional[torch.amp.GradScaler] = None

    def autocast(self) -> ContextManager[None]:
        return torch.autocast(device_type=self.trainer.device.type, dtype=torch.bfloat16, enabled=self.use_amp)

    def _diverged(self, value: float) -> TrainingDivergedError:
        return TrainingDivergedError(
            f"[{self.stage}] loss became {value} at step {self.step}; training stopped, the last good checkpoint "
            f"is kept in {self.trainer.checkpoints.folder(self.stage)}; lower the learning rate or check the data")

    def backward_and_step(self, loss: torch.Tensor, grad_hook: Optional[Callable[[], None]] = None,
                          checked: bool = False) -> None:
        """Backward, average gradients across ranks, optional gradient hook, clip, step
        (``checked``: the caller has already seen that ``loss`` is finite)."""
        if not checked:
            value = float(loss.detach())  # one host read
            if not math.isfinite(value):
                raise self._diverged(value)
        optimizer = self.optimizer
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.trainer.sync.average_gradients(self.params)
        if grad_hook is not None:
            grad_hook()
        if self.trainer.preset.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.trainer.preset.grad_clip)
        optimizer.step()

    def run(self, task: TrainTask, batch: dict, epoch: int) -> dict[str, float]:
        """One batch: the task's custom step, or its loss under autocast and one update."""
        if task.custom_step is not None:
            return dict(task.custom_step(batch, epoch, self.step, self))
        with self.autocast():
            losses = task.loss(batch, epoch, self.step)
        # Every logged term in one host read (not one per term), which also checks the total.
        names = list(losses)
        values = dict(zip(names, torch.stack([losses[k].detach().float() for k in names]).tolist()))
        if not math.isfinite(values["total"]):
            raise self._diverged(values["total"])
        self.backward_and_step(losses["total"], checked=True)
        return values

    def save(self, path: Path, epoch: int, step_in_epoch: int) -> None:
        """Rank 0 writes the checkpoint, with every rank's RNG state (each rank draws its own dropout)."""
        rng_by_rank = gather_to_rank0(rng_state())
        if self.trainer.rank == 0:
            self.trainer.checkpoints.save(path, self.stage, self.modules, self.optimizer, self.scaler, epoch,
                                          step_in_epoch, rng_by_rank=rng_by_rank)


class EpochTrainer:
    """Trains ``TrainTask``s under one preset, writing checkpoints and logs into ``run_dir``.

    Implements the ``Trainer`` protocol (``fit``, ``log``, ``log_rows``, ``default_epochs``);
    ``rank``, ``timings`` and ``final_checkpoint`` are for the runner and tests, not for methods.

    Args:
        preset: the training settings.
        run_dir: the run's folder (``checkpoints/`` and ``logs/`` go inside).
        device: where to train.
        seed: the run's seed.
        resume: continue from the newest checkpoint of each stage instead of starting over.
        protocol_name: stored in checkpoints so one of another protocol is refused.
        identity: a dict (method, config hash) stored in checkpoints and checked on resume.
        log: where progress lines go.
    """

    def __init__(self, preset: Preset, run_dir: Path, device: torch.device, seed: int = 0,
                 resume: bool = False, protocol_name: str = "", identity: Optional[dict] = None,
                 log: Callable[[str], None] = print) -> None:
        self.preset = preset
        self.device = device
        self.seed = seed
        self.resume = resume
        self.log = log
        distributed = init_distributed_from_env(device)
        self.rank, self.world = dist_info()
        self.sync = ReplicaSync(distributed, self.world)
        self.checkpoints = StageCheckpoints(Path(run_dir), protocol_name, identity)
        self.step_log = StepLog(Path(run_dir), enabled=self.rank == 0)
        self.timings: dict[str, float] = {}

    # ----------------------------------------------------------------- the Trainer protocol
    @property
    def default_epochs(self) -> int:
        return self.preset.epochs

    def log_rows(self, stage: str) -> list[dict[str, Any]]:
        return self.step_log.rows(stage)

    def fit(self, task: TrainTask, train_data: Dataset, stage: str = "main", epochs: Optional[int] = None) -> None:
        """Train ``task`` on ``train_data`` for ``epochs`` (default: the preset's), the LR schedule
        spanning them."""
        epochs = epochs or self.preset.epochs
        modules = {name: module.to(self.device) for name, module in task.modules.items()}
        for module in task.frozen.values():
            module.to(self.device).eval()
            for param in module.parameters():
                param.requires_grad_(False)
        final = self.checkpoints.final(stage)
        if self.resume and final.exists():
            self.checkpoints.load_modules(final, modules)
            self.log(f"[{stage}] already trained; loaded {final}")
            return
        if len(train_data) < self.preset.batch_size * self.world:
            raise UserError(f"[{stage}] {len(train_data)} training samples are fewer than one batch "
                            f"({self.preset.batch_size} × {self.world} processes); use more data or a smaller batch")

        seed_everything(self.seed)
        run = _Stage(self, stage, modules)
        order = _EpochOrder(len(train_data), self.seed, stage, self.rank, self.world)
        steps_per_epoch = len(order.indices(0)) // self.preset.batch_size
        start_epoch, start_step = 0, 0
        latest = self.checkpoints.latest(stage)
        if self.resume and latest.exists():
            start_epoch, start_step = self.checkpoints.restore(latest, modules, run.optimizer, run.scaler,
                                                               rank=self.rank)
            self.log(f"[{stage}] resuming from {latest} at epoch {start_epoch}, step {start_step}")
        else:
            self.sync.broadcast_parameters(modules.values())
            if self.world > 1:  # equal weights, independent dropout: every rank its own RNG stream
                seed_everything(self.seed + RANK_SEED_STRIDE * self.rank)

        schedule = LRSchedule.for_stage(self.preset, epochs)
        run.step = start_epoch * steps_per_epoch + start_step
        self.step_log.truncate(stage, run.step)
        show_bar = sys.stderr.isatty() and self.rank == 0
        started = time.perf_counter()
        for epoch in range(start_epoch, epochs):
            if task.on_epoch_start is not None:
                task.on_epoch_start(epoch)
            for module in modules.values():
                module.train()
            first = start_step if epoch == start_epoch else 0
            loader = self._loader(train_data, order.indices(epoch), first, steps_per_epoch)
            epoch_losses: dict[str, float] = {}
            for offset, batch in enumerate(_progress(loader, len(loader), f"{stage} epoch {epoch + 1}/{epochs}",
                                                     show_bar)):
                step_in_epoch = first + offset
                lr = schedule.at(epoch + step_in_epoch / max(steps_per_epoch, 1))
                for group in run.optimizer.param_groups:
                    group["lr"] = lr
                values = run.run(task, to_device(batch, self.device), epoch)
                run.step += 1
                for key, value in values.items():
                    epoch_losses[key] = epoch_losses.get(key, 0.0) + float(value)
                self.step_log.append(stage, {"epoch": epoch, "step": run.step, "lr": lr, **values})
                every = self.preset.checkpoint_every_steps
                if every and run.step % every == 0 and step_in_epoch + 1 < steps_per_epoch:
                    run.save(latest, epoch, step_in_epoch + 1)
            self.sync.average_buffers(modules)
            self.step_log.flush(stage)
            self._log_epoch(stage, epoch, epochs, epoch_losses, len(loader))
            run.save(latest, epoch + 1, 0)
        self.timings[f"train_{stage}_s"] = self.timings.get(f"train_{stage}_s", 0.0) + time.perf_counter() - started
        run.save(final, epochs, 0)

    # ----------------------------------------------------------------- for the runner and tests
    def final_checkpoint(self, stage: str) -> Path:
        return self.checkpoints.final(stage)

    # ----------------------------------------------------------------- internals
    def _loader(self, data: Dataset, indices: list[int], first: int, steps: int) -> DataLoader:
        """The epoch's remaining batches, from step ``first`` on."""
        size = self.preset.batch_size
        batches = [indices[i * size:(i + 1) * size] for i in range(first, steps)]
        # A private generator: creating the loader's iterator draws a base seed, and from the
        # global RNG that draw would shift dropout after a mid-epoch resume.
        return DataLoader(data, batch_sampler=batches, collate_fn=collate, num_workers=0, generator=torch.Generator())

    def _log_epoch(self, stage: str, epoch: int, epochs: int, sums: dict[str, float], batches: int) -> None:
        if self.rank != 0:
            return
        means = {k: v / max(batches, 1) for k, v in sums.items()}
        summary = " ".join(f"{k}={v:.4f}" for k, v in sorted(means.items()) if k == "total" or len(means) <= 6)
        self.log(f"[{stage}] epoch {epoch + 1}/{epochs} {summary}")


Trainer = EpochTrainer
"""The name the runner builds the trainer by (``lengthbench.engine.runner``); the same class as
``EpochTrainer``. Methods type against the protocol, ``lengthbench.engine.trainer_protocol.Trainer``."""
