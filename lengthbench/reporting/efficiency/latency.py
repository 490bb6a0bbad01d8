"""Latency: median and p90 (nearest rank) milliseconds of forward passes, timed interleaved.

Under ``torch.inference_mode`` after untimed warm-up rounds, with ``torch.cuda.synchronize``
around each timed call on a GPU. Interleaving (round r times every case once) lets the slow drift
of a shared machine affect all cases alike, so ratios between methods stay meaningful.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch
from torch import nn

from lengthbench.core.progress import Progress

__all__ = ["time_interleaved", "summarise", "measure_latency"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_interleaved(calls: Sequence[Callable[[], Any]], repeats: int, device: torch.device,
                     warmup: int = 3, progress: Optional[str] = None) -> list[list[float]]:
    """Milliseconds of each call, ``repeats`` times, interleaved (round r runs every call once).

    Runs under ``torch.inference_mode`` after ``warmup`` untimed rounds; on a GPU each timed
    call is bracketed by ``torch.cuda.synchronize``. ``progress``: a phase name for rounds done on
    stderr (``core.progress``; counted between rounds, outside every timed call).
    """
    times: list[list[float]] = [[] for _ in calls]
    shown = Progress(progress or "timing", warmup + repeats, unit="round", enabled=progress is not None,
                     detail=f"{len(calls)} cases, {warmup} warm-up + {repeats} timed rounds")
    with torch.inference_mode(), shown:
        for _ in range(warmup):
            for call in calls:
                call()
            shown.update(1)
        _sync(device)
        for _ in range(repeats):
            for i, call in enumerate(calls):
                start = time.perf_counter()
                call()
                _sync(device)
                times[i].append((time.perf_counter() - start) * 1e3)
            shown.update(1)
    return times


def summarise(times: Sequence[float]) -> tuple[float, float]:
    """(median, p90) of a list of milliseconds; p90 by nearest rank (numpy's ``inverted_cdf``)."""
    return float(statistics.median(times)), float(np.percentile(times, 90, method="inverted_cdf"))


def measure_latency(module: nn.Module, batch: dict, repeats: int, device: torch.device,
                    warmup: int = 3) -> tuple[float, float]:
    """(median, p90) milliseconds per ``module(batch)`` over ``repeats`` timed runs after ``warmup``."""
    return summarise(time_interleaved([lambda: module(batch)], repeats, device, warmup)[0])
