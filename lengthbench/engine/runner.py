"""``lengthbench run`` / ``eval``: resolve names, prepare data, train, evaluate, write the record.

``run_method`` is the single path from a (method, dataset, preset, seed, options) choice to a run
record; ``compare`` calls it for each method × seed. A complete record with the same config hash
and seed is reused, never retrained.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from tabulate import tabulate

from lengthbench.core.errors import DataError, UserError
from lengthbench.engine.locks import run_lock
from lengthbench.engine.evaluate import evaluate
from lengthbench.core.method import Method, MethodContext, parse_set_options
from lengthbench.core.presets import Preset, default_preset_name, get_preset
from lengthbench.core.protocol import TruncationProtocol, parse_lengths
from lengthbench.core.registry import BACKBONES, DATASETS, METHODS
from lengthbench.engine.records import ResultStore, RunRecord, config_hash, file_sha256
from lengthbench.engine.trainer import (CHECKPOINT_VERSION, Trainer, atomic_torch_save, dist_info, init_distributed_from_env,
                               load_checkpoint, seed_everything)

__all__ = ["RunSpec", "TrainData", "run_method", "run_from_args", "eval_from_args", "format_record", "build_method",
           "spec_from_record", "load_trained_method"]


@dataclass
class TrainData:
    """The datasets a method's ``fit`` receives (Datasets of Samples)."""

    train: Any
    val: Any


@dataclass
class RunSpec:
    """One run's choices, as the user gave them."""

    method: str
    dataset: str
    seed: int = 0
    preset: Optional[str] = None
    backbone: str = "demo"
    data_root: Optional[str] = None
    cache_dir: Optional[str] = None
    runs_dir: Optional[str] = None
    lengths: Optional[str] = None
    train_lengths: Optional[str] = None
    windows: str = "end"
    set_options: Sequence[str] = ()
    device: Optional[str] = None
    workers: Optional[int] = None
    resume: bool = False


def _parse_lengths(text: Optional[str], protocol: TruncationProtocol, flag: str,
                   min_obs_len: int = 1) -> Optional[tuple[int, ...]]:
    if text is None:
        return None
    try:
        lengths = parse_lengths(text, protocol)
    except ValueError as error:
        raise UserError(str(error).replace("--lengths", flag)) from None
    if lengths[0] < min_obs_len:
        raise UserError(f"{flag}: length {lengths[0]} is too short for this dataset: its velocities and headings are "
                        f"derived from positions, which needs {min_obs_len} visible steps; give lengths >= {min_obs_len}")
    return lengths


def _split_overrides(pairs: Sequence[str]) -> tuple[dict[str, str], dict[str, str]]:
    """``--set`` pairs → (preset overrides, method options); ``preset.x=…`` go to the preset."""
    options = parse_set_options(list(pairs))
    preset = {k.removeprefix("preset."): v for k, v in options.items() if k.startswith("preset.")}
    method = {k: v for k, v in options.items() if not k.startswith("preset.")}
    return preset, method


def resolve_device(name: Optional[str]) -> torch.device:
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available here; use --device cpu")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise UserError(f"--device {name}: choose cpu or cuda")
    return torch.device(name)


def model_configs(method: Method) -> dict[str, Any]:
    """The full configuration of every model a method builds (``{module path: dataclass fields}``):
    a change inside a backbone (its width, its initialisation, a flag) changes the config hash."""
    configs: dict[str, Any] = {}
    for name, root in method.modules().items():
        for path, module in root.named_modules(prefix=name):
            config = getattr(module, "config", None)
            if dataclasses.is_dataclass(config) and not isinstance(config, type):
                configs[path] = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    return configs


def data_identity(spec: RunSpec, dataset: Any, preset: Preset, trained: bool) -> dict[str, Any]:
    """The identity of the data a run trains and is scored on (``cache.split_identity`` per split)."""
    from lengthbench.data.cache import split_identity

    identity = {"val": split_identity(spec.dataset, "val", spec.data_root, "end", preset.val_size)}
    if trained:
        identity["train"] = split_identity(spec.dataset, "train", spec.data_root, spec.windows, preset.train_size)
    return identity


def build_method(spec: RunSpec, data: Optional[dict[str, Any]] = None) -> tuple[Method, Any, Preset, dict[str, Any]]:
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
    preset_over, method_over = _split_overrides(spec.set_options)
    preset = get_preset(spec.preset or default_preset_name(dataset.kind)).with_overrides(preset_over)
    train_lengths = _parse_lengths(spec.train_lengths, protocol, "--train-lengths", dataset.min_obs_len) or protocol.lengths
    context = MethodContext(protocol=protocol, dataset=spec.dataset, backbone=spec.backbone,
                            backbone_size=preset.backbone_size, options=method_over,
                            train_lengths=tuple(train_lengths), seed=spec.seed)
    seed_everything(spec.seed)  # model initialisation is part of the seeded run
    method = method_cls(context)
    config = {
        "method": spec.method,
        "dataset": spec.dataset,
        "backbone": spec.backbone,
        "backbone_size": preset.backbone_size,
        "models": model_configs(method),
        "preset": preset.to_dict(),
        "options": dict(method.options),
        "train_lengths": list(context.train_lengths),
        "windows": spec.windows,
    }
    if not method.needs_training:  # nothing is trained: only the options (and the data) shape the result
        config = {k: config[k] for k in ("method", "dataset", "options")}
    config["data"] = data if data is not None else data_identity(spec, dataset, preset, method.needs_training)
    return method, dataset, preset, config


def run_method(spec: RunSpec, log=print) -> RunRecord:
    """Train (unless a record exists), evaluate at every length, save and return the record.

    A complete record with the same config hash and seed is reused; lengths it lacks are
    evaluated from its checkpoint and added to it, without retraining.
    """
    method, dataset, preset, config = build_method(spec)
    protocol = dataset.protocol
    lengths = _parse_lengths(spec.lengths, protocol, "--lengths", dataset.min_obs_len) or protocol.lengths
    device = resolve_device(spec.device)
    init_distributed_from_env(device)  # before the lock: only rank 0 takes it
    store = ResultStore(spec.runs_dir)
    hash_ = config_hash(config)
    run_dir = store.run_dir(spec.dataset, spec.method, hash_, spec.seed)
    rank, _ = dist_info()
    if rank != 0:  # every rank works on the same run; rank 0 holds its lock
        return _train_and_evaluate(spec, method, dataset, preset, config, hash_, lengths, device, store, log)
    with run_lock(run_dir, log=log):
        existing = store.get(spec.method, spec.dataset, hash_, spec.seed)
        if existing is not None and existing.status == "complete":
            missing = [n for n in lengths if n not in existing.metrics]
            log(f"reusing {store.record_path(spec.dataset, spec.method, hash_, spec.seed)} (same config hash {hash_})")
            return _extend_record(existing, method, spec, preset, missing, device, store, log) if missing else existing
        return _train_and_evaluate(spec, method, dataset, preset, config, hash_, lengths, device, store, log)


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
    if state.get("method") != record.method or state.get("config_hash") != record.config_hash:
        raise UserError(f"{path}: checkpoint of {state.get('method')} / {state.get('config_hash')}, "
                        f"not of this run ({record.method} / {record.config_hash})")
    method.load_state_dict(state["modules"])


def _extend_record(record: RunRecord, method: Method, spec: RunSpec, preset: Preset, missing: Sequence[int],
                   device: torch.device, store: ResultStore, log) -> RunRecord:
    from lengthbench.data.cache import load_split

    _load_trained(method, record)
    method.to(device)
    val = load_split(spec.dataset, "val", data_root=spec.data_root, cache_dir=spec.cache_dir, windows="end",
                     size=preset.val_size, workers=spec.workers or 1)
    result = evaluate(method, val, method.protocol, missing, batch_size=preset.eval_batch_size, device=device)
    record.metrics.update(result.metrics)
    record.backfill_metrics.update(result.backfill)
    record.notes["lengths_evaluated"] = sorted(record.metrics)
    per_sample_path = store.run_dir(record.dataset, record.method, record.config_hash, record.seed) / "per_sample.npz"
    merged = dict(np.load(per_sample_path)) if per_sample_path.exists() else {}
    merged.update(result.per_sample)
    save_per_sample(per_sample_path, merged)
    path = store.save(record)
    log(f"added lengths {list(missing)} to {path}")
    return record


def _train_and_evaluate(spec: RunSpec, method: Method, dataset, preset: Preset, config: dict, hash_: str,
                        lengths: Sequence[int], device: torch.device, store: ResultStore, log) -> RunRecord:
    from lengthbench.data.cache import load_split

    protocol = dataset.protocol
    timings: dict[str, float] = {}
    started = time.perf_counter()
    workers = spec.workers or 1
    val = load_split(spec.dataset, "val", data_root=spec.data_root, cache_dir=spec.cache_dir, windows="end",
                     size=preset.val_size, workers=workers)
    run_dir = store.run_dir(spec.dataset, spec.method, hash_, spec.seed)
    trainer = Trainer(preset, run_dir, device, seed=spec.seed, resume=spec.resume, protocol_name=protocol.name,
                      identity={"method": spec.method, "config_hash": hash_}, log=log)
    checkpoint: Optional[Path] = None
    checkpoint_sha256: Optional[str] = None
    if method.needs_training:
        train = load_split(spec.dataset, "train", data_root=spec.data_root, cache_dir=spec.cache_dir,
                           windows=spec.windows, size=preset.train_size, workers=workers)
        timings["data_s"] = time.perf_counter() - started
        method.to(device)
        method.fit(TrainData(train=train, val=val), trainer)
        checkpoint = run_dir / "model.pt"
        if trainer.rank == 0:
            atomic_torch_save({"checkpoint_version": CHECKPOINT_VERSION, "method": spec.method,
                               "config_hash": hash_, "modules": method.state_dict()}, checkpoint)
            checkpoint_sha256 = file_sha256(checkpoint)
    method.to(device)
    rank, world = dist_info()
    result = evaluate(method, val, protocol, lengths, batch_size=preset.eval_batch_size, device=device,
                      rank=rank, world=world)
    timings.update(trainer.timings)
    timings["eval_s"] = result.seconds
    timings["total_s"] = time.perf_counter() - started
    record = RunRecord(method=spec.method, dataset=spec.dataset, protocol=_protocol_dict(protocol),
                       config=config, seed=spec.seed, metrics=result.metrics, backfill_metrics=result.backfill,
                       config_hash=hash_, timings=timings,
                       checkpoint=checkpoint.name if checkpoint else None,  # relative to the record's folder
                       checkpoint_sha256=checkpoint_sha256,
                       notes={**method.record_notes(), "world_size": world, "device": str(device),
                              "eval_split": "val", "lengths_evaluated": list(lengths)})
    if rank == 0:
        save_per_sample(run_dir / "per_sample.npz", result.per_sample)
        path = store.save(record)
        log(f"wrote {path}")
    return record


def save_per_sample(path: Path, values: dict) -> None:
    """Per-sample metric values beside the record (``"<obs_len>/<metric>"`` arrays and
    ``scenario_id``), for paired significance tests; written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    try:
        np.savez_compressed(tmp, **values)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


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
        text += "\nbackfill (hidden past; FDE at the oldest step)\n" + tabulate(brows, headers=["obs_len"] + bcols, floatfmt=".3f")
    return text


def _spec_from_args(args: argparse.Namespace) -> RunSpec:
    return RunSpec(method=args.method, dataset=args.dataset, seed=args.seed, preset=args.preset,
                   backbone=args.backbone, data_root=args.data_root, cache_dir=args.cache_dir,
                   runs_dir=args.runs_dir, lengths=args.lengths, train_lengths=args.train_lengths,
                   windows=args.windows, set_options=args.set, device=args.device, workers=args.workers,
                   resume=args.resume)


def run_from_args(args: argparse.Namespace) -> None:
    record = run_method(_spec_from_args(args))
    if dist_info()[0] == 0:
        print(format_record(record))


def spec_from_record(record: RunRecord, data_root: Optional[str] = None, cache_dir: Optional[str] = None) -> RunSpec:
    """The RunSpec that rebuilds a record's method and config."""
    cfg = record.config
    preset = cfg.get("preset", {})
    return RunSpec(method=record.method, dataset=record.dataset, seed=record.seed,
                   preset=preset.get("name"), backbone=cfg.get("backbone", "demo"),
                   set_options=[f"{k}={_option_text(v)}" for k, v in cfg.get("options", {}).items()]
                   + [f"preset.{k}={v}" for k, v in preset.items() if k != "name"],
                   train_lengths=",".join(map(str, cfg["train_lengths"])) if "train_lengths" in cfg else None,
                   windows=cfg.get("windows", "end"), data_root=data_root, cache_dir=cache_dir)


def _option_text(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def load_trained_method(record: RunRecord, record_path: str | os.PathLike = "<record>",
                        checkpoint: Optional[str] = None, data_root: Optional[str] = None,
                        cache_dir: Optional[str] = None) -> tuple[Method, Any, Preset]:
    """``(method, dataset spec, preset)`` rebuilt from a record, weights loaded from its checkpoint
    (or ``checkpoint``, which must have the record's digest). The data identity is the record's:
    re-evaluating needs neither the training split nor the original paths."""
    spec = spec_from_record(record, data_root, cache_dir)
    method, dataset, preset, config = build_method(spec, data=record.config.get("data"))
    if config_hash(config) != record.config_hash:
        raise UserError(f"{record_path}: its config does not rebuild to hash {record.config_hash}; "
                        "it was written by another lengthbench version")
    _load_trained(method, record, checkpoint)
    return method, dataset, preset


def eval_from_args(args: argparse.Namespace) -> None:
    """Re-evaluate a trained run at any lengths from its record (or a checkpoint beside one)."""
    if not args.record and not args.checkpoint:
        raise UserError("eval: give --record PATH or --checkpoint PATH")
    record_path = Path(args.record) if args.record else Path(args.checkpoint).parent / "record.json"
    record = ResultStore().load(record_path)
    method, dataset, preset = load_trained_method(record, record_path, args.checkpoint, args.data_root, args.cache_dir)
    from lengthbench.data.cache import load_split

    protocol = dataset.protocol
    lengths = _parse_lengths(args.lengths, protocol, "--lengths", dataset.min_obs_len) or protocol.lengths
    device = resolve_device(args.device)
    method.to(device)
    data = load_split(record.dataset, args.split, data_root=args.data_root, cache_dir=args.cache_dir,
                      windows="end", size=preset.val_size if args.split == "val" else None)
    result = evaluate(method, data, protocol, lengths, batch_size=preset.eval_batch_size, device=device)
    shown = RunRecord(method=record.method, dataset=record.dataset, protocol=record.protocol, config=record.config,
                      seed=record.seed, metrics=result.metrics, backfill_metrics=result.backfill,
                      config_hash=record.config_hash)
    print(format_record(shown))
