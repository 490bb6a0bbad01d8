"""FLOPs of one forward pass (floating-point operations; a multiply-add counts 2, these are not MACs).

``torch.utils.flop_counter.FlopCounterMode`` counts matrix products, convolutions and attention
(CPU's fused attention kernel is given torch's own SDPA formula; PyTorch's fused
``nn.MultiheadAttention`` fast path is switched off while counting, so attention arrives as its
parts). Beneath it, ``_ElementwiseCounter`` prices element-wise arithmetic (one FLOP per output
element, ``_ELEMENTWISE_COST`` for the few that cost more) and reductions (one per input element).
Data movement (views, copies, indexing, ``cat`` …) costs nothing. Any other op is *uncounted*; it
is priced at one FLOP per element it reads or writes (a lower bound), and when that exceeds
``UNCOUNTED_LIMIT`` of the total, or an uncounted op looks like a hidden matrix product
(``_HIDDEN_MATMUL``), ``count_flops`` raises instead of reporting a number that misses real work.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Final

import torch
from torch import Tensor
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from lengthbench.core.errors import UserError

__all__ = ["UNCOUNTED_LIMIT", "FlopCount", "count_flops"]

UNCOUNTED_LIMIT: Final = 0.01  # largest share of (lower-bound) FLOPs allowed in ops without a rule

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
    "index_put", "index_copy", "index_add", "scatter_add", "unsqueeze", "squeeze", "flip", "repeat", "split",
    "split_with_sizes",
    "unbind", "narrow", "zeros", "zeros_like", "empty", "empty_like", "empty_strided", "full", "full_like", "fill",
    "arange", "new_zeros", "new_ones", "new_empty", "new_empty_strided", "new_full", "detach", "alias", "lift_fresh",
    "lift_fresh_copy", "as_strided", "constant_pad_nd", "embedding", "scalar_tensor", "ones", "ones_like",
    "masked_select", "nonzero", "_unique2", "unique_dim", "sort", "argsort", "topk", "any", "all", "unfold", "roll",
    "tril", "triu",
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
        raise UserError(f"FLOP count incomplete: {why}: {worst}; give them a rule in "
                        "lengthbench.reporting.efficiency.flops (_ELEMENTWISE, _REDUCTIONS, _MOVEMENT or "
                        "FlopCounterMode's custom_mapping)")
    return FlopCount(total=total, matmul=matmul, elementwise=elementwise.flops, uncounted_share=share,
                     uncounted_ops=dict(elementwise.uncounted.most_common(10)), by_op=dict(by_op.most_common()))
