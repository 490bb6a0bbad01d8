"""The probe over observation lengths: fit on train, score on val, and the record it writes.

Rows (``PROBES``), each scored at every length L on the val split, FDE and ADE of one mode:

- ``cv``: constant velocity from the newest positions (the reference; no fitting).
- ``ridge`` / ``mlp``: one model per length, fit on train histories truncated to L (inputs: the
  newest L steps only).
- ``ridge-full`` / ``mlp-full``: the full-length model (fit on the whole standard history),
  scored with the input truncated to L — older steps zero and marked invalid, as padding looks
  at train time. The per-length model at the full length is that model, so its full-length
  column equals the per-length row's.

The gap of a row is ``(FDE(shortest) − FDE(full)) / FDE(full)`` in percent, on the seed means
(and per seed). A held-out fifth of train (a fixed draw, ``HOLDOUT_SEED``) chooses ridge's λ and
stops the MLP; ridge is then refit on all of train. Only samples whose focal future is fully
observed count (all of AV2's and the built-in ones are); the record says how many were dropped.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Final, Optional, Sequence

import torch

from lengthbench.core.errors import UserError
from lengthbench.core.io import atomic_write_json
from lengthbench.core.protocol import parse_lengths
from lengthbench.data.probe.features import STEP_CHANNELS, ChannelScale, FocalHistory, design_matrix
from lengthbench.data.probe.models import (
    CV_WINDOW_STEPS,
    RIDGE_LAMBDAS,
    MLPConfig,
    constant_velocity,
    displacement_errors,
    fit_mlp,
    fit_ridge,
)

__all__ = ["RECORD_SCHEMA", "PROBES", "HOLDOUT_FRACTION", "HOLDOUT_SEED", "ProbeSettings", "ProbeRow",
           "parse_seeds", "holdout_mask", "probe_histories", "run_probe", "default_out", "gap_pct"]

RECORD_SCHEMA: Final = "lengthbench.data.probe/1"
PROBES: Final = {
    "cv": "CV (reference)",
    "ridge": "ridge, per length",
    "ridge-full": "ridge, full fit, scored truncated",
    "mlp": "MLP, per length",
    "mlp-full": "MLP, full fit, scored truncated",
}
HOLDOUT_FRACTION: Final = 0.2
HOLDOUT_SEED: Final = 0
_HASH_CHARS: Final = 10

Log = Callable[[str], None]


def _quiet(message: str) -> None:
    return None


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0,1,2"`` → ``(0, 1, 2)`` (unique, in the given order); UserError otherwise."""
    seeds: list[int] = []
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        try:
            value = int(part)
        except ValueError:
            raise UserError(f"--seeds: {part!r} is not a whole number; write e.g. --seeds 0,1,2") from None
        if value < 0:
            raise UserError(f"--seeds: {value} is negative; seeds are whole numbers >= 0")
        if value not in seeds:
            seeds.append(value)
    if not seeds:
        raise UserError("--seeds: no seed given; write e.g. --seeds 0,1,2")
    return tuple(seeds)


def holdout_mask(count: int, fraction: float = HOLDOUT_FRACTION, seed: int = HOLDOUT_SEED) -> torch.Tensor:
    """``[count]`` bool: a fixed random ``fraction`` of the rows (at least one when ``count >= 2``)."""
    held = min(count - 1, max(1, round(fraction * count))) if count >= 2 else 0
    order = torch.randperm(count, generator=torch.Generator().manual_seed(seed))
    mask = torch.zeros(count, dtype=torch.bool)
    mask[order[:held]] = True
    return mask


# --------------------------------------------------------------------------------------------
# The probe on histories (no files)


@dataclass
class ProbeRow:
    """One probe's val errors: ``ade[L]`` / ``fde[L]`` hold one value per seed (one value for
    the deterministic probes, whose ``seeds`` is empty)."""

    name: str
    seeds: list[int] = field(default_factory=list)
    ade: dict[int, list[float]] = field(default_factory=dict)
    fde: dict[int, list[float]] = field(default_factory=dict)
    details: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return PROBES.get(self.name, self.name)

    def add(self, obs_len: int, pred: torch.Tensor, target: torch.Tensor) -> None:
        ade, fde = displacement_errors(pred, target)
        self.ade.setdefault(obs_len, []).append(float(ade.mean()))
        self.fde.setdefault(obs_len, []).append(float(fde.mean()))


def _mean_std(values: Sequence[float]) -> dict:
    """Mean and sample standard deviation (0 for one value) of the per-seed values."""
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return {"mean": statistics.fmean(values), "std": std, "per_seed": list(values)}


def gap_pct(fde_short: float, fde_full: float) -> float:
    """``100 · (FDE(shortest) − FDE(full)) / FDE(full)``: how much worse the shortest history is."""
    return 100.0 * (fde_short - fde_full) / fde_full if fde_full > 0 else float("nan")


def probe_histories(train: FocalHistory, val: FocalHistory, lengths: Sequence[int], seeds: Sequence[int] = (0,),
                    mlp: Optional[MLPConfig] = None, lams: Sequence[float] = RIDGE_LAMBDAS,
                    probes: Sequence[str] = tuple(PROBES), log: Log = _quiet) -> list[ProbeRow]:
    """Every probe of ``probes`` at every length (the full length ``T`` is always included).

    Args:
        train, val: focal histories of T steps with complete futures.
        lengths: observation lengths in 1..T.
        seeds: MLP seeds (init and minibatch order).
    Returns:
        the rows in ``probes`` order, each with every length.
    """
    mlp = mlp or MLPConfig()
    unknown = [name for name in probes if name not in PROBES]
    if unknown:
        raise ValueError(f"unknown probe {unknown[0]!r}; choose from {', '.join(PROBES)}")
    full = train.num_steps
    lengths = sorted(set(int(length) for length in lengths) | {full})
    rows = {name: ProbeRow(name) for name in probes}
    scale = ChannelScale.fit(train)
    holdout = holdout_mask(len(train))
    x_val = {length: design_matrix(val, length, scale=scale) for length in lengths}
    x_val_padded = {length: design_matrix(val, length, width=full, scale=scale) for length in lengths}

    if "cv" in rows:
        for length in lengths:
            rows["cv"].add(length, constant_velocity(val, length), val.fut)
    if {"ridge", "ridge-full"} & set(rows):
        lambdas = {}
        for length in lengths if "ridge" in rows else [full]:
            model = fit_ridge(design_matrix(train, length, scale=scale), train.fut, holdout, tuple(lams))
            lambdas[length] = model.lam
            if "ridge" in rows:
                rows["ridge"].add(length, model.predict(x_val[length]), val.fut)
            if length == full and "ridge-full" in rows:
                for short in lengths:
                    rows["ridge-full"].add(short, model.predict(x_val_padded[short]), val.fut)
        log(f"probe ridge: λ per length {lambdas}")
        for name in {"ridge", "ridge-full"} & set(rows):
            rows[name].details = {"lambda": {str(k): v for k, v in lambdas.items()}}
    if {"mlp", "mlp-full"} & set(rows):
        epochs: dict[str, list[int]] = {}
        for name in {"mlp", "mlp-full"} & set(rows):
            rows[name].seeds = list(seeds)
        for seed in seeds:
            for length in lengths if "mlp" in rows else [full]:
                model = fit_mlp(design_matrix(train, length, scale=scale), train.fut, holdout, mlp, seed)
                epochs.setdefault(str(length), []).append(model.best_epoch)
                if "mlp" in rows:
                    rows["mlp"].add(length, model.predict(x_val[length]), val.fut)
                    log(f"probe mlp seed {seed} L={length}: FDE {rows['mlp'].fde[length][-1]:.3f} m "
                        f"(best epoch {model.best_epoch} of {model.epochs_run})")
                if length == full and "mlp-full" in rows:
                    for short in lengths:
                        rows["mlp-full"].add(short, model.predict(x_val_padded[short]), val.fut)
        for name in {"mlp", "mlp-full"} & set(rows):
            rows[name].details = {"best_epoch": epochs}
    return [rows[name] for name in probes]


def row_record(row: ProbeRow) -> dict:
    """A row as the record holds it: per-length ADE/FDE (per seed, mean ± std) and the gap."""
    lengths = sorted(row.fde)
    short, full = lengths[0], lengths[-1]
    per_seed_gaps = [gap_pct(s, f) for s, f in zip(row.fde[short], row.fde[full])]
    return {
        "name": row.name, "label": row.label, "seeds": row.seeds,
        "per_length": {str(length): {"ade": _mean_std(row.ade[length]), "fde": _mean_std(row.fde[length])}
                       for length in lengths},
        "gap_pct": {"of_means": gap_pct(statistics.fmean(row.fde[short]), statistics.fmean(row.fde[full])),
                    **_mean_std(per_seed_gaps)},
        "details": row.details,
    }


# --------------------------------------------------------------------------------------------
# The command: data in, record out


@dataclass(frozen=True)
class ProbeSettings:
    """What a probe run is asked for (the CLI's options, typed).

    ``train_size`` / ``val_size``: None = the dataset's default split size (real data: all).
    ``lengths``: None = the protocol's. ``threads``: torch threads (default 1: the probes' matrices are
    small, and more threads were 10-15x slower per step on a shared 2-core machine).
    """

    dataset: str
    train_size: Optional[int] = None
    val_size: Optional[int] = None
    lengths: Optional[str | Sequence[int]] = None
    seeds: tuple[int, ...] = (0,)
    sim_off: Optional[str] = None
    data_root: Optional[str] = None
    cache_dir: Optional[str] = None
    workers: int = 1
    threads: int = 1
    mlp: MLPConfig = field(default_factory=MLPConfig)
    out: Optional[str] = None


def _lengths(settings: ProbeSettings, spec) -> tuple[int, ...]:
    protocol = spec.protocol
    if settings.lengths is None:
        lengths = tuple(protocol.lengths)
    elif isinstance(settings.lengths, str):
        try:
            lengths = parse_lengths(settings.lengths, protocol)
        except ValueError as error:
            raise UserError(str(error)) from None
    else:
        lengths = tuple(sorted(set(int(v) for v in settings.lengths)))
    too_short = [length for length in lengths if length < spec.min_obs_len or length > protocol.t_obs]
    if too_short:
        raise UserError(f"--lengths: {too_short[0]} is impossible on {spec.name}; choose lengths in "
                        f"{spec.min_obs_len}..{protocol.t_obs}")
    return tuple(sorted(set(lengths) | {protocol.t_obs}))


def default_out(dataset: str, digest: str) -> Path:
    """``<runs>/probe/<dataset>-<settings hash>.json`` (runs: ``$LENGTHBENCH_RUNS``, else ``./runs``)."""
    return Path(os.environ.get("LENGTHBENCH_RUNS") or "runs") / "probe" / f"{dataset}-{digest}.json"


def _settings_hash(value: dict) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:_HASH_CHARS]


def _usable(history: FocalHistory, split: str, identity: dict) -> FocalHistory:
    kept = history.with_complete_future()
    identity.update({"samples": len(history), "used": len(kept), "dropped_incomplete_future": len(history) - len(kept)})
    if len(kept) < 2:
        raise UserError(f"probe: the {split} split has {len(kept)} usable samples (a fully observed focal future); "
                        f"use more scenes (--{split}-size)")
    return kept


def run_probe(settings: ProbeSettings, log: Log = _quiet) -> tuple[dict, Path]:
    """Load train and val, run every probe, write the record atomically; ``(record, path)``."""
    from lengthbench.data.datasets import get_dataset
    from lengthbench.data.probe.histories import load_histories, parse_sim_off

    started = time.perf_counter()
    spec = get_dataset(settings.dataset)
    sim_off = parse_sim_off(settings.sim_off, spec)
    lengths = _lengths(settings, spec)
    if spec.kind == "real":
        spec.resolve_root(settings.data_root)  # a missing root fails before any work
    if settings.threads is not None and settings.threads < 1:
        raise UserError(f"--threads must be at least 1, got {settings.threads}")
    threads = settings.threads
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        data: dict[str, dict] = {}
        histories = {}
        for split, size in (("train", settings.train_size), ("val", settings.val_size)):
            history, identity = load_histories(spec, split, size, settings.data_root, settings.cache_dir, sim_off,
                                               settings.workers, log)
            histories[split] = _usable(history, split, identity)
            data[split] = identity
        loaded = time.perf_counter()
        log(f"probe {spec.name}: {len(histories['train'])} train / {len(histories['val'])} val focal histories "
            f"({loaded - started:.1f} s); lengths {','.join(map(str, lengths))}, seeds "
            f"{','.join(map(str, settings.seeds))}, threads {threads}")
        rows = probe_histories(histories["train"], histories["val"], lengths, settings.seeds, settings.mlp, log=log)
    finally:
        torch.set_num_threads(previous_threads)
    finished = time.perf_counter()
    hashed = {
        "dataset": spec.name, "lengths": list(lengths), "seeds": list(settings.seeds), "sim_off": list(sim_off),
        "train_size": data["train"]["samples"], "val_size": data["val"]["samples"],
        "features": {"channels": list(STEP_CHANNELS), "frame": "agent-centric at the last observed step",
                     "scale": "positions and velocities divided by their train RMS; hidden steps zero"},
        "ridge": {"lambdas": list(RIDGE_LAMBDAS), "chosen_by": "held-out FDE, then refit on all of train"},
        "mlp": settings.mlp.to_dict(), "cv": {"window_steps": CV_WINDOW_STEPS},
        "holdout": {"fraction": HOLDOUT_FRACTION, "seed": HOLDOUT_SEED}, "metric": "single-mode ADE/FDE on val (m)",
    }
    digest = _settings_hash({"settings": hashed, "data": data})
    out = Path(settings.out) if settings.out else default_out(spec.name, digest)
    probe_rows = [row_record(row) for row in rows]
    from lengthbench import __version__

    record = {
        "schema": RECORD_SCHEMA,
        "settings": hashed,
        "settings_hash": digest,
        "data": data,
        "full_length": lengths[-1],
        "shortest_length": lengths[0],
        "probes": probe_rows,
        "gaps_pct": {row["name"]: row["gap_pct"]["of_means"] for row in probe_rows},
        "wall_seconds": {"total": round(finished - started, 3), "data": round(loaded - started, 3),
                         "probes": round(finished - loaded, 3)},
        "environment": {"lengthbench_version": __version__, "torch_version": torch.__version__, "threads": threads,
                        "workers": settings.workers,
                        "created": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S%z")},
    }
    atomic_write_json(out, record, indent=1)
    return record, out
