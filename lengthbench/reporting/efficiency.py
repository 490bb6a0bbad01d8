"""Efficiency probes: parameters, FLOPs and latency of each method's inference path per length.

``lengthbench efficiency --methods it,tapd --lengths 10,20,30,40`` writes one efficiency record
(``<runs>/<dataset>/efficiency/<backbone>-<size>-<device>-b<batch>.json``) that the
``efficiency`` table reads (``lengthbench.reporting.tables.efficiency``).

- **Scenes.** A fixed, versioned set: the first ``--scenes`` samples (windows ending at
  ``t_obs``) of the dataset's ``val`` split (``SCENES_VERSION``). Built-in datasets fix them by
  their seeds and the generator's source digest, real ones by the reader's sorted order; the
  record holds that identity and every scene's id and agent and lane counts. Batches of
  ``--batch-size`` consecutive scenes are cropped to their own largest scene (``collate``).
- **Parameters** (each tensor once). ``params``: everything in
  ``Method.inference_module(obs_len)``, i.e. what must be deployed to serve that length (TaPD:
  OAF + TBM below ``t_obs``, OAF alone at ``t_obs``; IT: the model of that length).
  Listed apart: ``params_not_on_path`` (the method's modules that this length does not run:
  IT's other models, TaPD's TBM at ``t_obs``) and ``params_training_only`` (parameters on the
  path that do not influence the prediction at this length, found by one backward pass from the
  prediction with random weights: DeMo's auxiliary heads that only feed losses, e.g. Laplace
  scales, the dense and mode-query heads and the other agents' head, and the length-specific
  norm rows of the other trained lengths). ``params_effective`` = ``params`` minus those.
- **FLOPs** (floating-point operations; a multiply-add counts 2, these are not MACs) of one
  forward pass of ``inference_module`` on one batch, mean over the scene batches.
  ``torch.utils.flop_counter.FlopCounterMode`` counts matrix products, convolutions and
  attention (CPU's fused attention kernel is given torch's own SDPA formula; PyTorch's fused
  ``nn.MultiheadAttention`` fast path is switched off while counting so that its projections
  and attention are seen; it is the same arithmetic). DeMo's selective scan and norms are
  element-wise, which FlopCounterMode ignores, so a second dispatch mode beneath it counts every
  element-wise op that FlopCounterMode could not decompose further: one FLOP per output element
  (``_ELEMENTWISE_COST`` for fused ops such as ``addcmul``), reductions one per input element.
  Data movement (views, copies, indexing, ``cat`` …) costs nothing. Any other op is
  *uncounted*; it is priced at one FLOP per element it reads or writes (a lower bound), and
  when that exceeds ``UNCOUNTED_LIMIT`` of the total, or an uncounted op looks like a hidden
  matrix product (``_HIDDEN_MATMUL``), the probe raises instead of reporting a number that
  misses real work. FLOPs are counted on the CPU (before moving to ``--device``), where every
  op is an ATen op; optional CUDA kernels (``mamba_ssm``) would be invisible to the counter.
- **Latency.** Median and p90 (nearest rank) in milliseconds over ``--repeats`` timed forward
  passes per scene batch, after ``--warmup`` untimed ones, under ``torch.inference_mode``, with
  ``torch.cuda.synchronize`` around each timed pass on a GPU. All (method, length) cases are
  timed **interleaved** (round r times every case once), so slow drift of a shared machine
  affects them alike and ratios between methods stay meaningful. Device, dtype, threads and
  torch version are recorded.

Methods run untrained unless a complete run record with the same config hash and seed exists
(efficiency does not depend on weights); the record says which (``trained``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import statistics
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Final, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from lengthbench.core.errors import UserError
from lengthbench.core.protocol import truncate_batch

__all__ = [
    "EfficiencyRow", "FlopCount", "ParamCount", "SceneSet", "count_parameters", "count_flops",
    "parameter_usage", "measure_latency", "time_interleaved", "load_scene_set", "probe_methods",
    "write_record", "efficiency_from_args", "SCENES_VERSION", "UNCOUNTED_LIMIT", "RECORD_SCHEMA",
]

SCENES_VERSION: Final = "val-head-v1"  # the first N windows (ending at t_obs) of the val split
RECORD_SCHEMA: Final = "lengthbench.reporting.efficiency/1"
UNCOUNTED_LIMIT: Final = 0.01  # largest share of (lower-bound) FLOPs allowed in ops without a rule
DEFAULT_SCENES: Final = 8

_aten = torch.ops.aten

# Element-wise arithmetic: FLOPs per output element (default 1; transcendentals count 1, as is usual).
_ELEMENTWISE_COST: Final = {"addcmul": 2, "addcdiv": 2, "lerp": 2, "native_layer_norm": 5,
                            "native_batch_norm": 2, "_native_batch_norm_legit_no_training": 2,
                            "_native_batch_norm_legit": 4, "_softmax": 4, "_log_softmax": 4, "var_mean": 3}
_ELEMENTWISE: Final = frozenset({
    "add", "sub", "rsub", "mul", "div", "neg", "exp", "exp2", "log", "log2", "log1p", "expm1", "sqrt", "rsqrt",
    "pow", "abs", "sigmoid", "tanh", "silu", "gelu", "relu", "elu", "softplus", "reciprocal", "clamp", "clamp_min",
    "clamp_max", "maximum", "minimum", "where", "sin", "cos", "atan2", "atan", "hardtanh", "leaky_relu", "erf",
    "square", "remainder", "fmod", "floor", "ceil", "round", "trunc", "sign", "lt", "le", "gt", "ge", "eq", "ne",
    "logical_and", "logical_or", "logical_not", "logical_xor", "bitwise_and", "bitwise_or", "bitwise_not",
    "bitwise_xor", "masked_fill", "isnan", "isinf", "isfinite", "nan_to_num", "xlogy",
    "_softmax", "_log_softmax", "native_layer_norm", "native_batch_norm", "_native_batch_norm_legit_no_training",
    "_native_batch_norm_legit", "addcmul", "addcdiv", "lerp", "cumsum", "cumprod",
}) | frozenset(_ELEMENTWISE_COST)
# Reductions: one FLOP per input element.
_REDUCTIONS: Final = frozenset({"sum", "mean", "amax", "amin", "max", "min", "var", "var_mean", "std", "norm",
                                "linalg_vector_norm", "logsumexp", "prod", "aminmax", "argmax", "argmin"})
# Data movement and bookkeeping: no arithmetic.
_MOVEMENT: Final = frozenset({
    "view", "reshape", "_unsafe_view", "_reshape_alias", "permute", "transpose", "t", "expand", "clone", "copy_",
    "copy", "_to_copy", "cat", "stack", "slice", "select", "index_select", "gather", "scatter", "index",
    "index_put", "index_copy", "index_add", "unsqueeze", "squeeze", "flip", "repeat", "split", "split_with_sizes",
    "unbind", "narrow", "zeros", "zeros_like", "empty", "empty_like", "empty_strided", "full", "full_like", "fill",
    "arange", "new_zeros", "new_ones", "new_empty", "new_empty_strided", "new_full", "detach", "alias", "lift_fresh",
    "lift_fresh_copy", "as_strided", "constant_pad_nd", "embedding", "scalar_tensor", "ones", "ones_like",
    "masked_select", "nonzero", "_unique2", "unique_dim", "sort", "argsort", "topk", "any", "all", "unfold", "roll", "tril", "triu",
    "linspace", "zero", "_local_scalar_dense", "is_same_size", "expand_as", "masked_scatter", "rand", "randn",
    "rand_like", "randn_like", "bernoulli", "diagonal", "view_as", "select_scatter", "slice_scatter", "movedim",
    "repeat_interleave", "_unsafe_index", "resize", "set", "bucketize", "searchsorted", "unsqueeze_copy",
    "split_copy", "slice_copy", "_unsafe_split", "equal", "item", "sym_size", "sym_stride", "sym_numel",
    "_has_compatible_shallow_copy_type", "result_type", "count_nonzero",
})
# Uncounted ops whose name suggests a matrix product or a fused layer: always an error.
_HIDDEN_MATMUL: Final = ("mm", "matmul", "linear", "conv", "attention", "einsum", "lstm", "gru", "rnn", "tensordot",
                         "dot", "mv", "baddbmm", "addbmm", "addmv", "addr", "outer", "kron")


def _op_name(func: Any) -> str:
    """ATen op name without the in-place underscore (``mul_`` → ``mul``)."""
    packet = getattr(func, "overloadpacket", None)
    name = packet.__name__ if packet is not None else str(func)
    return name[:-1] if name.endswith("_") and len(name) > 1 else name


def _numel(values: Any) -> int:
    if isinstance(values, Tensor):
        return values.numel()
    if isinstance(values, (list, tuple)):
        return sum(_numel(v) for v in values)
    return 0


class _ElementwiseCounter(TorchDispatchMode):
    """Beneath ``FlopCounterMode``: sees the ops it could not decompose and prices the
    element-wise ones (``_ELEMENTWISE_COST``, reductions per input element); tallies the rest."""

    def __init__(self, counted: set) -> None:
        super().__init__()
        self.counted = counted  # op packets FlopCounterMode has a formula for
        self.flops = 0
        self.by_op: Counter = Counter()
        self.uncounted: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if getattr(func, "overloadpacket", None) in self.counted:
            return out
        name = _op_name(func)
        if name in _MOVEMENT:
            return out
        produced = _numel(out)
        if name in _REDUCTIONS:
            cost = max(_numel(args[0]) if args else 0, produced)
        elif name in _ELEMENTWISE:
            cost = _ELEMENTWISE_COST.get(name, 1) * produced
        else:
            self.uncounted[name] += produced + _numel(list(args))
            return out
        self.flops += cost
        self.by_op[name] += cost
        return out


@dataclass
class FlopCount:
    """FLOPs of one forward pass. ``total = matmul + elementwise``; ``uncounted_share`` is the
    lower-bound share of ops without a rule; ``by_op`` FLOPs per ATen op."""

    total: int
    matmul: int
    elementwise: int
    uncounted_share: float
    uncounted_ops: dict[str, int] = field(default_factory=dict)
    by_op: dict[str, int] = field(default_factory=dict)


def _sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _matmul_counter() -> FlopCounterMode:
    # On CPU, SDPA runs the fused ``_scaled_dot_product_flash_attention_for_cpu``, which torch's
    # registry lacks; its arithmetic is SDPA's (same argument order: query, key, value, …).
    extra = {}
    cpu_sdpa = getattr(_aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    if cpu_sdpa is not None:
        extra[cpu_sdpa] = _sdpa_flops
    return FlopCounterMode(display=False, custom_mapping=extra)


def count_flops(forward: Callable[[], Any], limit: float = UNCOUNTED_LIMIT) -> FlopCount:
    """FLOPs of ``forward()`` (run once under ``torch.inference_mode``).

    Raises ``UserError`` when ops without a FLOP rule are a material share (> ``limit``) or one
    of them looks like a hidden matrix product.
    """
    matmul_counter = _matmul_counter()
    counted = {getattr(k, "overloadpacket", k) for k in matmul_counter.flop_registry}
    elementwise = _ElementwiseCounter(counted)
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        # The element-wise counter is entered first, so it sits *beneath* FlopCounterMode and sees
        # only what that mode could not decompose (composite ops arrive as their parts).
        with torch.inference_mode(), elementwise, matmul_counter:
            forward()
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    matmul = int(matmul_counter.get_total_flops())
    by_op = Counter({str(getattr(k, "__name__", k)): int(v)
                     for k, v in matmul_counter.get_flop_counts().get("Global", {}).items()})
    by_op.update(elementwise.by_op)
    total = matmul + elementwise.flops
    uncounted = sum(elementwise.uncounted.values())
    share = uncounted / max(total + uncounted, 1)
    hidden = [n for n in elementwise.uncounted if any(h in n.lower() for h in _HIDDEN_MATMUL)]
    if hidden or share > limit:
        worst = ", ".join(f"{k} ({v:,} elements)" for k, v in elementwise.uncounted.most_common(6))
        why = (f"op(s) {', '.join(sorted(hidden))} look like matrix products without a FLOP rule" if hidden else
               f"ops without a FLOP rule are at least {share:.1%} of the work (limit {limit:.0%})")
        raise UserError(f"FLOP count incomplete: {why}: {worst}; give them a rule in lengthbench.reporting.efficiency "
                        "(_ELEMENTWISE, _REDUCTIONS, _MOVEMENT or FlopCounterMode's custom_mapping)")
    return FlopCount(total=total, matmul=matmul, elementwise=elementwise.flops, uncounted_share=share,
                     uncounted_ops=dict(elementwise.uncounted.most_common(10)), by_op=dict(by_op.most_common()))


# ---------------------------------------------------------------------------------------------
# Parameters


def count_parameters(module: nn.Module) -> int:
    """Parameters of ``module``, each tensor once (shared tensors are not double-counted)."""
    return sum(p.numel() for p in {id(p): p for p in module.parameters()}.values())


@dataclass
class ParamCount:
    """Parameters of one length's inference path (see the module docstring)."""

    on_path: int
    effective: int
    on_path_by_module: dict[str, int]
    not_on_path: dict[str, int]
    training_only: dict[str, int]


def _prediction_tensors(prediction: Any) -> list[Tensor]:
    names = ("traj", "prob", "backfill", "backfill_prob")
    return [t for t in (getattr(prediction, n, None) for n in names) if isinstance(t, Tensor) and t.is_floating_point()]


def _group(name: str, depth: int = 4) -> str:
    """The module holding parameter ``name``, cut to ``depth`` levels (``oaf.backbone.time_decoder.predictor``)."""
    return ".".join(name.split(".")[:-1][:depth]) or name


def parameter_usage(method: Any, obs_len: int, batch: dict) -> ParamCount:
    """Which parameters serve ``obs_len``: on the path, not on it, and on it but training-only.

    One forward + backward of ``method.predict`` (eval mode, grad enabled) from a random linear
    function of every prediction tensor; a parameter tensor (a ``LengthNorm`` row, for
    length-specific norms) with no gradient does not influence the prediction.
    """
    from lengthbench.backbones.layers.norms import LengthNorm

    path = method.inference_module(int(obs_len))
    path_params = {id(p) for p in path.parameters()}
    modules = method.modules()
    not_on_path = {}
    for name, module in modules.items():
        rest = {id(p): p for p in module.parameters() if id(p) not in path_params}
        if rest:
            not_on_path[name] = sum(p.numel() for p in rest.values())
    by_module = {name: sum(p.numel() for p in {id(p): p for p in module.parameters()}.values() if id(p) in path_params)
                 for name, module in modules.items()}
    by_module = {k: v for k, v in by_module.items() if v}
    if set(by_module) == set() and path_params:
        by_module = {"inference_module": count_parameters(path)}

    named: dict[int, tuple[str, nn.Parameter]] = {}
    for name, p in path.named_parameters(remove_duplicate=True):
        named.setdefault(id(p), (name, p))
    norm_rows = {id(m.weight) for m in path.modules() if isinstance(m, LengthNorm) and m.is_length_specific}
    norm_rows |= {id(m.bias) for m in path.modules()
                  if isinstance(m, LengthNorm) and m.is_length_specific and m.bias is not None}
    saved = {id(p): p.grad for _, p in named.values()}
    requires = {id(p): p.requires_grad for _, p in named.values()}
    generator = torch.Generator().manual_seed(0)
    try:
        for _, p in named.values():
            p.grad = None
            p.requires_grad_(True)
        with torch.enable_grad():
            outputs = [t for t in _prediction_tensors(method.predict(batch, int(obs_len))) if t.requires_grad]
            if outputs:  # else nothing on the path has a parameter that reaches the prediction
                objective = sum((t.float() * torch.randn(t.shape, generator=generator).to(t.device)).sum()
                                for t in outputs)
                objective.backward()
        training_only: Counter = Counter()
        for pid, (name, p) in named.items():
            grad = p.grad
            if grad is None or not bool(grad.ne(0).any()):
                training_only[_group(name)] += p.numel()
            elif pid in norm_rows:
                unused_rows = int((grad.reshape(grad.shape[0], -1).ne(0).sum(dim=1) == 0).sum())
                if unused_rows:
                    training_only["length-specific norms of other lengths"] += unused_rows * grad[0].numel()
    finally:
        for pid, (_, p) in named.items():
            p.grad = saved[pid]
            p.requires_grad_(requires[pid])
    on_path = count_parameters(path)
    return ParamCount(on_path=on_path, effective=on_path - sum(training_only.values()), on_path_by_module=by_module,
                      not_on_path=not_on_path, training_only=dict(training_only.most_common()))


# ---------------------------------------------------------------------------------------------
# Latency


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


# ---------------------------------------------------------------------------------------------
# Scenes


@dataclass
class SceneSet:
    """The fixed scene set: batches (on CPU) and what identifies them."""

    batches: list[dict]
    info: dict[str, Any]


def load_scene_set(dataset: str, count: int = DEFAULT_SCENES, batch_size: int = 1, data_root: Optional[str] = None,
                   cache_dir: Optional[str] = None) -> SceneSet:
    """The first ``count`` val windows of ``dataset`` in batches of ``batch_size`` (``SCENES_VERSION``)."""
    from lengthbench.data.cache import load_split
    from lengthbench.data.sample import collate
    from lengthbench.core.registry import DATASETS

    if count < 1 or batch_size < 1:
        raise UserError("efficiency: --scenes and --batch-size must be at least 1")
    if count < batch_size:
        raise UserError(f"efficiency: --scenes {count} is fewer than --batch-size {batch_size}; give at least one batch")
    spec = DATASETS.get(dataset)
    data = load_split(dataset, "val", data_root=data_root, cache_dir=cache_dir, windows="end", size=count, log=None)
    if len(data) < count:
        raise UserError(f"efficiency: the {dataset} val split has {len(data)} windows, fewer than --scenes {count}")
    used = (count // batch_size) * batch_size
    samples = [data[i] for i in range(used)]
    batches = [collate(samples[i:i + batch_size]) for i in range(0, used, batch_size)]
    identity = spec.source_identity("val", spec.sources("val", data_root=data_root, size=count))
    info = {
        "version": SCENES_VERSION, "dataset": dataset, "split": "val", "count": used,
        "identity": identity,
        "scenario_ids": [str(s.get("scenario_id", "")) for s in samples],
        "agents": [int(s["agent_mask"].sum()) for s in samples],
        "lanes": [int(s["lane_mask"].sum()) for s in samples],
    }
    return SceneSet(batches=batches, info=info)


# ---------------------------------------------------------------------------------------------
# Probe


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


def _dtype_of(module: nn.Module) -> str:
    first = next(iter(module.parameters()), None)
    return str(first.dtype).removeprefix("torch.") if first is not None else "float32"


def _device_name(device: torch.device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def probe_methods(methods: Sequence[tuple[Any, bool]], scenes: SceneSet, lengths: Sequence[int], repeats: int,
                  device: torch.device, warmup: int = 3, log: Optional[Callable[[str], None]] = None) -> list[EfficiencyRow]:
    """One row per (method, length). ``methods``: (method, trained) pairs, on the CPU.

    Parameters and FLOPs are counted on the CPU; then every method moves to ``device`` and all
    cases are timed interleaved (``time_interleaved``).
    """
    say = log or (lambda message: None)
    static: list[tuple[Any, bool, int, ParamCount, list[FlopCount], nn.Module]] = []
    for method, trained in methods:
        method.to("cpu")
        method.train_mode(False)
        for length in lengths:
            module = method.inference_module(int(length)).eval()
            truncated = [truncate_batch(b, int(length), method.protocol) for b in scenes.batches]
            params = parameter_usage(method, int(length), truncated[0])
            flops = [count_flops(lambda b=b: module(b)) for b in truncated]
            static.append((method, trained, int(length), params, flops, module))
            say(f"  {method.name} at {length}: {params.on_path / 1e6:.3f}M params, "
                f"{statistics.fmean(f.total for f in flops) / 1e9:.3f} GFLOPs")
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
    times = time_interleaved(calls, repeats, device, warmup)
    pooled: list[list[float]] = [[] for _ in static]
    for owner, values in zip(owners, times):
        pooled[owner] += values
    rows = []
    for (method, trained, length, params, flops, module), values in zip(static, pooled):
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
            flops_per_scene=[f.total / int(b["agent_hist_pos"].shape[0]) for f, b in zip(flops, scenes.batches)],
            latency_ms_median=median, latency_ms_p90=p90, latency_ms_mean=statistics.fmean(values),
            timed_runs=len(values), device=_device_name(device), dtype=_dtype_of(module),
            threads=torch.get_num_threads(), torch_version=torch.__version__,
            batch_size=int(scenes.batches[0]["agent_hist_pos"].shape[0]), trained=trained,
            flops_by_op={k: v / len(flops) for k, v in by_op.most_common(12)}))
    return rows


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
    from lengthbench.engine.records import atomic_write_text

    record = {"schema": RECORD_SCHEMA, "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
              "settings": settings, "environment": environment(device), "scenes": scenes.info,
              "rows": [asdict(row) for row in rows]}
    return atomic_write_text(path, json.dumps(record, indent=2) + "\n")


def _ratio_lines(rows: Sequence[EfficiencyRow]) -> list[str]:
    """``tapd/it`` latency and FLOPs ratios per length, when both were probed."""
    by = {(r.method, r.obs_len): r for r in rows}
    names = sorted({r.method for r in rows})
    if "it" not in names or len(names) < 2:
        return []
    lines = []
    for name in (n for n in names if n != "it"):
        for length in sorted({r.obs_len for r in rows}):
            a, b = by.get((name, length)), by.get(("it", length))
            if a and b and a.flops > 0 and b.flops > 0 and b.latency_ms_median > 0:
                lat, fl = a.latency_ms_median / b.latency_ms_median, a.flops / b.flops
                lines.append(f"{name}/it at {length}: latency {lat:.2f}x (median), FLOPs {fl:.2f}x, "
                             f"latency/FLOPs ratio {lat / fl:.2f}")
    return lines


def efficiency_from_args(args: argparse.Namespace) -> int:
    from tabulate import tabulate

    from lengthbench.core.protocol import parse_lengths
    from lengthbench.core.registry import DATASETS
    from lengthbench.engine.records import ResultStore, config_hash
    from lengthbench.engine.runner import RunSpec, build_method, load_trained_method, resolve_device

    if args.repeats < 1 or args.warmup < 0:
        raise UserError("efficiency: --repeats must be at least 1 and --warmup at least 0")
    if args.threads is not None:
        if args.threads < 1:
            raise UserError("efficiency: --threads must be at least 1")
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    protocol = DATASETS.get(args.dataset).protocol
    try:
        lengths = parse_lengths(args.lengths, protocol) if args.lengths else protocol.lengths
    except ValueError as error:
        raise UserError(str(error)) from None
    names = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not names:
        raise UserError("efficiency: --methods is empty; e.g. --methods it,tapd")
    scenes = load_scene_set(args.dataset, args.scenes, args.batch_size, args.data_root, args.cache_dir)
    store = ResultStore(args.runs_dir)
    methods, sizes = [], set()
    for name in names:
        spec = RunSpec(method=name, dataset=args.dataset, seed=args.seed, preset=args.preset, backbone=args.backbone,
                       train_lengths=args.train_lengths, windows=args.windows, set_options=list(args.set or []),
                       data_root=args.data_root, cache_dir=args.cache_dir)
        method, _, preset, config = build_method(spec)
        sizes.add(preset.backbone_size)
        record = store.get(name, args.dataset, config_hash(config), args.seed)
        trained = False
        checkpoint = record.checkpoint_path() if record is not None else None
        if method.needs_training and checkpoint is not None and record.status == "complete" and checkpoint.exists():
            method, _, _ = load_trained_method(record, store.record_path(args.dataset, name, record.config_hash,
                                                                         args.seed))
            trained = True
        methods.append((method, trained))
    size = "-".join(sorted(sizes))
    print(f"scenes {SCENES_VERSION}: {scenes.info['count']} {args.dataset}/val windows, agents {scenes.info['agents']}, "
          f"lanes {scenes.info['lanes']}; batches of {args.batch_size}")
    rows = probe_methods(methods, scenes, lengths, args.repeats, device, args.warmup, log=print)
    settings = {"dataset": args.dataset, "backbone": args.backbone, "backbone_size": size, "preset": args.preset,
                "batch_size": args.batch_size, "repeats": args.repeats, "warmup": args.warmup, "seed": args.seed,
                "lengths": list(map(int, lengths)), "methods": names, "flops_counted_on": "cpu",
                "flops_definition": "floating-point operations (a multiply-add is 2), not MACs"}
    out = store.root / args.dataset / "efficiency" / f"{args.backbone}-{size}-{device.type}-b{args.batch_size}.json"
    write_record(out, rows, scenes, settings, device)
    table = [[r.method, r.obs_len, f"{r.params / 1e6:.3f}M", f"{r.params_effective / 1e6:.3f}M",
              f"{sum(r.params_not_on_path.values()) / 1e6:.3f}M", f"{r.flops / 1e9:.3f}G",
              f"{r.latency_ms_median:.1f}", f"{r.latency_ms_p90:.1f}", "yes" if r.trained else "no"] for r in rows]
    print(tabulate(table, headers=["method", "obs_len", "params (path)", "of which used", "not on path", "FLOPs",
                                   "latency ms (median)", "p90", "trained"]))
    for line in _ratio_lines(rows):
        print(line)
    print(f"device {rows[0].device}, dtype {rows[0].dtype}, threads {torch.get_num_threads()}, torch {torch.__version__}; "
          f"{args.repeats} timed runs per scene batch after {args.warmup} warm-up")
    print(f"wrote {out}")
    return 0
