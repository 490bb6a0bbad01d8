"""The one trainer every method uses.

A method describes *what* to optimise with a ``TrainTask`` (its trainable modules and a loss for
a batch); ``Trainer.fit`` does the rest: AdamW with DeMo's weight-decay grouping, linear warm-up
then cosine decay, gradient clipping, optional AMP on GPU, single process or several under
``torchrun``, checkpoints every epoch (and every N steps) holding everything needed to resume
exactly, CSV logs, progress bars on a TTY, and a clear stop on a NaN/inf loss.

Multi-stage methods call ``fit`` once per stage with a distinct ``stage`` name; a stage whose
final checkpoint exists is loaded, not retrained, so ``--resume`` continues a killed run in
whatever stage it died.

Distributed training. Methods often call a backbone's ``encode``/``decode`` several times per
step (several lengths, a teacher, a projection head), which ``DistributedDataParallel``'s
one-forward hooks do not fit. The trainer therefore keeps one replica per process and averages
gradients itself with coalesced ``all_reduce`` calls after each backward (the same arithmetic as
DDP, without overlap); buffers (BatchNorm running statistics) are averaged at the end of every
epoch. Each rank takes a disjoint slice of one seeded permutation per epoch, like
``DistributedSampler``.
"""

from __future__ import annotations

import csv
import io
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from lengthbench.data.sample import collate, to_device
from lengthbench.core.errors import UserError
from lengthbench.core.presets import Preset
from lengthbench.engine.records import atomic_write_text

__all__ = [
    "TrainTask",
    "Trainer",
    "TrainingDivergedError",
    "param_groups",
    "warmup_cosine_lr",
    "seed_everything",
    "dist_info",
    "atomic_torch_save",
    "load_checkpoint",
]

CHECKPOINT_VERSION = 1


class TrainingDivergedError(UserError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclass
class TrainTask:
    """What to optimise in one stage.

    Attributes:
        modules: trainable modules by name (checkpointed and optimised).
        loss: ``loss(batch, epoch, step) -> {name: scalar tensor}`` with a ``"total"`` entry to minimise.
        frozen: modules that are used but not trained (moved to the device, kept in eval mode).
        custom_step: optional ``custom_step(batch, epoch, step, optimizer, trainer) -> {name: float}``
            for methods that step the optimiser themselves (LaKD); it must call
            ``trainer.backward_and_step`` for each update.
        on_epoch_start: optional callback ``(epoch) -> None`` (e.g. a distillation-weight schedule).
    """

    modules: dict[str, nn.Module]
    loss: Optional[Callable[[dict, int, int], dict[str, torch.Tensor]]] = None
    frozen: dict[str, nn.Module] = field(default_factory=dict)
    custom_step: Optional[Callable[..., dict[str, float]]] = None
    on_epoch_start: Optional[Callable[[int], None]] = None


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def dist_info() -> tuple[int, int]:
    """(rank, world_size); (0, 1) outside ``torch.distributed``."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed_from_env(device: torch.device) -> bool:
    """Join the process group that ``torchrun`` describes (gloo on CPU, nccl on GPU)."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or (dist.is_available() and dist.is_initialized()):
        return dist.is_available() and dist.is_initialized()
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend)
    return True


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


def warmup_cosine_lr(epoch_float: float, preset: Preset) -> float:
    """Learning rate at a fractional epoch: linear warm-up, then cosine decay to ``min_lr``.

    DeMo steps its schedule per epoch; stepping it per optimiser step (fractional epochs) gives
    the same curve, sampled finer, which matters for the few epochs of the CPU presets.
    """
    if preset.warmup_epochs > 0 and epoch_float < preset.warmup_epochs:
        return preset.lr * (epoch_float + 1e-3) / preset.warmup_epochs
    span = max(preset.epochs - preset.warmup_epochs, 1e-9)
    progress = min(max((epoch_float - preset.warmup_epochs) / span, 0.0), 1.0)
    return preset.min_lr + 0.5 * (preset.lr - preset.min_lr) * (1.0 + math.cos(math.pi * progress))


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file, then rename: a checkpoint is whole or absent."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint as untrusted input (``weights_only=True``); one-line error if unusable."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"{path}: checkpoint not found") from None
    except Exception as error:  # torch raises several types for corrupt or foreign files
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserError(f"{path}: not a readable lengthbench checkpoint ({first[:160]}); delete it and rerun") from None
    if not isinstance(state, dict) or state.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise UserError(f"{path}: not a lengthbench checkpoint (version {state.get('checkpoint_version') if isinstance(state, dict) else '?'}); delete it and rerun")
    return state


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


class Trainer:
    """Trains ``TrainTask``s under one preset, writing checkpoints and logs into ``run_dir``.

    Args:
        preset: the training settings.
        run_dir: the run's folder (``checkpoints/`` and ``logs/`` go inside).
        device: where to train.
        seed: the run's seed.
        resume: continue from the newest checkpoint of each stage instead of starting over.
        protocol_name: stored in checkpoints so one of another protocol is refused.
        identity: a dict (method, config hash) stored in checkpoints and checked on resume.
    """

    def __init__(self, preset: Preset, run_dir: Path, device: torch.device, seed: int = 0,
                 resume: bool = False, protocol_name: str = "", identity: Optional[dict] = None,
                 log: Callable[[str], None] = print) -> None:
        self.preset = preset
        self.run_dir = Path(run_dir)
        self.device = device
        self.seed = seed
        self.resume = resume
        self.protocol_name = protocol_name
        self.identity = identity or {}
        self.log = log
        self.distributed = init_distributed_from_env(device)
        self.rank, self.world = dist_info()
        self.timings: dict[str, float] = {}
        self.scaler: Optional[torch.amp.GradScaler] = None
        self._modules: dict[str, nn.Module] = {}
        self._params: list[nn.Parameter] = []
        self._tb_writers: dict[str, Any] = {}

    # ----------------------------------------------------------------- public API
    def checkpoint_dir(self, stage: str) -> Path:
        return self.run_dir / "checkpoints" / stage

    def final_checkpoint(self, stage: str) -> Path:
        return self.checkpoint_dir(stage) / "final.pt"

    def fit(self, task: TrainTask, train_data: Dataset, stage: str = "main",
            epochs: Optional[int] = None) -> None:
        """Train ``task`` on ``train_data`` for ``epochs`` (default: the preset's)."""
        epochs = epochs or self.preset.epochs
        modules = {name: module.to(self.device) for name, module in task.modules.items()}
        for module in task.frozen.values():
            module.to(self.device).eval()
            for param in module.parameters():
                param.requires_grad_(False)
        final = self.final_checkpoint(stage)
        if self.resume and final.exists():
            state = self._load_checked(final, stage)
            for name, module in modules.items():
                module.load_state_dict(state["modules"][name])
            self.log(f"[{stage}] already trained; loaded {final}")
            return
        if len(train_data) < self.preset.batch_size * self.world:
            raise UserError(f"[{stage}] {len(train_data)} training samples are fewer than one batch "
                            f"({self.preset.batch_size} × {self.world} processes); use more data or a smaller batch")

        seed_everything(self.seed)
        self._modules = modules
        self._params = [p for m in modules.values() for p in m.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(param_groups(modules, self.preset.weight_decay), lr=self.preset.lr)
        use_amp = self.preset.amp and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda") if use_amp else None
        order = _EpochOrder(len(train_data), self.seed, stage, self.rank, self.world)
        steps_per_epoch = len(order.indices(0)) // self.preset.batch_size
        start_epoch, start_step = 0, 0
        latest = self.checkpoint_dir(stage) / "latest.pt"
        if self.resume and latest.exists():
            start_epoch, start_step = self._restore(latest, stage, modules, optimizer)
            self.log(f"[{stage}] resuming from {latest} at epoch {start_epoch}, step {start_step}")
        elif self._sync_broadcast_needed():
            self._broadcast_parameters()

        log_path = self.run_dir / "logs" / f"{stage}.csv"
        global_step = start_epoch * steps_per_epoch + start_step
        if self.rank == 0:
            self._truncate_log(log_path, global_step)
        show_bar = sys.stderr.isatty() and self.rank == 0
        started = time.perf_counter()
        for epoch in range(start_epoch, epochs):
            if task.on_epoch_start is not None:
                task.on_epoch_start(epoch)
            for module in modules.values():
                module.train()
            indices = order.indices(epoch)
            first = start_step if epoch == start_epoch else 0
            batches = [indices[i * self.preset.batch_size:(i + 1) * self.preset.batch_size]
                       for i in range(first, steps_per_epoch)]
            # A private generator: creating the loader's iterator draws a base seed, and from the
            # global RNG that draw would shift dropout after a mid-epoch resume.
            loader = DataLoader(train_data, batch_sampler=batches, collate_fn=collate, num_workers=0,
                                generator=torch.Generator())
            epoch_losses: dict[str, float] = {}
            for offset, batch in enumerate(_progress(loader, len(batches), f"{stage} epoch {epoch + 1}/{epochs}", show_bar)):
                step_in_epoch = first + offset
                lr = warmup_cosine_lr(epoch + step_in_epoch / max(steps_per_epoch, 1), self.preset)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                batch = to_device(batch, self.device)
                if task.custom_step is not None:
                    values = task.custom_step(batch, epoch, global_step, optimizer, self)
                else:
                    values = self._standard_step(task, batch, epoch, global_step, optimizer, stage)
                global_step += 1
                for key, value in values.items():
                    epoch_losses[key] = epoch_losses.get(key, 0.0) + float(value)
                self._append_log(log_path, {"epoch": epoch, "step": global_step, "lr": lr, **values})
                every = self.preset.checkpoint_every_steps
                if every and global_step % every == 0 and step_in_epoch + 1 < steps_per_epoch:
                    self._save(latest, stage, modules, optimizer, epoch, step_in_epoch + 1)
            self._average_buffers(modules)
            if self._tb_writers.get(stage) is not None:
                self._tb_writers[stage].flush()  # once per epoch, not on every step
            means = {k: v / max(len(batches), 1) for k, v in epoch_losses.items()}
            if self.rank == 0:
                summary = " ".join(f"{k}={v:.4f}" for k, v in sorted(means.items()) if k == "total" or len(means) <= 6)
                self.log(f"[{stage}] epoch {epoch + 1}/{epochs} {summary}")
            self._save(latest, stage, modules, optimizer, epoch + 1, 0)
        self.timings[f"train_{stage}_s"] = self.timings.get(f"train_{stage}_s", 0.0) + time.perf_counter() - started
        self._save(final, stage, modules, optimizer, epochs, 0)

    def backward_and_step(self, loss: torch.Tensor, optimizer: torch.optim.Optimizer, stage: str, step: int,
                          grad_hook: Optional[Callable[[], None]] = None) -> None:
        """Backward, average gradients across ranks, optional gradient hook, clip, step."""
        if not torch.isfinite(loss.detach()):
            raise TrainingDivergedError(
                f"[{stage}] loss became {float(loss.detach())} at step {step}; training stopped, the last good "
                f"checkpoint is kept in {self.checkpoint_dir(stage)}; lower the learning rate or check the data"
            )
        optimizer.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(optimizer)
        else:
            loss.backward()
        self._all_reduce_gradients()
        if grad_hook is not None:
            grad_hook()
        if self.preset.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self._params, self.preset.grad_clip)
        if self.scaler is not None:
            self.scaler.step(optimizer)
            self.scaler.update()
        else:
            optimizer.step()

    # ----------------------------------------------------------------- internals
    def _standard_step(self, task: TrainTask, batch: dict, epoch: int, step: int,
                       optimizer: torch.optim.Optimizer, stage: str) -> dict[str, float]:
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.scaler is not None):
            losses = task.loss(batch, epoch, step)
        self.backward_and_step(losses["total"], optimizer, stage, step)
        return {k: float(v.detach()) for k, v in losses.items()}

    def _sync_broadcast_needed(self) -> bool:
        return self.distributed and self.world > 1

    def _broadcast_parameters(self) -> None:
        import torch.distributed as dist

        for module in self._modules.values():
            for tensor in list(module.parameters()) + list(module.buffers()):
                dist.broadcast(tensor.data, src=0)

    def _all_reduce_gradients(self) -> None:
        if not self._sync_broadcast_needed():
            return
        import torch.distributed as dist

        grads = [p.grad for p in self._params if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for grad in grads:
            count = grad.numel()
            grad.copy_(flat[offset:offset + count].view_as(grad))
            offset += count

    def _average_buffers(self, modules: Mapping[str, nn.Module]) -> None:
        if not self._sync_broadcast_needed():
            return
        import torch.distributed as dist

        for module in modules.values():
            for buffer in module.buffers():
                if buffer.dtype.is_floating_point:
                    dist.all_reduce(buffer.data)
                    buffer.data /= self.world
                else:
                    dist.broadcast(buffer.data, src=0)

    def _rng_state(self) -> dict[str, Any]:
        return {
            "torch": torch.get_rng_state(),
            "numpy": torch.from_numpy(np.frombuffer(np.random.get_state()[1].tobytes(), dtype=np.uint8).copy()),
            "numpy_pos": int(np.random.get_state()[2]),
            "python": torch.tensor(list(random.getstate()[1]), dtype=torch.int64),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }

    def _set_rng_state(self, state: Mapping[str, Any]) -> None:
        torch.set_rng_state(state["torch"])
        keys = np.frombuffer(state["numpy"].numpy().tobytes(), dtype=np.uint32)
        np.random.set_state(("MT19937", keys, int(state["numpy_pos"]), 0, 0.0))
        python_state = tuple(int(x) for x in state["python"].tolist())
        random.setstate((3, python_state, None))
        if torch.cuda.is_available() and state.get("cuda"):
            torch.cuda.set_rng_state_all(state["cuda"])

    def _save(self, path: Path, stage: str, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
              epoch: int, step_in_epoch: int) -> None:
        if self.rank != 0:
            return
        state = {
            "checkpoint_version": CHECKPOINT_VERSION,
            "stage": stage,
            "protocol": self.protocol_name,
            "identity": dict(self.identity),
            "epoch": epoch,
            "step_in_epoch": step_in_epoch,
            "modules": {name: module.state_dict() for name, module in modules.items()},
            "optimizer": optimizer.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else {},
            "rng": self._rng_state(),
        }
        atomic_torch_save(state, path)

    def _load_checked(self, path: Path, stage: str) -> dict[str, Any]:
        state = load_checkpoint(path)
        if state.get("identity") != dict(self.identity) or state.get("protocol") != self.protocol_name:
            raise UserError(f"{path}: checkpoint belongs to {state.get('identity')} ({state.get('protocol')}), "
                            f"not to this run {self.identity} ({self.protocol_name}); use another --runs-dir or delete it")
        return state

    def _restore(self, path: Path, stage: str, modules: Mapping[str, nn.Module],
                 optimizer: torch.optim.Optimizer) -> tuple[int, int]:
        state = self._load_checked(path, stage)
        for name, module in modules.items():
            module.load_state_dict(state["modules"][name])
        optimizer.load_state_dict(state["optimizer"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self._set_rng_state(state["rng"])
        return int(state["epoch"]), int(state["step_in_epoch"])

    @staticmethod
    def _truncate_log(path: Path, last_step: int) -> None:
        """Drop the rows of steps after ``last_step`` (a killed run logged steps its last
        checkpoint does not hold; the resumed run logs them again)."""
        if not path.exists():
            return
        with path.open(newline="") as handle:
            rows = list(csv.DictReader(handle))
        kept = [row for row in rows if int(row["step"]) <= last_step]
        if len(kept) == len(rows):
            return
        fields = list(rows[0]) if rows else []
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=fields)
        writer.writeheader()
        writer.writerows(kept)
        atomic_write_text(path, buffer.getvalue())

    def _append_log(self, path: Path, row: Mapping[str, Any]) -> None:
        """One CSV row per optimiser step (``logs/<stage>.csv``), mirrored to TensorBoard
        (``tensorboard/<stage>``) when the ``tensorboard`` package is installed."""
        if self.rank != 0:
            return
        self._tensorboard_log(path.stem, row)
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists()
        with path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row), extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def _tensorboard_log(self, stage: str, row: Mapping[str, Any]) -> None:
        writer = self._tb_writers.get(stage)
        if writer is None and stage not in self._tb_writers:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # optional: the CSV log is the record
                writer = None
            else:
                writer = SummaryWriter(log_dir=str(self.run_dir / "tensorboard" / stage))
            self._tb_writers[stage] = writer
        if writer is None:
            return
        step = int(row["step"])
        for key, value in row.items():
            if key not in ("epoch", "step"):
                writer.add_scalar(key, float(value), step)
