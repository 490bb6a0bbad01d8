"""``lengthbench run`` / ``eval``: resolve names, prepare data, train, evaluate, write the record.

``run_method`` is the single path from a (method, dataset, preset, seed, options) choice to a run
record; ``compare`` calls it for each method × seed. A complete record with the same config hash
and seed is reused, never retrained. A run folder without a complete record (a run that was
stopped) is continued from its checkpoints by default, finished stages loaded, not retrained;
``RunConfig.resume=False`` (``--restart``) removes its training state first and trains anew.
Message lines go to stderr (``core.progress.say``); stdout is left to the tables and records.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from tabulate import tabulate

from lengthbench.backbones.layers.mamba import has_cuda_kernel
from lengthbench.core.config import RunConfig, WindowMode
from lengthbench.core.errors import DataError, UserError
from lengthbench.core.io import atomic_write_with
from lengthbench.core.method import Method, MethodContext
from lengthbench.core.presets import Preset
from lengthbench.core.progress import say
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.core.registry import BACKBONES, DATASETS, METHODS
from lengthbench.engine.allocator import retain_freed_memory, retained
from lengthbench.engine.distributed import barrier, broadcast_from_rank0
from lengthbench.engine.evaluate import evaluate
from lengthbench.engine.locks import run_lock
from lengthbench.engine.records import ResultStore, RunRecord, config_hash, file_sha256, loaded_revision
from lengthbench.engine.trainer import (
    CHECKPOINT_VERSION,
    Trainer,
    atomic_torch_save,
    dist_info,
    init_distributed_from_env,
    load_checkpoint,
    seed_everything,
)

__all__ = ["TrainData", "run_method", "format_record", "build_method", "model_configs", "data_identity",
           "load_trained_method", "resolve_device", "save_per_sample", "evaluate_record", "run_splits",
           "TRAINING_STATE", "remove_training_state"]

# What a run folder holds of an unfinished training, removed by ``--restart``.
TRAINING_STATE = ("checkpoints", "logs", "tensorboard", "model.pt", "per_sample.npz")


@dataclass
class TrainData:
    """The datasets a method's ``fit`` receives (Datasets of Samples)."""

    train: Any
    val: Any


def resolve_device(name: Optional[str]) -> torch.device:
    """``--device``: cpu, cuda or cuda:N (default cuda when available). Under torchrun every process
    takes its own GPU, ``cuda:$LOCAL_RANK``, whatever index was named (one GPU per rank)."""
    if name is None:
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise UserError(f"--device {name}: choose cpu or cuda")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {name}: no CUDA device is available here; use --device cpu")
    if name.startswith("cuda") and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
    return torch.device(name)


def model_configs(method: Method) -> dict[str, Any]:
    """The full configuration of every model a method builds (``{module path: dataclass fields}``):
    a change inside a backbone (its width, its initialisation, a flag) changes the config hash.
    A config class's ``HASH_NEUTRAL_DEFAULTS`` (``{field: value}``) names fields added later whose
    value there is the earlier behaviour: left out at that value, so earlier records keep their hash."""
    configs: dict[str, Any] = {}
    for name, root in method.modules().items():
        for path, module in root.named_modules(prefix=name):
            config = getattr(module, "config", None)
            if dataclasses.is_dataclass(config) and not isinstance(config, type):
                fields = dataclasses.asdict(config)
                # fields added after records existed, left out at the value that reproduces those records
                for field_name, neutral in getattr(type(config), "HASH_NEUTRAL_DEFAULTS", {}).items():
                    if fields.get(field_name) == neutral:
                        del fields[field_name]
                configs[path] = json.loads(json.dumps(fields, default=str))
    return configs


def run_splits(spec: RunConfig, preset: Preset, trained: bool) -> dict[str, tuple[str, Optional[int]]]:
    """The splits a run reads, ``{split: (windows, size)}``: val always (the standard window), train
    when the method trains. The one place that says so: identity, preparation and loading use it."""
    splits = {"val": (WindowMode.END.value, preset.val_size)}
    if trained:
        splits["train"] = (spec.windows.value, preset.train_size)
    return splits


def data_identity(spec: RunConfig, preset: Preset, trained: bool) -> dict[str, Any]:
    """The identity of the data a run trains and is scored on (``cache.split_identity`` per split)."""
    from lengthbench.data.cache import split_identity

    return {split: split_identity(spec.dataset, split, spec.data_root, windows, size)
            for split, (windows, size) in run_splits(spec, preset, trained).items()}


def record_finder(spec: RunConfig):
    """The ``MethodContext.find_record`` of a run: the ``record.json`` of a complete run of another
    method with its default options on the same dataset, backbone, preset, seed and data, in the
    same runs folder, trained on ``train_lengths`` with ``windows`` (default: this run's), whose
    checkpoint verifies; or None (also for a record that cannot be read: ``lengthbench runs``
    reports it). IT and DTO use it to find Ori's model (``baselines.ori.find_ori_record``). Rank 0
    looks and every process gets its answer (a collective: each rank calls ``find`` at the same
    point), so the ranks of a multi-process run never disagree."""

    def look(method: str, train_lengths: Sequence[int], windows: Optional[str]) -> Optional[Path]:
        other = spec.replace(method=method, options={}, train_lengths=tuple(train_lengths),
                             windows=windows or spec.windows, lengths=None)
        try:
            _, _, _, config = build_method(other)
            store = ResultStore(spec.runs_dir)
            record = store.get(method, spec.dataset, config_hash(config), spec.seed)
            if record is None or record.status != "complete" or not record.checkpoint:
                return None
            record.verified_checkpoint()
        except (UserError, DataError):
            return None
        return store.record_path(spec.dataset, method, record.config_hash, spec.seed)

    def find(method: str, *, train_lengths: Sequence[int], windows: Optional[str] = None) -> Optional[Path]:
        found = look(method, train_lengths, windows) if dist_info()[0] == 0 else None
        found = broadcast_from_rank0(None if found is None else str(found))
        return None if found is None else Path(found)

    return find


def build_method(spec: RunConfig, data: Optional[dict[str, Any]] = None) -> tuple[Method, Any, Preset, dict[str, Any]]:
    """Resolve names and options into (method, dataset spec, preset, config dict).

    The config holds everything that shapes a result and is hashed into the run's identity: the
    method, its options, the preset, the backbone name, size and full model configs, the training
    lengths and windows, and the data's identity (``data_identity``; pass ``data`` to take it from
    a record instead of the files, e.g. to re-evaluate where the training split is absent).
    """
    method_cls = METHODS.get(spec.method)
    dataset = DATASETS.get(spec.dataset)
    BACKBONES.get(spec.backbone)
    protocol = dataset.protocol
    preset = spec.resolved_preset()
    train_lengths = spec.train_lengths or protocol.lengths
    context = MethodContext(protocol=protocol, dataset=spec.dataset, backbone=spec.backbone,
                            backbone_size=preset.backbone_size, options=dict(spec.options),
                            train_lengths=tuple(train_lengths), seed=spec.seed, find_record=record_finder(spec))
    seed_everything(spec.seed)  # model initialisation is part of the seeded run
    method = method_cls(context)
    config = {
        "method": spec.method,
        "dataset": spec.dataset,
        "backbone": spec.backbone,
        "backbone_size": preset.backbone_size,
        "models": model_configs(method),
        "preset": preset.to_dict(),
        "options": {key: value for key, value in method.options.items()
                    if not (key in method.unhashed_defaults and value == method.unhashed_defaults[key])},
        "train_lengths": list(context.train_lengths),
        "windows": spec.windows.value,
    }
    if method.recipe_version:
        config["recipe_version"] = method.recipe_version
    if not method.needs_training:  # nothing is trained: only the options (and the data) shape the result
        config = {k: config[k] for k in ("method", "dataset", "options")}
    config["data"] = data if data is not None else data_identity(spec, preset, method.needs_training)
    return method, dataset, preset, config


def remove_training_state(run_dir: Path, log=say) -> list[Path]:
    """``--restart``: delete what an unfinished run left in ``run_dir`` (``TRAINING_STATE``: its
    checkpoints, step logs, TensorBoard files, model and per-sample files), each removal logged;
    the removed paths."""
    removed = []
    for name in TRAINING_STATE:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
        else:
            continue
        removed.append(path)
    if removed:
        log(f"--restart: deleted the unfinished run's {', '.join(p.name for p in removed)} in {run_dir}; "
            "training from scratch")
    return removed


def run_method(spec: RunConfig, log=say) -> RunRecord:
    """Train (unless a record exists), evaluate at every length, save and return the record.

    A complete record with the same config hash and seed is reused; lengths it lacks are
    evaluated from its checkpoint and added to it, without retraining. Without one, training
    continues from the run folder's checkpoints (``spec.resume``, the default), or, with
    ``spec.resume=False`` (``--restart``), starts over after ``remove_training_state``.
    """
    loaded_revision()  # the code this process runs, read before anything can land in the tree
    retain_freed_memory()  # faster CPU steps (1.07-1.5× measured), the same values (engine/allocator.py)
    method, dataset, preset, config = build_method(spec)
    protocol = dataset.protocol
    lengths = spec.lengths or protocol.lengths
    device = resolve_device(spec.device)
    init_distributed_from_env(device)  # before the lock: only rank 0 takes it
    store = ResultStore(spec.runs_dir)
    hash_ = config_hash(config)
    run_dir = store.run_dir(spec.dataset, spec.method, hash_, spec.seed)
    record_path = store.record_path(spec.dataset, spec.method, hash_, spec.seed)
    if dist_info()[0] != 0:  # every rank follows rank 0's decision; rank 0 holds the run's lock
        if broadcast_from_rank0(None) == "reuse":
            barrier()  # until rank 0 has added any missing lengths
            return store.load(record_path)
        return _train_and_evaluate(spec, method, dataset, preset, config, hash_, lengths, device, store, log)
    with run_lock(run_dir, log=log):
        existing = store.get(spec.method, spec.dataset, hash_, spec.seed)
        reuse = existing is not None and existing.status == "complete"
        if not reuse and not spec.resume:
            remove_training_state(run_dir, log)
        broadcast_from_rank0("reuse" if reuse else "train")
        if not reuse:
            return _train_and_evaluate(spec, method, dataset, preset, config, hash_, lengths, device, store, log)
        missing = [n for n in lengths if n not in existing.metrics]
        log(f"reusing {record_path} (same config hash {hash_})")
        if not spec.resume:
            log(f"--restart: the run is complete, nothing to restart; delete {run_dir} to train it again")
        record = _extend_record(existing, method, spec, preset, missing, device, store, log) if missing else existing
        barrier()
        return record


def _load_trained(method: Method, record: RunRecord, checkpoint: Optional[str] = None) -> None:
    """Load a record's checkpoint (or ``checkpoint``, which must be the same file by digest) into
    ``method``, checked to be this method and config."""
    if not method.needs_training:
        return
    try:
        path = record.verified_checkpoint(checkpoint)
    except DataError as error:
        raise UserError(str(error)) from None
    state = load_checkpoint(path)
    if (state.get("method"), state.get("config_hash"), state.get("seed")) != (record.method, record.config_hash,
                                                                               record.seed):
        raise UserError(f"{path}: checkpoint of {state.get('method')} / {state.get('config_hash')} / seed "
                        f"{state.get('seed')}, not of this run "
                        f"({record.method} / {record.config_hash} / seed {record.seed})")
    method.load_state_dict(state["modules"])


def _extend_record(record: RunRecord, method: Method, spec: RunConfig, preset: Preset, missing: Sequence[int],
                   device: torch.device, store: ResultStore, log) -> RunRecord:
    from lengthbench.data.cache import load_split

    _load_trained(method, record)
    method.to(device)
    windows, size = run_splits(spec, preset, trained=False)["val"]
    val = load_split(spec.dataset, "val", data_root=spec.data_root, cache_dir=spec.cache_dir, windows=windows,
                     size=size, workers=spec.workers or 1)
    result = evaluate(method, val, method.protocol, missing, batch_size=preset.eval_batch_size, device=device,
                      progress="eval val")
    record.metrics.update(result.metrics)
    record.backfill_metrics.update(result.backfill)
    record.notes["lengths_evaluated"] = sorted(record.metrics)
    per_sample_path = store.run_dir(record.dataset, record.method, record.config_hash, record.seed) / "per_sample.npz"
    merged = dict(np.load(per_sample_path)) if per_sample_path.exists() else {}
    merged.update(_in_order_of(merged.get("scenario_id"), result.per_sample, per_sample_path))
    save_per_sample(per_sample_path, merged)
    path = store.save(record)
    log(f"added lengths {list(missing)} to {path}")
    return record


def _split_rank0_first(spec: RunConfig, split: str, windows: str, size: Optional[int], workers: int):
    """A split's cached Samples; under torchrun rank 0 prepares (or verifies) the cache while the
    other ranks wait, then they open it: no two processes build one cache."""
    from lengthbench.data.cache import load_split

    def load(quiet: bool = False):
        quiet_log = {"log": None} if quiet else {}
        return load_split(spec.dataset, split, data_root=spec.data_root, cache_dir=spec.cache_dir, windows=windows,
                          size=size, workers=workers, **quiet_log)

    if dist_info()[1] == 1:
        return load()
    if dist_info()[0] == 0:
        data = load()
        barrier()
        return data
    barrier()
    return load(quiet=True)  # already prepared by rank 0: only verified


def _train_and_evaluate(spec: RunConfig, method: Method, dataset, preset: Preset, config: dict, hash_: str,
                        lengths: Sequence[int], device: torch.device, store: ResultStore, log) -> RunRecord:

    protocol = dataset.protocol
    timings: dict[str, float] = {}
    started = time.perf_counter()
    workers = spec.workers or 1
    splits = run_splits(spec, preset, method.needs_training)
    val = _split_rank0_first(spec, "val", *splits["val"], workers)
    run_dir = store.run_dir(spec.dataset, spec.method, hash_, spec.seed)
    trainer = Trainer(preset, run_dir, device, seed=spec.seed, resume=spec.resume, protocol_name=protocol.name,
                      identity={"method": spec.method, "config_hash": hash_}, log=log, val_data=val,
                      val_protocol=protocol)
    checkpoint: Optional[Path] = None
    checkpoint_sha256: Optional[str] = None
    if method.needs_training:
        train = _split_rank0_first(spec, "train", *splits["train"], workers)
        timings["data_s"] = time.perf_counter() - started
        method.to(device)
        method.fit(TrainData(train=train, val=val), trainer)
        checkpoint = run_dir / "model.pt"
        if trainer.rank == 0:
            atomic_torch_save({"checkpoint_version": CHECKPOINT_VERSION, "method": spec.method,
                               "config_hash": hash_, "seed": spec.seed, "modules": method.state_dict()}, checkpoint)
            checkpoint_sha256 = file_sha256(checkpoint)
    method.to(device)
    rank, world = dist_info()
    result = evaluate(method, val, protocol, lengths, batch_size=preset.eval_batch_size, device=device,
                      rank=rank, world=world, progress="eval val")
    timings.update(trainer.timings)
    timings["eval_s"] = result.seconds
    timings["total_s"] = time.perf_counter() - started
    record = RunRecord(method=spec.method, dataset=spec.dataset, protocol=_protocol_dict(protocol),
                       config=config, seed=spec.seed, metrics=result.metrics, backfill_metrics=result.backfill,
                       config_hash=hash_, timings=timings, training=trainer.training_record(),
                       checkpoint=checkpoint.name if checkpoint else None,  # relative to the record's folder
                       checkpoint_sha256=checkpoint_sha256,
                       notes={**method.record_notes(), "world_size": world, "device": str(device),
                              "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
                              "cuda_scan_kernel": device.type == "cuda" and has_cuda_kernel(),
                              "amp": bool(preset.amp and device.type == "cuda"),
                              "malloc_retained": retained(),  # engine/allocator.py: CPU timings depend on it
                              "eval_split": "val", "lengths_evaluated": list(lengths)})
    if rank == 0:
        save_per_sample(run_dir / "per_sample.npz", result.per_sample)
        path = store.save(record)
        log(f"wrote {path}")
    return record


def _in_order_of(ids: Optional[np.ndarray], values: dict, path: Path) -> dict:
    """Per-sample ``values`` reordered to the scenario order ``ids`` of an existing file (a
    multi-process run saves its ranks' slices in rank order); a ``DataError`` when the scenarios
    differ. ``values`` as they are when there is no file yet."""
    if ids is None:
        return values
    new_ids = values["scenario_id"]
    if len(ids) != len(new_ids) or set(ids.tolist()) != set(new_ids.tolist()):
        raise DataError(path, "its scenarios are not those of this evaluation (another split or size); "
                              "delete it and rerun to evaluate every length again")
    position = {scenario: i for i, scenario in enumerate(new_ids.tolist())}
    order = np.array([position[scenario] for scenario in ids.tolist()], dtype=np.int64)
    return {key: value[order] for key, value in values.items()}


def save_per_sample(path: Path, values: dict) -> None:
    """Per-sample metric values beside the record (``"<obs_len>/<metric>"`` arrays and
    ``scenario_id``), for paired significance tests; written atomically."""
    atomic_write_with(path, lambda tmp: np.savez_compressed(tmp, **values))


def _protocol_dict(protocol: TruncationProtocol) -> dict[str, Any]:
    return {"name": protocol.name, "hz": protocol.hz, "step": protocol.step, "t_obs": protocol.t_obs,
            "t_fut": protocol.t_fut, "lengths": list(protocol.lengths)}


def format_record(record: RunRecord) -> str:
    """A per-length table: minADE_6 / minFDE_6 / MR_6 and the K=1 columns."""
    columns = ["minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6", "minADE_1", "minFDE_1", "MR_1"]
    rows = [[length] + [record.metrics[length].get(c, float("nan")) for c in columns]
            + [int(record.metrics[length].get("count", 0))] for length in sorted(record.metrics)]
    title = f"{record.method} on {record.dataset} (seed {record.seed}, config {record.config_hash})"
    table = tabulate(rows, headers=["obs_len"] + columns + ["n"], floatfmt=".3f")
    text = f"{title}\n{table}"
    if record.backfill_metrics:
        bcols = sorted({k for v in record.backfill_metrics.values() for k in v if k != "count"})
        brows = [[length] + [record.backfill_metrics[length].get(c, float("nan")) for c in bcols]
                 for length in sorted(record.backfill_metrics)]
        text += "\nbackfill (hidden past; FDE at the oldest step)\n" + tabulate(brows, headers=["obs_len"] + bcols,
                                                                                floatfmt=".3f")
    return text


def load_trained_method(record: RunRecord, record_path: str | os.PathLike = "<record>",
                        checkpoint: Optional[str] = None, data_root: Optional[str] = None,
                        cache_dir: Optional[str] = None) -> tuple[Method, Any, Preset]:
    """``(method, dataset spec, preset)`` rebuilt from a record, weights loaded from its checkpoint
    (or ``checkpoint``, which must have the record's digest). The data identity is the record's:
    re-evaluating needs neither the training split nor the original paths."""
    spec = RunConfig.from_record(record, data_root, cache_dir)
    method, dataset, preset, config = build_method(spec, data=record.config.get("data"))
    if config_hash(config) != record.config_hash:
        raise UserError(f"{record_path}: its config does not rebuild to hash {record.config_hash}; "
                        "it was written by another lengthbench version")
    _load_trained(method, record, checkpoint)
    return method, dataset, preset


def evaluate_record(record: RunRecord, lengths: Optional[Sequence[int]] = None, split: str = "val",
                    checkpoint: Optional[str] = None, data_root: Optional[str] = None,
                    cache_dir: Optional[str] = None, device: Optional[str] = None,
                    per_sample_path: Optional[Path] = None, size: Optional[int] = None) -> RunRecord:
    """Evaluate a recorded run's model at ``lengths`` (default: the protocol's) on ``split`` (its
    first ``size`` scenes; default: the preset's ``val_size`` for val, as the run was scored, else
    the whole split, so that every record scored on test sees the same scenes); the result as a
    record (not saved), metrics from this evaluation only; its per-sample values written to
    ``per_sample_path`` when given."""
    from lengthbench.data.cache import load_split

    method, dataset, preset = load_trained_method(record, record.location or "<record>", checkpoint,
                                                  data_root, cache_dir)
    protocol = dataset.protocol
    target = resolve_device(device)
    method.to(target)
    data = load_split(record.dataset, split, data_root=data_root, cache_dir=cache_dir,
                      windows=WindowMode.END.value,
                      size=size if size is not None else preset.val_size if split == "val" else None)
    result = evaluate(method, data, protocol, tuple(lengths or protocol.lengths), batch_size=preset.eval_batch_size,
                      device=target, progress=f"eval {split}")
    if per_sample_path is not None:
        save_per_sample(per_sample_path, result.per_sample)
    return RunRecord(method=record.method, dataset=record.dataset, protocol=record.protocol, config=record.config,
                     seed=record.seed, metrics=result.metrics, backfill_metrics=result.backfill,
                     config_hash=record.config_hash)
