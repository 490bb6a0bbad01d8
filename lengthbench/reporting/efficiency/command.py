"""``lengthbench efficiency``: probe each method at each length on the fixed scenes, write the
record, print a summary (and, against a reference method, latency and FLOPs ratios).

Methods run untrained unless a complete run record with the same config hash and seed exists
(efficiency does not depend on weights); the record says which (``trained``). Finding that record
and loading its weights is the one place reporting imports the runner
(``engine.runner.build_method``, ``load_trained_method``, ``resolve_device``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Sequence

import torch

from lengthbench.core.config import RunConfig
from lengthbench.core.errors import UserError
from lengthbench.core.progress import say
from lengthbench.core.registry import DATASETS
from lengthbench.reporting.efficiency.probe import EfficiencyRow, probe_methods, write_record
from lengthbench.reporting.efficiency.scenes import DEFAULT_SCENES, SCENES_VERSION, load_scene_set

__all__ = ["ratio_lines", "run_efficiency", "device_slug"]


def device_slug(device: torch.device) -> str:
    """The device in a record's file name: ``cpu``, or the GPU model (``cuda-nvidia-h100-80gb-hbm3``),
    so that records of two GPU models never overwrite each other."""
    if device.type != "cuda":
        return device.type
    name = torch.cuda.get_device_name(device)
    return "cuda-" + "-".join("".join(c if c.isalnum() else " " for c in name.lower()).split())


def ratio_lines(rows: Sequence[EfficiencyRow], reference: Optional[str]) -> list[str]:
    """``<method>/<reference>`` latency and FLOPs ratios per length for every other probed method,
    when ``reference`` was probed beside at least one other (none when ``reference`` is None)."""
    by = {(r.method, r.obs_len): r for r in rows}
    names = sorted({r.method for r in rows})
    if reference not in names or len(names) < 2:
        return []
    lines = []
    for name in (n for n in names if n != reference):
        for length in sorted({r.obs_len for r in rows}):
            a, b = by.get((name, length)), by.get((reference, length))
            if a and b and a.flops > 0 and b.flops > 0 and b.latency_ms_median > 0:
                lat, fl = a.latency_ms_median / b.latency_ms_median, a.flops / b.flops
                lines.append(f"{name}/{reference} at {length}: latency {lat:.2f}x (median), FLOPs {fl:.2f}x, "
                             f"latency/FLOPs ratio {lat / fl:.2f}")
    return lines


def _summary(rows: Sequence[EfficiencyRow]) -> str:
    from tabulate import tabulate

    table = [[r.method, r.obs_len, f"{r.params / 1e6:.3f}M", f"{r.params_effective / 1e6:.3f}M",
              f"{sum(r.params_not_on_path.values()) / 1e6:.3f}M", f"{r.flops / 1e9:.3f}G",
              f"{r.latency_ms_median:.1f}", f"{r.latency_ms_p90:.1f}", "yes" if r.trained else "no"] for r in rows]
    return tabulate(table, headers=["method", "obs_len", "params (path)", "of which used", "not on path", "FLOPs",
                                    "latency ms (median)", "p90", "trained"])


def run_efficiency(configs: Sequence[RunConfig], lengths: Optional[Sequence[int]] = None, device: str = "cpu",
                   batch_size: int = 1, scenes: int = DEFAULT_SCENES, repeats: int = 20, warmup: int = 3,
                   threads: Optional[int] = None, ratio_reference: Optional[str] = None,
                   log: Callable[[str], None] = print, progress: Callable[[str], None] = say) -> Path:
    """Probe the method of each config (one per method; all on one dataset, backbone, preset and seed,
    which find each method's run record) at ``lengths`` (None: the protocol's); the record's path.

    ``log`` gets the report (its header, the summary table, the ratios: stdout by default),
    ``progress`` the lines while it runs (each case counted, the timing, the file written: stderr)."""
    from lengthbench.engine.records import ResultStore, config_hash
    from lengthbench.engine.runner import build_method, load_trained_method, resolve_device

    if repeats < 1 or warmup < 0:
        raise UserError("efficiency: --repeats must be at least 1 and --warmup at least 0")
    if threads is not None:
        if threads < 1:
            raise UserError("efficiency: --threads must be at least 1")
        torch.set_num_threads(threads)
    if not configs:
        raise UserError("efficiency: --methods is empty; e.g. --methods it,tapd")
    first = configs[0]
    target = resolve_device(device)
    lengths = tuple(lengths) if lengths else DATASETS.get(first.dataset).protocol.lengths
    scene_set = load_scene_set(first.dataset, scenes, batch_size, first.data_root, first.cache_dir)
    store = ResultStore(first.runs_dir)
    methods, sizes = [], set()
    for config in configs:
        method, _, preset, resolved = build_method(config)
        sizes.add(preset.backbone_size)
        record = store.get(config.method, config.dataset, config_hash(resolved), config.seed)
        trained = False
        checkpoint = record.checkpoint_path() if record is not None else None
        if method.needs_training and checkpoint is not None and record.status == "complete" and checkpoint.exists():
            method, _, _ = load_trained_method(record, store.record_path(config.dataset, config.method,
                                                                         record.config_hash, config.seed))
            trained = True
        methods.append((method, trained))
    size = "-".join(sorted(sizes))
    untrained = [c.method for c, (_, trained) in zip(configs, methods) if not trained]
    if untrained:
        log(f"untrained weights for {', '.join(untrained)} (no complete run record with the same config): "
            "parameters and FLOPs do not depend on the weights; latency hardly does")
    log(f"scenes {SCENES_VERSION}: {scene_set.info['count']} {first.dataset}/val windows, agents "
        f"{scene_set.info['agents']}, lanes {scene_set.info['lanes']}; batches of {batch_size}")
    rows = probe_methods(methods, scene_set, lengths, repeats, target, warmup, log=progress)
    settings = {"dataset": first.dataset, "backbone": first.backbone, "backbone_size": size, "preset": first.preset,
                "batch_size": batch_size, "repeats": repeats, "warmup": warmup, "seed": first.seed,
                "lengths": list(map(int, lengths)), "methods": [c.method for c in configs],
                "flops_counted_on": "cpu",
                "flops_definition": "floating-point operations (a multiply-add is 2), not MACs"}
    name = f"{first.backbone}-{size}-{device_slug(target)}-b{batch_size}.json"
    out = store.root / first.dataset / "efficiency" / name
    write_record(out, rows, scene_set, settings, target)
    log(_summary(rows))
    for line in ratio_lines(rows, ratio_reference):
        log(line)
    log(f"device {rows[0].device}, dtype {rows[0].dtype}, threads {torch.get_num_threads()}, "
        f"torch {torch.__version__}; {repeats} timed runs per scene batch after {warmup} warm-up")
    progress(f"wrote {out}")
    return out
