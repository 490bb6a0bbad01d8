"""Efficiency probes: parameters, FLOPs and latency of each method's inference path per length.

- **Parameters** are counted on ``Method.inference_module(obs_len)`` (each tensor once); the
  method's other parameters (teachers, projection heads, modules of other lengths) are listed
  apart as ``params_not_on_path``.
- **FLOPs** (floating-point operations, not multiply-accumulates) of one forward pass:
  ``torch.utils.flop_counter.FlopCounterMode`` counts matrix products and convolutions; since
  DeMo's selective scan is made of element-wise operations that it does not count, every
  element-wise arithmetic op is also counted at one FLOP per output element. Operations that
  neither covers are tallied by output size; if they exceed ``UNCOUNTED_LIMIT`` of the elements
  produced, the probe fails rather than report a number that misses real work.
- **Latency**: median and p90 over ``repeats`` timed forward passes after warm-up under
  ``torch.inference_mode``, with CUDA synchronisation on a GPU; device, dtype, threads and torch
  version are recorded.

The probe runs on a fixed, versioned set of scenes: the first ``batch_size`` samples of the
dataset's test split (for the built-in datasets these are fixed by the generator's seeds); their
agent and lane counts are recorded. Methods run untrained unless a complete run record exists
(efficiency does not depend on weights), and say which.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from lengthbench.errors import UserError
from lengthbench.protocol import truncate_batch

__all__ = ["EfficiencyRow", "count_parameters", "count_flops", "measure_latency", "probe_method",
           "efficiency_from_args", "EFFICIENCY_SCENES_VERSION", "UNCOUNTED_LIMIT"]

EFFICIENCY_SCENES_VERSION = "test-split-head-v1"
UNCOUNTED_LIMIT = 0.05

# Element-wise arithmetic: one FLOP per output element (transcendentals included, as is usual).
_ELEMENTWISE = {
    "add", "sub", "mul", "div", "neg", "exp", "log", "log1p", "expm1", "sqrt", "rsqrt", "pow", "abs",
    "sigmoid", "tanh", "silu", "gelu", "relu", "elu", "softplus", "reciprocal", "clamp", "clamp_min",
    "clamp_max", "maximum", "minimum", "where", "sin", "cos", "atan2", "hardtanh", "leaky_relu",
    "_softmax", "_log_softmax", "native_layer_norm", "native_batch_norm", "_native_batch_norm_legit_no_training",
    "mean", "sum", "amax", "amin", "max", "min", "var", "var_mean", "norm", "linalg_vector_norm", "addcmul",
    "addcdiv", "lerp", "cumsum", "cumprod", "logsumexp", "softmax", "erf", "square", "rsub", "remainder",
    "floor", "ceil", "round", "sign", "_to_copy", "lt", "le", "gt", "ge", "eq", "ne", "logical_and",
    "logical_or", "logical_not", "bitwise_and", "bitwise_or", "bitwise_not", "masked_fill", "ones_like",
}
# Data movement and bookkeeping: no arithmetic.
_MOVEMENT = {
    "view", "reshape", "_unsafe_view", "permute", "transpose", "t", "expand", "clone", "copy_", "cat",
    "stack", "slice", "select", "index_select", "gather", "scatter", "index", "index_put", "unsqueeze",
    "squeeze", "flip", "repeat", "contiguous", "split", "split_with_sizes", "unbind", "narrow", "zeros",
    "zeros_like", "empty", "empty_like", "full", "full_like", "fill", "fill_", "arange", "new_zeros",
    "new_ones", "new_empty", "new_full", "detach", "alias", "lift_fresh", "_reshape_alias", "as_strided",
    "constant_pad_nd", "embedding", "scalar_tensor", "ones", "masked_select", "nonzero", "sort", "argsort",
    "topk", "argmax", "argmin", "any", "all", "unfold", "roll", "tril", "triu", "linspace", "zero_",
    "_local_scalar_dense", "sym_size", "sym_stride", "is_same_size", "copy", "expand_as", "type_as",
    "masked_scatter", "rand", "randn", "bernoulli", "native_dropout", "dropout", "lift_fresh_copy",
    "diagonal", "view_as", "split_with_sizes_copy", "select_scatter", "slice_scatter", "movedim",
    "repeat_interleave", "unsqueeze_", "_unsafe_index", "resize_", "set_", "bucketize", "searchsorted",
    "index_add", "masked_fill_", "rsub_", "bitwise_xor", "logical_xor", "isnan", "isinf", "isfinite",
}


class _ElementwiseCounter(TorchDispatchMode):
    """Counts element-wise FLOPs and the output elements of ops that nobody counts."""

    def __init__(self, matmul_ops: set[str]) -> None:
        super().__init__()
        self.matmul_ops = matmul_ops
        self.elementwise_flops = 0
        self.produced = 0
        self.uncounted = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        name = func.overloadpacket.__name__.rstrip("_") if hasattr(func, "overloadpacket") else str(func)
        outputs = out if isinstance(out, (tuple, list)) else (out,)
        numel = sum(o.numel() for o in outputs if isinstance(o, torch.Tensor))
        self.produced += numel
        if name in self.matmul_ops or name in _MOVEMENT:
            pass
        elif name in _ELEMENTWISE:
            inputs = max((a.numel() for a in args if isinstance(a, torch.Tensor)), default=numel)
            # Reductions cost one FLOP per input element; pointwise ops one per output element.
            self.elementwise_flops += max(numel, inputs) if name in ("mean", "sum", "amax", "amin", "max", "min",
                                                                     "var", "var_mean", "norm", "linalg_vector_norm",
                                                                     "logsumexp") else numel
        else:
            self.uncounted[name] += numel
        return out


@dataclass
class EfficiencyRow:
    method: str
    obs_len: int
    params: int
    params_not_on_path: int
    flops: int
    matmul_flops: int
    elementwise_flops: int
    latency_ms_median: float
    latency_ms_p90: float
    device: str
    dtype: str
    threads: int
    torch_version: str
    batch_size: int
    trained: bool
    scenes: dict[str, Any] = field(default_factory=dict)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in {id(p): p for p in module.parameters()}.values())


def count_flops(module: nn.Module, batch: dict) -> tuple[int, int, int]:
    """(total, matmul/conv, element-wise) FLOPs of ``module(batch)``; raises if uncounted ops are material."""
    matmul_counter = FlopCounterMode(display=False)
    matmul_ops = {getattr(op, "__name__", str(op)).split(".")[-1] for op in matmul_counter.flop_registry}
    matmul_ops |= {"mm", "bmm", "addmm", "baddbmm", "convolution", "_convolution", "matmul", "linear",
                   "_scaled_dot_product_efficient_attention", "_scaled_dot_product_flash_attention",
                   "_scaled_dot_product_flash_attention_for_cpu", "addbmm", "conv1d", "einsum"}
    elementwise = _ElementwiseCounter(matmul_ops)
    with torch.inference_mode(), matmul_counter, elementwise:
        module(batch)
    matmul = int(matmul_counter.get_total_flops())
    uncounted = sum(elementwise.uncounted.values())
    if elementwise.produced and uncounted / elementwise.produced > UNCOUNTED_LIMIT:
        worst = ", ".join(f"{k}={v}" for k, v in elementwise.uncounted.most_common(5))
        raise UserError(f"FLOP count incomplete: {uncounted / elementwise.produced:.1%} of produced elements come "
                        f"from operations without a FLOP rule ({worst}); add them to lengthbench.efficiency")
    return matmul + elementwise.elementwise_flops, matmul, elementwise.elementwise_flops


def measure_latency(module: nn.Module, batch: dict, repeats: int, device: torch.device,
                    warmup: int = 3) -> tuple[float, float]:
    """(median, p90) milliseconds per forward over ``repeats`` timed runs after ``warmup``."""
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    times = []
    with torch.inference_mode():
        for _ in range(warmup):
            module(batch)
        sync()
        for _ in range(repeats):
            start = time.perf_counter()
            module(batch)
            sync()
            times.append((time.perf_counter() - start) * 1e3)
    times.sort()
    p90 = times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))]
    return statistics.median(times), p90


def probe_method(method, batch: dict, lengths: Sequence[int], repeats: int, device: torch.device,
                 trained: bool, scenes: dict[str, Any]) -> list[EfficiencyRow]:
    """One ``EfficiencyRow`` per length for ``method`` on ``batch`` (already on ``device``)."""
    method.to(device)
    method.train_mode(False)
    all_params = count_parameters(nn.ModuleDict(method.modules())) if method.modules() else 0
    rows = []
    for length in lengths:
        module = method.inference_module(int(length)).to(device).eval()
        truncated = truncate_batch(batch, int(length), method.protocol)
        params = count_parameters(module)
        total, matmul, elementwise = count_flops(module, truncated)
        median, p90 = measure_latency(module, truncated, repeats, device)
        rows.append(EfficiencyRow(
            method=method.name, obs_len=int(length), params=params, params_not_on_path=max(all_params - params, 0),
            flops=total, matmul_flops=matmul, elementwise_flops=elementwise, latency_ms_median=median,
            latency_ms_p90=p90, device=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            dtype=str(next(iter(module.parameters())).dtype) if params else "float32",
            threads=torch.get_num_threads(), torch_version=torch.__version__,
            batch_size=int(batch["agent_hist_pos"].shape[0]), trained=trained, scenes=scenes))
    return rows


def _scene_batch(dataset: str, batch_size: int, cache_dir: Optional[str], device: torch.device) -> tuple[dict, dict]:
    from lengthbench.data.cache import load_split
    from lengthbench.data.sample import collate, to_device

    data = load_split(dataset, "test", cache_dir=cache_dir, windows="end", size=max(batch_size, 1))
    if len(data) < batch_size:
        raise UserError(f"efficiency: the {dataset} test split has {len(data)} samples, fewer than --batch-size {batch_size}")
    batch = collate([data[i] for i in range(batch_size)])
    scenes = {"version": EFFICIENCY_SCENES_VERSION, "dataset": dataset, "split": "test",
              "scenario_ids": list(batch["scenario_id"]),
              "agents": [int(x) for x in batch["agent_mask"].sum(dim=1)],
              "lanes": [int(x) for x in batch["lane_mask"].sum(dim=1)]}
    return to_device(batch, device), scenes


def efficiency_from_args(args: argparse.Namespace) -> int:
    from tabulate import tabulate

    from lengthbench.results import ResultStore, atomic_write_text, config_hash
    from lengthbench.runner import RunSpec, build_method, resolve_device
    from lengthbench.train import load_checkpoint
    from lengthbench.protocol import parse_lengths
    from lengthbench.registry import DATASETS

    if args.batch_size < 1 or args.repeats < 1:
        raise UserError("efficiency: --batch-size and --repeats must be at least 1")
    device = resolve_device(args.device)
    protocol = DATASETS.get(args.dataset).protocol
    try:
        lengths = parse_lengths(args.lengths, protocol) if args.lengths else protocol.lengths
    except ValueError as error:
        raise UserError(str(error)) from None
    batch, scenes = _scene_batch(args.dataset, args.batch_size, args.cache_dir, device)
    store = ResultStore(args.runs_dir)
    rows: list[EfficiencyRow] = []
    for name in [m.strip() for m in args.methods.split(",") if m.strip()]:
        spec = RunSpec(method=name, dataset=args.dataset, preset=args.preset, backbone=args.backbone)
        method, _, _, config = build_method(spec)
        record = store.get(name, args.dataset, config_hash(config), 0)
        trained = False
        if record is not None and record.checkpoint and Path(record.checkpoint).exists():
            method.load_state_dict(load_checkpoint(Path(record.checkpoint))["modules"])
            trained = True
        rows += probe_method(method, batch, lengths, args.repeats, device, trained, scenes)
    out = store.root / args.dataset / "efficiency" / f"{args.backbone}-{args.preset or 'default'}-{device.type}-b{args.batch_size}.json"
    atomic_write_text(out, json.dumps([row.__dict__ for row in rows], indent=2) + "\n")
    table = [[r.method, r.obs_len, f"{r.params / 1e6:.3f}M", f"{r.flops / 1e9:.3f}G", f"{r.latency_ms_median:.1f}",
              f"{r.latency_ms_p90:.1f}", "yes" if r.trained else "no"] for r in rows]
    print(tabulate(table, headers=["method", "obs_len", "params", "FLOPs", "latency ms (median)", "p90", "trained"]))
    print(f"scenes: {scenes['version']} {scenes['dataset']}/test, agents {scenes['agents']}, lanes {scenes['lanes']}; "
          f"device {rows[0].device if rows else device}, threads {torch.get_num_threads()}, torch {torch.__version__}")
    print(f"wrote {out}")
    return 0
