"""Forecasting metrics, batched and vectorised, equal to the official Argoverse definitions.

Official convention (Argoverse 1 ``get_displacement_errors_and_miss_rate`` and the av2 per-actor
functions): among the K most probable modes, the *best* mode is the one with the smallest
endpoint error; minADE_K is that mode's ADE, minFDE_K its FDE, MR_K whether its FDE exceeds the
miss threshold, brier-minFDE_K its FDE plus (1 - p)^2, with p renormalised over the K modes.
K = 1 takes the most probable mode.

Paper convention (the TaPD paper's eq. for minADE_K, and the DeMo/Forecast-MAE torchmetrics the
baselines it quotes were scored with): minADE_K = min over the K modes of ADE_k, taken
independently of the FDE, so it is never above the official minADE_K. It is reported as its own
key, ``minADE_K_indep`` (``paper_key("minADE_K")``), so the two are never confused. The paper's
minFDE_K (min over modes of FDE_k) and MR_K (that minFDE above 2 m) equal the official ones; with
K = 1 there is one mode and both minADE conventions coincide, so there is no ``minADE_1_indep``:
``minADE_1`` serves both.

All functions take torch tensors:
    traj [B, K, T, 2]  predicted positions,
    prob [B, K]        mode probabilities (normalised over the modes used),
    gt   [B, T, 2]     ground-truth positions,
and return per-sample tensors [B]. ``MetricAccumulator`` keeps running sums and counts so means
over several processes are exact.
"""

from __future__ import annotations

import re
from typing import Final, Iterable, Mapping, Optional, Sequence

import torch

__all__ = ["MISS_THRESHOLD_M", "metric_keys", "forecast_metrics", "MetricAccumulator", "indep_key", "paper_key",
           "ade_convention", "OFFICIAL", "INDEPENDENT"]

MISS_THRESHOLD_M = 2.0


def metric_keys(ks: Sequence[int] = (1, 6)) -> list[str]:
    """The keys ``forecast_metrics`` returns for these K (in output order)."""
    keys: list[str] = []
    for k in ks:
        keys += [f"minADE_{k}", f"minFDE_{k}", f"MR_{k}"]
    keys.append(f"brier_minFDE_{max(ks)}")
    keys += [indep_key(k) for k in ks if k > 1]
    return keys


OFFICIAL: Final = "official"
INDEPENDENT: Final = "independent"
_ADE_KEY: Final = re.compile(r"minADE_(\d+)(_indep)?")


def indep_key(k: int) -> str:
    """``minADE_<k>_indep``: the paper-convention minADE (min over the top-k modes of ADE)."""
    return f"minADE_{k}_indep"


def ade_convention(key: str) -> Optional[str]:
    """Which minADE convention a metric key follows: ``OFFICIAL`` (ADE of the min-FDE mode),
    ``INDEPENDENT`` (min over modes of ADE), None when ``key`` is no multi-mode minADE (minADE_1,
    where the two coincide, and every other metric)."""
    match = _ADE_KEY.fullmatch(key)
    if match is None or int(match.group(1)) == 1:
        return None
    return INDEPENDENT if match.group(2) else OFFICIAL


def paper_key(key: str) -> str:
    """Our key for the quantity the TaPD paper reports as ``key``: ``minADE_6`` → ``minADE_6_indep``;
    minADE_1, minFDE_K, MR_K and already-independent keys are returned unchanged."""
    return indep_key(int(key.split("_")[1])) if ade_convention(key) == OFFICIAL else key


def _check_inputs(traj: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, ks: Sequence[int]) -> None:
    shapes = f"traj {tuple(traj.shape)}, prob {tuple(prob.shape)}, gt {tuple(gt.shape)}"
    if traj.dim() != 4 or traj.shape[-1] != 2:
        raise ValueError(f"forecast_metrics: traj must be [B, K, T, 2]; got {shapes}")
    batch, modes, steps, _ = traj.shape
    if prob.shape != (batch, modes):
        raise ValueError(f"forecast_metrics: prob must be [B, K] = [{batch}, {modes}]; got {shapes}")
    if gt.shape != (batch, steps, 2):
        raise ValueError(f"forecast_metrics: gt must be [B, T, 2] = [{batch}, {steps}, 2]; got {shapes}")
    if not ks:
        raise ValueError("forecast_metrics: ks must name at least one K")
    for k in ks:
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= modes:
            raise ValueError(f"forecast_metrics: K={k!r} is impossible with {modes} predicted modes ({shapes})")


def forecast_metrics(
    traj: torch.Tensor,
    prob: torch.Tensor,
    gt: torch.Tensor,
    ks: Sequence[int] = (1, 6),
    miss_threshold_m: float = MISS_THRESHOLD_M,
) -> dict[str, torch.Tensor]:
    """Per-sample metrics for each K in ``ks`` (see module docstring for the definitions).

    Args:
        traj: ``[B, K, T, 2]`` predicted trajectories.
        prob: ``[B, K]`` mode probabilities.
        gt: ``[B, T, 2]`` ground truth.
        ks: the K values; each must be in ``1..K``.
        miss_threshold_m: an endpoint error above this is a miss.
    Returns:
        ``{key: [B] float tensor}`` with keys ``metric_keys(ks)``: minADE_k, minFDE_k, MR_k for each
        k, brier_minFDE_{max k}, and minADE_k_indep for each k > 1 (the paper convention: min over
        the top-k modes of ADE, taken independently of the FDE; ≤ minADE_k).
    """
    _check_inputs(traj, prob, gt, ks)
    traj = traj.double() if traj.dtype == torch.float64 else traj.float()
    gt = gt.to(traj.dtype)
    prob = prob.to(traj.dtype)
    # Modes sorted by probability, most probable first (stable, so ties keep the given order).
    order = torch.sort(prob, dim=1, descending=True, stable=True).indices  # [B, K]
    diff = traj - gt[:, None]
    dist = torch.hypot(diff[..., 0], diff[..., 1])  # [B, K, T]; faster than vector_norm over a size-2 dim
    ade = dist.mean(dim=-1).gather(1, order)  # [B, K] in probability order
    fde = dist[..., -1].gather(1, order)
    sorted_prob = prob.gather(1, order)
    out: dict[str, torch.Tensor] = {}
    for k in ks:
        best_fde, best = fde[:, :k].min(dim=1)  # first minimum: official tie-breaking by order
        out[f"minADE_{k}"] = ade[:, :k].gather(1, best[:, None]).squeeze(1)
        out[f"minFDE_{k}"] = best_fde
        out[f"MR_{k}"] = (best_fde > miss_threshold_m).to(traj.dtype)
    k_max = max(ks)
    fde_top, best_top = fde[:, :k_max].min(dim=1)
    p_top = sorted_prob[:, :k_max]
    p_best = (p_top / p_top.sum(dim=1, keepdim=True).clamp_min(1e-12)).gather(1, best_top[:, None]).squeeze(1)
    out[f"brier_minFDE_{k_max}"] = fde_top + (1.0 - p_best) ** 2
    for k in ks:
        if k > 1:
            out[indep_key(k)] = ade[:, :k].min(dim=1).values
    return {key: out[key] for key in metric_keys(ks)}


class MetricAccumulator:
    """Running sums and counts per metric key; exact means, mergeable across processes.

    ``update`` takes per-sample tensors ``[B]`` (optionally a bool ``[B]`` mask of the samples
    that count). ``state``/``merge`` exchange plain floats; ``reduce_distributed`` all-reduces
    the sums and counts under ``torch.distributed`` so every rank gets the global mean.
    """

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def update(self, values: Mapping[str, torch.Tensor], mask: torch.Tensor | None = None) -> None:
        """Add per-sample ``values`` (``{key: [B]}``, where ``mask`` ``[B]`` is True) with one host
        read for all keys."""
        if not values:
            return
        keys = list(values)
        stacked = torch.stack([values[k].detach().double().reshape(-1) for k in keys])  # [K, B]
        if mask is not None:
            stacked = stacked[:, mask.reshape(-1)]
        sums = stacked.sum(dim=1).tolist()
        for key, total in zip(keys, sums):
            self.sums[key] = self.sums.get(key, 0.0) + total
            self.counts[key] = self.counts.get(key, 0) + int(stacked.shape[1])

    def merge(self, other: "MetricAccumulator") -> "MetricAccumulator":
        for key in other.sums:
            self.sums[key] = self.sums.get(key, 0.0) + other.sums[key]
            self.counts[key] = self.counts.get(key, 0) + other.counts[key]
        return self

    def state(self) -> dict[str, dict[str, float]]:
        return {"sums": dict(self.sums), "counts": dict(self.counts)}

    @classmethod
    def from_state(cls, state: Mapping[str, Mapping[str, float]]) -> "MetricAccumulator":
        acc = cls()
        acc.sums = {k: float(v) for k, v in state["sums"].items()}
        acc.counts = {k: int(v) for k, v in state["counts"].items()}
        return acc

    def reduce_distributed(self) -> "MetricAccumulator":
        """Sum the sums and counts over all ranks (no-op outside ``torch.distributed``)."""
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            return self
        # The union of every rank's keys: a rank that saw no sample has none, and every rank must
        # send a vector of the same length in the same order.
        gathered: list = [None] * dist.get_world_size()
        dist.all_gather_object(gathered, sorted(self.sums))
        keys = sorted(set().union(*gathered))
        self.sums = {k: self.sums.get(k, 0.0) for k in keys}
        self.counts = {k: self.counts.get(k, 0) for k in keys}
        # One float64 vector of sums and counts; exact for counts far below 2**53.
        packed = torch.tensor([self.sums[k] for k in keys] + [float(self.counts[k]) for k in keys],
                              dtype=torch.float64)
        if dist.get_backend() == "nccl":
            packed = packed.cuda()
        dist.all_reduce(packed)
        packed = packed.cpu()
        self.sums = {k: float(packed[i]) for i, k in enumerate(keys)}
        self.counts = {k: int(round(float(packed[len(keys) + i]))) for i, k in enumerate(keys)}
        return self

    def means(self) -> dict[str, float]:
        return {k: self.sums[k] / self.counts[k] for k in self.sums if self.counts[k] > 0}

    @property
    def count(self) -> int:
        return max(self.counts.values(), default=0)


def mean_metrics(chunks: Iterable[Mapping[str, torch.Tensor]]) -> dict[str, float]:
    """Convenience: exact means of several per-sample metric dicts."""
    acc = MetricAccumulator()
    for chunk in chunks:
        acc.update(chunk)
    return acc.means()
