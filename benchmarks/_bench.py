"""Shared by the benchmarks: side-by-side timing, the ratio line, the real AV2 scenario.

Every ``bench_*.py`` has a quick correctness test that runs in the default suite (tiny sizes, no
timing asserted) and a timed test that is skipped unless ``--benchmark-enable`` is given. A timed
test times its two sides **interleaved in one process** (round r runs A then B), so the load of a
shared machine hits both alike, and prints one line: the measured ratio, the target and whether it
is met. Ratios are what to compare across machines; absolute times are not.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import pytest

__all__ = ["timed_only", "skip_unless_timing", "Medians", "interleaved", "report", "av2_sample_dir",
           "train_step_flops", "matmul_call", "sim_av2_val_samples", "sim_av2_val_batch", "optimiser_step"]

_SKIP_REASON = "timed benchmark: run with --benchmark-enable (see benchmarks/README.md)"


def timed_only(benchmark) -> None:
    """Skip a timed benchmark in the default suite (``--benchmark-disable``)."""
    if getattr(benchmark, "disabled", False):
        pytest.skip(_SKIP_REASON)


def skip_unless_timing(config) -> None:
    """The same, for a (module-scoped) fixture that only timed benchmarks need, so the default
    suite does not build it (pytest-benchmark's own rule for when benchmarks are disabled)."""
    if config.getoption("benchmark_disable") and not config.getoption("benchmark_enable"):
        pytest.skip(_SKIP_REASON)


@dataclass
class Medians:
    """Median seconds per call: ``wall`` (``perf_counter``) and ``cpu`` (this process's CPU time,
    ``process_time``: less sensitive to other jobs on a shared machine, blind to waiting)."""

    wall: dict[str, float]
    cpu: dict[str, float]
    rounds_wall: dict[str, list[float]] = field(default_factory=dict)

    def __getitem__(self, name: str) -> float:
        return self.wall[name]

    def ratio(self, a: str, b: str) -> tuple[float, float]:
        """(wall, cpu) ratios ``a / b``."""
        return self.wall[a] / self.wall[b], self.cpu[a] / self.cpu[b]

    def ratio_spread(self, a: str, b: str) -> tuple[float, float]:
        """(min, max) over rounds of the wall-clock ratio ``a / b`` within each round (the calls of one
        round ran back to back, so a slow spell of the machine hits both)."""
        per_round = [x / y for x, y in zip(self.rounds_wall[a], self.rounds_wall[b])]
        return min(per_round), max(per_round)


def interleaved(calls: Mapping[str, Callable[[], Any]], rounds: int, warmup: int = 1) -> Medians:
    """Median seconds of each call over ``rounds`` interleaved rounds, after ``warmup`` rounds."""
    for _ in range(warmup):
        for call in calls.values():
            call()
    wall: dict[str, list[float]] = {name: [] for name in calls}
    cpu: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            call()
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
    return Medians(wall={k: statistics.median(v) for k, v in wall.items()},
                   cpu={k: statistics.median(v) for k, v in cpu.items()}, rounds_wall=wall)


def report(benchmark, line: str, ratio: float, target: str, met: bool, cpu_ratio: float | None = None,
           spread: tuple[float, float] | None = None, **extra: Any) -> None:
    """Print ``line`` with the (wall-clock) ratio, its per-round (min, max) if given, the CPU-time
    ratio if given, and the target; store them in the benchmark's extra_info."""
    benchmark.extra_info.update({"ratio": round(ratio, 3), "target": target, "target_met": met, **extra})
    if spread is not None:
        benchmark.extra_info["ratio_min_max"] = [round(x, 3) for x in spread]
    cpu = f" (rounds {spread[0]:.2f}–{spread[1]:.2f})" if spread is not None else ""
    if cpu_ratio is not None:
        benchmark.extra_info["cpu_time_ratio"] = round(cpu_ratio, 3)
        cpu += f", CPU-time ratio {cpu_ratio:.2f}"
    print(f"\n{line}: ratio {ratio:.2f}{cpu} (target {target}: {'met' if met else 'NOT met'})")


def av2_sample_dir() -> Path:
    """The real AV2 scenario's folder (``LENGTHBENCH_AV2_SAMPLE`` or ``../shared/data/av2-sample``); skips if absent."""
    env = os.environ.get("LENGTHBENCH_AV2_SAMPLE")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "shared/data/av2-sample"
    dirs = sorted(p for p in root.glob("*/*") if p.is_dir()) if root.is_dir() else []
    if not dirs:
        pytest.skip(f"real AV2 sample not found at {root} (set LENGTHBENCH_AV2_SAMPLE)")
    return dirs[0]


def train_step_flops(loss: Callable[[], Any]) -> int:
    """FLOPs of ``loss()["total"].backward()`` that ``torch.utils.flop_counter`` counts: matrix
    products, convolutions and attention, forward and backward (a multiply-add is 2). Element-wise
    work is not counted, so a rate from it compares with a matrix-product rate like for like."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        loss()["total"].backward()
    return int(counter.get_total_flops())


def matmul_call(size: int = 512) -> tuple[Callable[[], Any], int]:
    """A ``size``-cubed fp32 matrix product (this thread's dense rate) and its FLOPs, ``2 size³``."""
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    return (lambda: torch.mm(a, b, out=out)), 2 * size ** 3


def sim_av2_val_samples(cache, size: int) -> list:
    """The first ``size`` built-in ``sim-av2`` val samples (cache in ``cache``)."""
    from lengthbench.data.cache import load_split

    split = load_split("sim-av2", "val", cache_dir=cache, size=size, log=None)
    return [split[i] for i in range(size)]


def sim_av2_val_batch(cache, size: int) -> dict:
    """The first ``size`` built-in ``sim-av2`` val samples as one collated batch (cache in ``cache``)."""
    from lengthbench.data.sample import collate

    return collate(sim_av2_val_samples(cache, size))


def optimiser_step(module, loss: Callable[[], Any], clip: float = 5.0,
                   fused: bool | None = None) -> Callable[[], float]:
    """A training step of ``module``'s trainable parameters: zero_grad, ``loss()["total"]``, backward,
    gradient clipping at ``clip``, AdamW (lr 1e-4; ``fused``: torch's fused kernel, None: its
    default, as the trainer); returns the loss as a float."""
    import torch

    params = [p for p in module.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(params, lr=1e-4, fused=fused)

    def step() -> float:
        optimiser.zero_grad(set_to_none=True)
        total = loss()["total"]
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, clip)
        optimiser.step()
        return float(total.detach())

    return step
