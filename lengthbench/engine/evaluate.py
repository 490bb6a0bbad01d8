"""Evaluate a method at every observation length.

For each length, every validation batch is truncated with ``protocol.truncate_batch`` (the one
truncation function), the method predicts from the truncated batch only, and per-sample
``forecast_metrics`` of the focal agent are accumulated (exact sums and counts; reduced across
ranks under ``torch.distributed``): every key of ``metric_keys(EVAL_KS)``, i.e. the official
minADE/minFDE/MR/brier-minFDE and the paper-convention ``minADE_6_indep``, at every length, in the
means and in the per-sample arrays. Methods that return a backfilled past are also scored on it
against the hidden true past (``backfill_metrics``). Progress (batches, each at every length) goes
to stderr (``core.progress``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Iterable, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from lengthbench.backbones.base import LANE_MEMO_KEY
from lengthbench.core.method import Method, Prediction
from lengthbench.core.metrics import MetricAccumulator, forecast_metrics
from lengthbench.core.progress import Progress
from lengthbench.core.protocol import TruncationProtocol, truncate_batch
from lengthbench.data.sample import collate, loader_options, to_device

__all__ = ["EvalResult", "evaluate", "pad_modes", "backfill_metrics", "gather_per_sample"]

EVAL_KS = (1, 6)


@dataclass
class EvalResult:
    """Per-length means (``{obs_len: {metric: mean, "count": n}}``) and timing."""

    metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    backfill: dict[int, dict[str, float]] = field(default_factory=dict)
    seconds: float = 0.0
    # Per-sample forecasting values of the scored samples: {"<obs_len>/<metric>": [n]} plus the
    # sample ids (the dataset's ``sample_ids`` where it has them, else scenario ids) in the same
    # order (every process's samples, gathered, under torch.distributed).
    per_sample: dict[str, np.ndarray] = field(default_factory=dict)


def gather_per_sample(local: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every process's per-sample arrays, concatenated in rank order (a collective: every rank
    calls it); a scenario id seen twice is an error, since the ranks' slices must be disjoint."""
    import torch.distributed as dist

    parts: list[Optional[dict[str, np.ndarray]]] = [None] * dist.get_world_size()
    dist.all_gather_object(parts, local)
    keys = sorted(set().union(*(part.keys() for part in parts)))
    merged = {k: np.concatenate([part.get(k, np.zeros(0)) for part in parts]) for k in keys}
    ids = merged.get("scenario_id", np.zeros(0))
    if len(set(ids.tolist())) != len(ids):
        raise RuntimeError("evaluate: a sample id appears twice among the processes' validation samples (their "
                           "slices overlap, or a dataset without CachedSplit.sample_ids repeats a scenario id)")
    return merged


def pad_modes(prediction: Prediction, k: int) -> Prediction:
    """Give a prediction with fewer than ``k`` modes ``k`` modes by repeating its least probable
    mode with probability 0.

    The added copies never change a metric: among equal endpoint errors the first (more
    probable) mode wins, and brier-minFDE uses that mode's renormalised probability. This lets
    single-mode methods (cv) report K=6 columns, which then equal their K=1 columns.
    """
    modes = prediction.traj.shape[1]
    if modes >= k:
        return prediction
    order = torch.argsort(prediction.prob, dim=1, descending=True, stable=True)
    last = order[:, -1:]
    extra = k - modes
    gather_idx = last[:, :, None, None].expand(-1, extra, *prediction.traj.shape[2:])
    traj = torch.cat([prediction.traj, prediction.traj.gather(1, gather_idx)], dim=1)
    prob = torch.cat([prediction.prob, torch.zeros_like(prediction.prob[:, :1]).expand(-1, extra)], dim=1)
    return Prediction(traj=traj, prob=prob, backfill=prediction.backfill, backfill_prob=prediction.backfill_prob)


def backfill_metrics(backfill: torch.Tensor, prob: Optional[torch.Tensor], true_history: torch.Tensor,
                     true_valid: torch.Tensor, obs_len: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Error of the reconstructed hidden prefix against the true past.

    Args:
        backfill: ``[B, K, T_h, 2]`` reconstructed focal histories over the whole window.
        prob: ``[B, K]`` or None (uniform).
        true_history: ``[B, T_h, 2]`` the untruncated focal history.
        true_valid: ``[B, T_h]`` its validity.
        obs_len: the observed length; the hidden prefix is the first ``T_h - obs_len`` steps.
    Returns:
        per-sample ``minADE_k``/``minFDE_k`` (K = 1 and 6 where available) with FDE taken at the
        **oldest** reconstructed step (the far end from the observation), ``minADE_6_indep`` (the
        paper's min-over-modes ADE) where K = 6 is available, and the ``[B]`` mask of samples whose
        hidden past is fully observed (only those are scored).
    """
    hidden = true_history.shape[1] - obs_len
    # Reverse time so that the "final" step of forecast_metrics is the oldest hidden step.
    pred = backfill[:, :, :hidden].flip(2)
    gt = true_history[:, :hidden].flip(1)
    if prob is None:
        prob = torch.full(pred.shape[:2], 1.0 / pred.shape[1], device=pred.device)
    ks = tuple(k for k in EVAL_KS if k <= pred.shape[1])
    values = forecast_metrics(pred, prob, gt, ks=ks)
    keep = {k: v for k, v in values.items() if k.startswith(("minADE", "minFDE"))}
    return keep, true_valid[:, :hidden].all(dim=1)


def _lengths_text(lengths: Sequence[int]) -> str:
    """``at 10`` or ``at 5 lengths (10..50)``."""
    values = [int(n) for n in lengths]
    if len(values) == 1:
        return f"at {values[0]}"
    return f"at {len(values)} lengths ({min(values)}..{max(values)})" if values else ""


class _DeviceRows:
    """Per-sample values ``{key: [B]}`` and a mask ``[B]`` of many batches, kept on the device
    (one ``[K + 1, B]`` block per batch: the values in key order, then the mask)."""

    def __init__(self) -> None:
        self.keys: Optional[list[str]] = None
        self.blocks: list[torch.Tensor] = []

    def add(self, values: dict[str, torch.Tensor], mask: torch.Tensor) -> None:
        self.keys = self.keys or list(values)
        rows = [values[k].detach().double().reshape(-1) for k in self.keys] + [mask.reshape(-1).double()]
        self.blocks.append(torch.stack(rows))


def _read_together(parts: Sequence[_DeviceRows]) -> list[tuple[dict[str, np.ndarray], np.ndarray]]:
    """Each part's ``({key: [N]}, mask [N] bool)`` on the host, all parts in one transfer."""
    stacked = [torch.cat(p.blocks, dim=1) if p.blocks else None for p in parts]
    present = [block.reshape(-1) for block in stacked if block is not None]
    flat = torch.cat(present).cpu().numpy() if present else np.zeros(0)  # the one host read
    out, start = [], 0
    for part, block in zip(parts, stacked, strict=True):
        if block is None:
            out.append(({}, np.zeros(0, dtype=bool)))
            continue
        host = flat[start:start + block.numel()].reshape(block.shape)
        start += block.numel()
        out.append(({k: host[i] for i, k in enumerate(part.keys or [])}, host[-1] > 0.5))
    return out


def _accumulated(values: dict[str, np.ndarray], mask: np.ndarray) -> MetricAccumulator:
    """The exact sums and counts of ``values`` where ``mask``."""
    acc = MetricAccumulator()
    for key, row in values.items():
        acc.sums[key] = float(row[mask].sum())
        acc.counts[key] = int(mask.sum())
    return acc


def _score_batch(method: Method, batch: dict, protocol: TruncationProtocol, lengths: Sequence[int],
                 forecast: dict[int, _DeviceRows], backfill: dict[int, _DeviceRows]) -> None:
    """One batch at every length: predictions from the truncated batch, values kept on the device.
    The lengths share each model's lane encoding of the batch (``backbones.base.shared_lanes``)."""
    batch = {**batch, LANE_MEMO_KEY: {}}
    gt = batch["agent_fut_pos"][:, 0]
    scored = batch["agent_fut_valid"][:, 0].all(dim=1)
    for length in lengths:
        prediction = method.predict(truncate_batch(batch, int(length), protocol), int(length))
        padded = pad_modes(prediction, max(EVAL_KS))
        values = forecast_metrics(padded.traj, padded.prob, gt, ks=EVAL_KS)
        forecast[length].add(values, scored)
        if prediction.backfill is not None and length < protocol.t_obs:
            backfill[length].add(*backfill_metrics(prediction.backfill, prediction.backfill_prob,
                                                   batch["agent_hist_pos"][:, 0], batch["agent_hist_valid"][:, 0],
                                                   int(length)))


@torch.inference_mode()
def evaluate(method: Method, data: Dataset | Iterable[dict], protocol: TruncationProtocol,
             lengths: Sequence[int], batch_size: int = 64, device: torch.device | str = "cpu",
             rank: int = 0, world: int = 1, progress: Optional[str] = "eval", announce: bool = True) -> EvalResult:
    """Per-length metrics of ``method`` on ``data``.

    Args:
        data: a Dataset of Samples (rank ``r`` of ``world`` takes samples ``r, r+world, …``).
        lengths: observation lengths, each in ``1..protocol.t_obs``.
        progress: the phase's name on stderr (None: none); ``announce``: a line when it starts
            (off for the trainer's val curve, which says something only when it takes long).
    Returns:
        ``EvalResult`` with one metric table per length (means over focal agents whose future is
        fully observed) and backfill tables for lengths where the method backfills.
    """
    for length in lengths:
        protocol.check_length(int(length))
    device = torch.device(device)
    method.train_mode(False)
    indices = list(range(rank, len(data), world))
    batches = [indices[i:i + batch_size] for i in range(0, len(indices), batch_size)]
    forecast_rows = {length: _DeviceRows() for length in lengths}
    backfill_rows = {length: _DeviceRows() for length in lengths}
    ids: list[str] = []
    # The per-sample files' identities: a cache's (unique even where a split repeats a scenario id).
    sample_ids = getattr(data, "sample_ids", None)
    started = time.perf_counter()
    shown = Progress(progress or "eval", len(batches), unit="batch", enabled=progress is not None and rank == 0,
                     detail=_lengths_text(lengths), announce=announce)
    with shown:
        for where, batch in zip(batches, DataLoader(data, batch_sampler=batches, collate_fn=collate,
                                                    **loader_options(device)), strict=True):
            size = len(batch["agent_hist_pos"])
            ids.extend([str(sample_ids[i]) for i in where] if sample_ids is not None
                       else batch.get("scenario_id") or [""] * size)
            _score_batch(method, to_device(batch, device), protocol, lengths, forecast_rows, backfill_rows)
            shown.update(1, samples=size * world)
    local: dict[str, np.ndarray] = {}
    forecast: dict[int, MetricAccumulator] = {}
    backfill: dict[int, MetricAccumulator] = {}
    for length in lengths:
        (values, scored), (backfill_values, backfill_mask) = _read_together([forecast_rows[length],
                                                                             backfill_rows[length]])
        if "scenario_id" not in local:
            local["scenario_id"] = np.asarray([i for i, keep in zip(ids, scored.tolist()) if keep], dtype=str)
        local.update({f"{int(length)}/{key}": row[scored] for key, row in values.items()})
        forecast[length] = _accumulated(values, scored)
        backfill[length] = _accumulated(backfill_values, backfill_mask)
    local.setdefault("scenario_id", np.zeros(0, dtype=str))
    result = EvalResult(seconds=time.perf_counter() - started,
                        per_sample=gather_per_sample(local) if world > 1 else local)
    for length in lengths:
        acc = forecast[length].reduce_distributed() if world > 1 else forecast[length]
        result.metrics[int(length)] = {**acc.means(), "count": float(acc.count)}
        bacc = backfill[length].reduce_distributed() if world > 1 else backfill[length]
        if bacc.count:
            result.backfill[int(length)] = {**bacc.means(), "count": float(bacc.count)}
    return result
