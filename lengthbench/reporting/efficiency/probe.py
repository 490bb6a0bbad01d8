"""The probe: parameters, FLOPs and latency of every (method, length), and the record it writes.

Parameters and FLOPs are counted on the CPU (where every op is an ATen op; optional CUDA kernels
such as ``mamba_ssm`` would be invisible to the counter), then every method moves to the device
and all cases are timed interleaved. The record (``RECORD_SCHEMA``) is what the ``efficiency``
table reads (``lengthbench.reporting.tables.efficiency``).
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import statistics
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Final, Optional, Sequence

import torch
from torch import nn

from lengthbench.backbones.layers.lane_encoder import set_blank_packing
from lengthbench.core.progress import Progress
from lengthbench.core.protocol import truncate_batch
from lengthbench.reporting.efficiency.flops import FlopCount, count_flops
from lengthbench.reporting.efficiency.latency import summarise, time_interleaved
from lengthbench.reporting.efficiency.params import ParamCount, parameter_usage
from lengthbench.reporting.efficiency.scenes import SceneSet

__all__ = ["RECORD_SCHEMA", "EfficiencyRow", "probe_methods", "environment", "write_record"]

RECORD_SCHEMA: Final = "lengthbench.reporting.efficiency/1"

@dataclass
class EfficiencyRow:
    """One (method, length) of an efficiency record (what the ``efficiency`` table reads)."""

    method: str
    obs_len: int
    params: int
    params_effective: int
    params_on_path: dict[str, int]
    params_not_on_path: dict[str, int]
    params_training_only: dict[str, int]
    flops: float
    matmul_flops: float
    elementwise_flops: float
    flops_uncounted_share: float
    flops_per_scene: list[float]
    latency_ms_median: float
    latency_ms_p90: float
    latency_ms_mean: float
    timed_runs: int
    device: str
    dtype: str
    threads: int
    torch_version: str
    batch_size: int
    trained: bool
    flops_by_op: dict[str, float] = field(default_factory=dict)
    # Peak device memory a forward pass of the case's first batch allocates beyond what was
    # allocated before it (MiB; CUDA only, None on the CPU, whose allocator keeps no such statistic).
    peak_memory_mib: Optional[float] = None


def _dtype_of(module: nn.Module) -> str:
    first = next(iter(module.parameters()), None)
    return str(first.dtype).removeprefix("torch.") if first is not None else "float32"


def _device_name(device: torch.device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def probe_methods(methods: Sequence[tuple[Any, bool]], scenes: SceneSet, lengths: Sequence[int], repeats: int,
                  device: torch.device, warmup: int = 3,
                  log: Optional[Callable[[str], None]] = None) -> list[EfficiencyRow]:
    """One row per (method, length). ``methods``: (method, trained) pairs, on the CPU.

    Parameters and FLOPs are counted on the CPU; then every method moves to ``device`` and all
    cases are timed interleaved (``time_interleaved``). The lane encoders run their dense pass
    throughout (``set_blank_packing(…, False)``): the CPU-only packing of blank lanes would make
    the FLOPs depend on the scenes' padding and differ from what a GPU runs.
    """
    say = log or (lambda message: None)
    static: list[tuple[Any, bool, int, ParamCount, list[FlopCount], nn.Module]] = []
    counting = Progress("efficiency counting", len(methods) * len(lengths), unit="case", announce=False,
                        enabled=log is not None)
    with counting:
        for method, trained in methods:
            method.to("cpu")
            method.train_mode(False)
            for root in method.modules().values():
                set_blank_packing(root, False)
            for length in lengths:
                module = method.inference_module(int(length)).eval()
                truncated = [truncate_batch(b, int(length), method.protocol) for b in scenes.batches]
                params = parameter_usage(method, int(length), truncated[0])
                flops = [count_flops(lambda b=b, m=module: m(b)) for b in truncated]
                static.append((method, trained, int(length), params, flops, module))
                say(f"  {method.name} at {length}: {params.on_path / 1e6:.3f}M params, "
                    f"{statistics.fmean(f.total for f in flops) / 1e9:.3f} GFLOPs")
                counting.update(1)
    from lengthbench.data.sample import to_device

    on_device = [to_device(b, device) for b in scenes.batches]
    calls, owners = [], []
    for index, (method, _, length, _, _, module) in enumerate(static):
        method.to(device)
        for batch in on_device:
            truncated = truncate_batch(batch, length, method.protocol)
            calls.append(lambda m=module, b=truncated: m(b))
            owners.append(index)
    say(f"  timing {len(calls)} cases × {repeats} repeats (interleaved, {warmup} warm-up rounds)")
    times = time_interleaved(calls, repeats, device, warmup, progress="efficiency timing" if log else None)
    peaks = [_peak_memory_mib(calls[owners.index(index)], device) for index in range(len(static))]
    pooled: list[list[float]] = [[] for _ in static]
    for owner, values in zip(owners, times, strict=True):
        pooled[owner] += values
    rows = []
    for (method, trained, length, params, flops, module), values, peak in zip(static, pooled, peaks, strict=True):
        median, p90 = summarise(values)
        by_op: Counter = Counter()
        for f in flops:
            by_op.update(f.by_op)
        rows.append(EfficiencyRow(
            method=method.name, obs_len=length, params=params.on_path, params_effective=params.effective,
            params_on_path=params.on_path_by_module, params_not_on_path=params.not_on_path,
            params_training_only=params.training_only,
            flops=statistics.fmean(f.total for f in flops), matmul_flops=statistics.fmean(f.matmul for f in flops),
            elementwise_flops=statistics.fmean(f.elementwise for f in flops),
            flops_uncounted_share=max(f.uncounted_share for f in flops),
            flops_per_scene=[f.total / int(b["agent_hist_pos"].shape[0])
                             for f, b in zip(flops, scenes.batches, strict=True)],
            latency_ms_median=median, latency_ms_p90=p90, latency_ms_mean=statistics.fmean(values),
            timed_runs=len(values), device=_device_name(device), dtype=_dtype_of(module),
            threads=torch.get_num_threads(), torch_version=torch.__version__,
            batch_size=int(scenes.batches[0]["agent_hist_pos"].shape[0]), trained=trained,
            flops_by_op={k: v / len(flops) for k, v in by_op.most_common(12)}, peak_memory_mib=peak))
    return rows


def _peak_memory_mib(call: Callable[[], Any], device: torch.device) -> Optional[float]:
    """MiB that one ``call()`` allocates at its peak beyond what was allocated before (CUDA; None elsewhere)."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    with torch.inference_mode():
        call()
    torch.cuda.synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - before) / 2**20


def environment(device: torch.device) -> dict[str, Any]:
    from lengthbench.backbones.layers.mamba import has_cuda_kernel

    return {"device": _device_name(device), "device_type": device.type, "threads": torch.get_num_threads(),
            "torch_version": torch.__version__, "python": platform.python_version(),
            "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cuda": torch.version.cuda, "mamba_cuda_kernel": has_cuda_kernel() and device.type == "cuda",
            "mha_fastpath": torch.backends.mha.get_fastpath_enabled()}


def write_record(path: Path, rows: Sequence[EfficiencyRow], scenes: SceneSet, settings: dict[str, Any],
                 device: torch.device) -> Path:
    """Write the efficiency record (``{"schema", "created", "settings", "environment", "scenes", "rows"}``)."""
    from lengthbench.core.io import atomic_write_text

    record = {"schema": RECORD_SCHEMA, "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
              "settings": settings, "environment": environment(device), "scenes": scenes.info,
              "rows": [asdict(row) for row in rows]}
    return atomic_write_text(path, json.dumps(record, indent=2) + "\n")
