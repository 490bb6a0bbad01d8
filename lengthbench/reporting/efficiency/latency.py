"""Latency: median and p90 (nearest rank) milliseconds of forward passes, timed interleaved.

Under ``torch.inference_mode`` after untimed warm-up rounds, with ``torch.cuda.synchronize``
around each timed call on a GPU. Interleaving (round r times every case once) lets the slow drift
of a shared machine affect all cases alike, so ratios between methods stay meaningful.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

__all__ = ["time_interleaved", "summarise", "measure_latency"]

def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_interleaved(calls: Sequence[Callable[[], Any]], repeats: int, device: torch.device,
                     warmup: int = 3) -> list[list[float]]:
    """Milliseconds of each call, ``repeats`` times, interleaved (round r runs every call once).

    Runs under ``torch.inference_mode`` after ``warmup`` untimed rounds; on a GPU each timed
    call is bracketed by ``torch.cuda.synchronize``.
    """
    times: list[list[float]] = [[] for _ in calls]
    with torch.inference_mode():
        for _ in range(warmup):
            for call in calls:
                call()
        _sync(device)
        for _ in range(repeats):
            for i, call in enumerate(calls):
                start = time.perf_counter()
                call()
                _sync(device)
                times[i].append((time.perf_counter() - start) * 1e3)
    return times


def summarise(times: Sequence[float]) -> tuple[float, float]:
    """(median, p90) of a list of milliseconds; p90 by nearest rank (numpy's ``inverted_cdf``)."""
    return float(statistics.median(times)), float(np.percentile(times, 90, method="inverted_cdf"))


def measure_latency(module: nn.Module, batch: dict, repeats: int, device: torch.device,
                    warmup: int = 3) -> tuple[float, float]:
    """(median, p90) milliseconds per ``module(batch)`` over ``repeats`` timed runs after ``warmup``."""
    return summarise(time_interleaved([lambda: module(batch)], repeats, device, warmup)[0])
