"""The one trainer every method uses: ``EpochTrainer``, the loop behind the ``Trainer`` protocol.

A method declares its stages (``EpochTrainer.plan``: each stage's budget in optimiser updates
under the preset's protocol, ``core.budget``) and describes *what* to optimise with a ``TrainTask``
(``lengthbench.engine.trainer_protocol``); ``EpochTrainer.fit`` does the rest: AdamW with DeMo's
weight-decay grouping (``optim``), a learning rate per update (linear warm-up, then cosine decay
over the stage's own updates), gradient clipping, optional AMP on GPU, single process or several
under ``torchrun`` (``distributed``), checkpoints every epoch (and every N batches) holding
everything needed to resume exactly (``checkpoint``), CSV logs (``step_log``), progress on stderr
(``core.progress``), and a clear stop on a NaN/inf loss.

A stage runs for exactly its planned updates: whole passes over the training data, the last one
partial when the budget ends inside it. The trainer counts what it does (``progress``: updates
taken, batches, samples, seconds) and, with ``Preset.val_curve``, scores the stage's model on the
val split at the end of every epoch (``TrainTask.val_predict`` at ``val_length``), under the
RNG state of training restored afterwards, so the curve changes nothing. ``training_record()`` is
the run record's ``training`` section.

Multi-stage methods call ``fit`` once per stage with a distinct ``stage`` name; a stage whose
final checkpoint exists is loaded, not retrained (its counts come from that checkpoint), so a
rerun (``resume``, the default) continues a killed run in whatever stage it died; the runner's
``--restart`` removes the checkpoints first. Progress goes to stderr (``core.progress``): a bar per
epoch on a terminal, a line at least every minute elsewhere. Each rank takes a disjoint slice of
one seeded permutation per epoch, like ``DistributedSampler``.
"""

from __future__ import annotations

import contextlib
import math
import random
import time
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from lengthbench.core.budget import StageBudget, StagePlan, TrainingPlan, plan_budget
from lengthbench.core.errors import UserError
from lengthbench.core.presets import Preset
from lengthbench.core.progress import Progress, say
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.data.sample import collate, loader_options, to_device
from lengthbench.engine.checkpoint import (
    CHECKPOINT_VERSION,
    StageCheckpoints,
    atomic_torch_save,
    load_checkpoint,
    rng_state,
    set_rng_state,
)
from lengthbench.engine.distributed import ReplicaSync, dist_info, gather_to_rank0, init_distributed_from_env
from lengthbench.engine.evaluate import evaluate
from lengthbench.engine.optim import LRSchedule, param_groups, warmup_cosine_lr
from lengthbench.engine.progress import StageProgress, training_record
from lengthbench.engine.records import loaded_revision
from lengthbench.engine.step_log import StepLog, natural_key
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


@contextlib.contextmanager
def _restart_hint() -> Iterator[None]:
    """A checkpoint that cannot be resumed from (another run's, corrupt): its error says how to start over."""
    try:
        yield
    except UserError as error:
        raise UserError(f"{error}; or rerun with --restart to start this run over") from None


class _EpochOrder:
    """The deterministic sample order of one epoch: a permutation seeded by (seed, stage's order
    key, epoch), sliced per rank, so a resumed run replays exactly the batches it had not seen.
    The key is the stage's name unless its task names another (``TrainTask.order_key``)."""

    def __init__(self, size: int, seed: int, key: str, rank: int, world: int) -> None:
        self.size, self.seed, self.key, self.rank, self.world = size, seed, key, rank, world

    def indices(self, epoch: int) -> list[int]:
        stage_key = sum(ord(c) * 31**i for i, c in enumerate(self.key)) % 2**31
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + stage_key * 1009 + epoch)
        order = torch.randperm(self.size, generator=generator).tolist()
        per_rank = len(order) // self.world  # equal shares: every rank takes the same number of steps
        return order[self.rank * per_rank:(self.rank + 1) * per_rank]


class _Stage:
    """The state of one ``fit`` call: its optimiser, schedule, budget and counts (a ``StepControl``)."""

    def __init__(self, trainer: "EpochTrainer", budget: StageBudget, modules: dict[str, nn.Module],
                 progress: StageProgress, lr_scale: float = 1.0) -> None:
        preset = trainer.preset
        self.trainer, self.stage, self.modules, self.step = trainer, budget.stage, modules, 0
        self.budget, self.progress = budget, progress
        self.schedule = LRSchedule.for_stage(preset, budget.updates).scaled(lr_scale)
        self.params = [p for m in modules.values() for p in m.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(param_groups(modules, preset.weight_decay), lr=preset.lr)
        # AMP is bfloat16 autocast: bf16 has fp32's exponent range, so no loss scaling (and no
        # GradScaler, whose per-rank skipped steps would let replicas diverge) is needed.
        self.use_amp = preset.amp and trainer.device.type == "cuda"
        self.scaler: Optional[torch.amp.GradScaler] = None

    @property
    def updates_left(self) -> int:
        return self.budget.updates - self.progress.updates

    def autocast(self) -> ContextManager[None]:
        return torch.autocast(device_type=self.trainer.device.type, dtype=torch.bfloat16, enabled=self.use_amp)

    def _diverged(self, value: float) -> TrainingDivergedError:
        return TrainingDivergedError(
            f"[{self.stage}] loss became {value} at step {self.step}; training stopped, the last good checkpoint "
            f"is kept in {self.trainer.checkpoints.folder(self.stage)}; lower the learning rate or check the data")

    def backward_and_step(self, loss: torch.Tensor, grad_hook: Optional[Callable[[], None]] = None,
                          checked: bool = False) -> None:
        """Backward, average gradients across ranks, optional gradient hook, this update's learning
        rate, clip, step, count (``checked``: the caller has already seen that ``loss`` is finite)."""
        if self.updates_left <= 0:
            raise RuntimeError(f"[{self.stage}] an optimiser update beyond the stage's budget of "
                               f"{self.budget.updates}: a custom step takes at most control.updates_left updates")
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
        lr = self.schedule.at(self.progress.updates)
        for group in optimizer.param_groups:
            group["lr"] = lr
        optimizer.step()
        self.progress.updates += 1

    def run(self, task: TrainTask, batch: dict, epoch: int) -> dict[str, float]:
        """One batch: the task's custom step, or its loss under autocast and one update."""
        if task.custom_step is not None:
            before, expected = self.progress.updates, min(self.budget.updates_per_batch, self.updates_left)
            values = dict(task.custom_step(batch, epoch, self.step, self))
            if self.progress.updates - before != expected:
                raise RuntimeError(f"[{self.stage}] the custom step took {self.progress.updates - before} optimiser "
                                   f"updates, {expected} expected (updates_per_batch, or control.updates_left)")
            return values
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
        """Rank 0 writes the checkpoint, with every rank's RNG state (each rank draws its own dropout)
        and the stage's counts."""
        rng_by_rank = gather_to_rank0(rng_state())
        if self.trainer.rank == 0:
            self.trainer.checkpoints.save(path, self.stage, self.modules, self.optimizer, self.scaler, epoch,
                                          step_in_epoch, rng_by_rank=rng_by_rank, progress=self.progress.state())


class _StageModel:
    """A stage's model as ``engine.evaluate`` scores a method: ``predict`` and ``train_mode``."""

    def __init__(self, task: TrainTask, modules: dict[str, nn.Module]) -> None:
        self.predict, self.modules = task.val_predict, modules

    def train_mode(self, training: bool) -> None:
        for module in self.modules.values():
            module.train(training)


class EpochTrainer:
    """Trains ``TrainTask``s under one preset, writing checkpoints and logs into ``run_dir``.

    Implements the ``Trainer`` protocol (``plan``, ``fit``, ``adopt``, ``log``, ``log_rows``,
    ``default_epochs``); ``rank``, ``timings``, ``final_checkpoint`` and ``training_record`` are for
    the runner and tests, not for methods.

    Args:
        preset: the training settings.
        run_dir: the run's folder (``checkpoints/`` and ``logs/`` go inside).
        device: where to train.
        seed: the run's seed.
        resume: continue from the newest checkpoint of each stage (a finished stage is loaded); False
            ignores existing checkpoints (the runner's ``--restart`` removes them first).
        protocol_name: stored in checkpoints so one of another protocol is refused.
        identity: a dict (method, config hash) stored in checkpoints and checked on resume.
        log: where message lines go (default stderr, ``core.progress.say``).
        val_data: the val split the val curve is scored on (None: no curve, whatever the preset).
        val_protocol: the dataset's ``TruncationProtocol`` (truncates the val batches).
    """

    def __init__(self, preset: Preset, run_dir: Path, device: torch.device, seed: int = 0,
                 resume: bool = False, protocol_name: str = "", identity: Optional[dict] = None,
                 log: Callable[[str], None] = say, val_data: Optional[Dataset] = None,
                 val_protocol: Optional[TruncationProtocol] = None) -> None:
        self.preset = preset
        self.device = device
        self.seed = seed
        self.resume = resume
        self.log = log
        self.val_data, self.val_protocol = val_data, val_protocol
        distributed = init_distributed_from_env(device)
        self.rank, self.world = dist_info()
        self.sync = ReplicaSync(distributed, self.world)
        self.checkpoints = StageCheckpoints(Path(run_dir), protocol_name, identity)
        self.step_log = StepLog(Path(run_dir), enabled=self.rank == 0)
        self.timings: dict[str, float] = {}
        self._plan: Optional[TrainingPlan] = None
        self._planned = False  # a method declared its stages (else each fit plans itself)
        self._progress: dict[str, StageProgress] = {}

    # ----------------------------------------------------------------- the Trainer protocol
    @property
    def default_epochs(self) -> int:
        return self.preset.epochs

    def log_rows(self, stage: str) -> list[dict[str, Any]]:
        return self.step_log.rows(stage)

    def plan(self, stages: Sequence[StagePlan], data: Dataset) -> TrainingPlan:
        """Every stage's budget under the preset's protocol, the steps per epoch taken from ``data``;
        ``fit`` then trains exactly these stages."""
        self._plan = plan_budget(stages, self.preset.budget, epochs=self.preset.epochs,
                                 steps_per_epoch=self._steps_per_epoch(data, stages[0].stage if stages else "plan"),
                                 updates=self.preset.updates)
        self._planned = True
        return self._plan

    def fit(self, task: TrainTask, train_data: Dataset, stage: str = "main", epochs: Optional[int] = None) -> None:
        """Train ``task`` on ``train_data`` as ``stage`` for the stage's planned updates (see ``plan``;
        ``epochs``: for a stage without a plan only), the LR schedule spanning them."""
        budget = self._stage_budget(task, train_data, stage, epochs)
        modules = {name: module.to(self.device) for name, module in task.modules.items()}
        for module in task.frozen.values():
            module.to(self.device).eval()
            for param in module.parameters():
                param.requires_grad_(False)
        final = self.checkpoints.final(stage)
        if self.resume and final.exists():
            with _restart_hint():
                state = self.checkpoints.load_modules(final, modules)
            self._progress[stage] = StageProgress.start(budget, state.get("progress"))
            self._progress[stage].loaded = True
            self.log(f"[{stage}] already trained; loaded {final} (--restart retrains)")
            return

        seed_everything(self.seed)
        progress = StageProgress.start(budget)
        run = _Stage(self, budget, modules, progress, task.lr_scale)
        order = _EpochOrder(len(train_data), self.seed, task.order_key or stage, self.rank, self.world)
        steps_per_epoch = budget.steps_per_epoch
        start_epoch, start_step = 0, 0
        latest = self.checkpoints.latest(stage)
        if self.resume and latest.exists():
            with _restart_hint():
                start_epoch, start_step, saved = self.checkpoints.restore(latest, modules, run.optimizer,
                                                                          run.scaler, rank=self.rank)
            run.progress = progress = StageProgress.start(budget, saved)
            self.log(f"[{stage}] resuming from {latest} at epoch {start_epoch}, step {start_step} "
                     f"({progress.updates} of {budget.updates} updates done; --restart starts over)")
        else:
            self.sync.broadcast_parameters(modules.values())
            if self.world > 1:  # equal weights, independent dropout: every rank its own RNG stream
                seed_everything(self.seed + RANK_SEED_STRIDE * self.rank)

        progress.begin_segment(loaded_revision())
        run.step = start_epoch * steps_per_epoch + start_step
        self.step_log.truncate(stage, run.step)
        started = time.perf_counter()
        epochs_total = budget.num_epochs
        shown = Progress(f"train {stage}", budget.batches, initial=run.step, enabled=self.rank == 0,
                         detail=f"epoch {min(start_epoch + 1, epochs_total)}/{epochs_total}")
        with shown:
            for epoch in range(start_epoch, epochs_total):
                first = start_step if epoch == start_epoch else 0
                in_epoch = budget.batches_in_epoch(epoch)
                shown.segment(f"epoch {epoch + 1}/{epochs_total}", total=in_epoch, initial=first)
                self._train_epoch(task, run, train_data, order, epoch, first, in_epoch, latest, shown)
        if progress.updates != budget.updates:
            raise RuntimeError(f"[{stage}] took {progress.updates} optimiser updates, planned {budget.updates}: a "
                               f"custom step must take updates_per_batch={budget.updates_per_batch} per batch "
                               "(control.updates_left on the last one)")
        self.timings[f"train_{stage}_s"] = self.timings.get(f"train_{stage}_s", 0.0) + time.perf_counter() - started
        run.save(final, epochs_total, 0)
        self._progress[stage] = progress

    def adopt(self, stage: str, counts: Mapping[str, Any], source: str) -> None:
        """Count the planned ``stage`` as trained in another run (``source``), whose model the method
        has loaded; ``counts``: that training's (``StageProgress.state`` keys). Nothing is trained."""
        if not self._planned or stage not in self._plan:
            raise ValueError(f"stage {stage!r}: only a stage of the method's training plan can be adopted")
        progress = StageProgress.start(self._plan[stage], counts)
        progress.loaded, progress.adopted_from = True, str(source)
        self._progress[stage] = progress
        counted = f"{progress.updates} updates there" if "updates" in counts else "its record holds no training counts"
        self.log(f"[{stage}] taken from {source} ({counted}; not trained again)")

    def _train_epoch(self, task: TrainTask, run: _Stage, train_data: Dataset, order: _EpochOrder, epoch: int,
                     first: int, in_epoch: int, latest: Path, shown: Progress) -> None:
        """Epoch ``epoch`` from its batch ``first`` to ``in_epoch``: steps, step log, mid-epoch
        checkpoints, the val point, the epoch's log line and its checkpoint."""
        stage, progress, modules = run.stage, run.progress, run.modules
        segment = time.perf_counter()
        if task.on_epoch_start is not None:
            task.on_epoch_start(epoch)
        for module in modules.values():
            module.train()
        loader = self._loader(train_data, order.indices(epoch), first, in_epoch)
        epoch_losses: dict[str, float] = {}
        samples = self.preset.batch_size * self.world
        for offset, batch in enumerate(loader):
            step_in_epoch = first + offset
            lr = run.schedule.at(progress.updates)  # the batch's (first) update's rate, for the log
            values = run.run(task, to_device(batch, self.device), epoch)
            run.step += 1
            progress.batches += 1
            progress.samples += samples
            for key, value in values.items():
                epoch_losses[key] = epoch_losses.get(key, 0.0) + float(value)
            self.step_log.append(stage, {"epoch": epoch, "step": run.step, "lr": lr, "updates": progress.updates,
                                         **values})
            shown.update(1, samples=samples, **({"loss": values["total"]} if "total" in values else {}))
            every = self.preset.checkpoint_every_steps
            if every and run.step % every == 0 and step_in_epoch + 1 < in_epoch:
                progress.seconds += time.perf_counter() - segment
                segment = time.perf_counter()
                run.save(latest, epoch, step_in_epoch + 1)
        self.sync.average_buffers(modules)
        self.step_log.flush(stage)
        progress.seconds += time.perf_counter() - segment
        point = self._val_point(task, modules, progress, epoch)
        self._log_epoch(stage, epoch, run.budget.num_epochs, epoch_losses, len(loader), progress, point)
        segment = time.perf_counter()
        run.save(latest, epoch + 1, 0)
        progress.seconds += time.perf_counter() - segment

    # ----------------------------------------------------------------- for the runner and tests
    def final_checkpoint(self, stage: str) -> Path:
        return self.checkpoints.final(stage)

    def training_record(self) -> dict[str, Any]:
        """The run record's ``training`` section (``progress.training_record``): the protocol and every
        trained model's updates, samples, seconds, stages and val curve; ``{}`` before any ``fit``."""
        return training_record(self._plan, list(self._progress.values()), batch_size=self.preset.batch_size,
                               world_size=self.world, warmup_fraction=self.preset.warmup_epochs / self.preset.epochs)

    # ----------------------------------------------------------------- internals
    def _steps_per_epoch(self, data: Dataset, stage: str) -> int:
        if len(data) < self.preset.batch_size * self.world:
            raise UserError(f"[{stage}] {len(data)} training samples are fewer than one batch "
                            f"({self.preset.batch_size} × {self.world} processes); use more data or a smaller batch")
        return (len(data) // self.world) // self.preset.batch_size

    def _stage_budget(self, task: TrainTask, data: Dataset, stage: str, epochs: Optional[int]) -> StageBudget:
        """The stage's budget from the method's plan, or (no plan) a plan of this one deployed stage."""
        if not self._planned:
            plan = plan_budget([StagePlan(stage, model=stage, epochs=epochs, updates_per_batch=task.updates_per_batch)],
                               self.preset.budget, epochs=self.preset.epochs,
                               steps_per_epoch=self._steps_per_epoch(data, stage), updates=self.preset.updates)
            previous = self._plan.stages if self._plan is not None else ()
            self._plan = TrainingPlan(plan.protocol, plan.target_updates, plan.steps_per_epoch,
                                      tuple(b for b in previous if b.stage != stage) + plan.stages)
            return plan[stage]
        if stage not in self._plan:
            raise ValueError(f"stage {stage!r} is not in the method's training plan (stages: "
                             f"{', '.join(b.stage for b in self._plan.stages)})")
        if epochs is not None:
            raise ValueError(f"stage {stage!r}: its budget comes from the plan; give epochs in its StagePlan")
        budget = self._plan[stage]
        if task.updates_per_batch != budget.updates_per_batch:
            raise ValueError(f"stage {stage!r}: the task takes {task.updates_per_batch} updates per batch, its "
                             f"StagePlan {budget.updates_per_batch}")
        if self._steps_per_epoch(data, stage) != budget.steps_per_epoch:
            raise ValueError(f"stage {stage!r}: trained on other data than the plan was made for")
        return budget

    def _val_point(self, task: TrainTask, modules: dict[str, nn.Module], progress: StageProgress,
                   epoch: int) -> Optional[dict[str, Any]]:
        """Score the stage's model on the val split at its deployed length (with ``Preset.val_curve``
        and a ``val_predict``); the point is added to ``progress``. Training's RNG state is restored
        afterwards, so a run with the curve trains exactly like one without."""
        if not self.preset.val_curve or task.val_predict is None or self.val_data is None or self.val_protocol is None:
            return None
        started = time.perf_counter()
        saved = rng_state()
        try:
            result = evaluate(_StageModel(task, modules), self.val_data, self.val_protocol,
                              (task.val_length,), batch_size=self.preset.eval_batch_size, device=self.device,
                              rank=self.rank, world=self.world, progress=f"val curve {progress.stage}", announce=False)
        finally:
            set_rng_state(saved)
        metrics = result.metrics[int(task.val_length)]
        point = {"epoch": epoch + 1, "updates": progress.updates, "samples": progress.samples,
                 "obs_len": int(task.val_length), "minADE_6": metrics["minADE_6"], "minFDE_6": metrics["minFDE_6"]}
        progress.val_curve.append(point)
        progress.val_seconds += time.perf_counter() - started
        return point

    def _loader(self, data: Dataset, indices: list[int], first: int, steps: int) -> DataLoader:
        """The epoch's remaining batches, from step ``first`` to ``steps``."""
        size = self.preset.batch_size
        batches = [indices[i * size:(i + 1) * size] for i in range(first, steps)]
        # A private generator: creating the loader's iterator draws a base seed, and from the
        # global RNG that draw would shift dropout after a mid-epoch resume.
        return DataLoader(data, batch_sampler=batches, collate_fn=collate, generator=torch.Generator(),
                          **loader_options(self.device))

    def _log_epoch(self, stage: str, epoch: int, epochs: int, sums: dict[str, float], batches: int,
                   progress: StageProgress, point: Optional[dict[str, Any]]) -> None:
        if self.rank != 0:
            return
        means = {k: v / max(batches, 1) for k, v in sums.items()}
        shown = sorted(means, key=lambda k: (k != "total", natural_key(k)))  # total, then pred_L5 before pred_L10
        summary = " ".join(f"{k}={means[k]:.4f}" for k in shown if k == "total" or len(means) <= 6)
        line = f"[{stage}] epoch {epoch + 1}/{epochs} {summary} (updates {progress.updates}/{progress.planned_updates})"
        if point is not None:
            line += f" val@{point['obs_len']} minADE_6={point['minADE_6']:.3f} minFDE_6={point['minFDE_6']:.3f}"
        self.log(line)


Trainer = EpochTrainer
"""The name the runner builds the trainer by (``lengthbench.engine.runner``); the same class as
``EpochTrainer``. Methods type against the protocol, ``lengthbench.engine.trainer_protocol.Trainer``."""
