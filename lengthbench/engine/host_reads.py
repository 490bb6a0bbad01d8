"""Count host reads: the operations that make a GPU stream wait for the host.

On CUDA, reading a value back (``item()``, ``int(t)``, ``bool(t)``, ``tolist()``, a copy to the
CPU) or running an operation whose output size depends on the data (``nonzero``, boolean
indexing, ``unique``, ``masked_select``, ``repeat_interleave`` with tensor repeats and no
``output_size``) synchronises the device with the host. ``count_host_reads`` counts those
operations under a ``TorchDispatchMode`` (and ``Tensor.tolist``, which the CPU serves without
dispatching), so the count is the same on the CPU as on a GPU — what a GPU run would wait for —
except for copies to the CPU (``.cpu()``, ``.to("cpu")``), which on the CPU are no-ops and are
counted only on a GPU (``to_cpu``). Used by the tests and ``benchmarks/gpu_check.py``.
"""

from __future__ import annotations

from collections import Counter
from contextlib import contextmanager
from typing import Iterator

import torch
from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["HostReads", "count_host_reads"]

_aten = torch.ops.aten
_SYNCING = {
    _aten._local_scalar_dense.default: "item",
    _aten.nonzero.default: "nonzero",
    _aten.masked_select.default: "masked_select",
    _aten._unique2.default: "unique",
    _aten.unique_dim.default: "unique",
    _aten.unique_consecutive.default: "unique",
    _aten.repeat_interleave.Tensor: "repeat_interleave",
}


_INDEXING = {_aten.index.Tensor, _aten.index_put.default, _aten.index_put_.default,
             _aten._index_put_impl_.default}


def _has_mask_index(args) -> bool:
    indices = args[1] if len(args) > 1 else ()
    return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in indices or ())


def _device_to_cpu(args, kwargs) -> bool:
    target = kwargs.get("device")
    return args[0].device.type != "cpu" and target is not None and torch.device(target).type == "cpu"


class HostReads(TorchDispatchMode):
    """Counts device-to-host synchronisations by kind (``counts``) and in all (``total``)."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[str] = Counter()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        kind = _SYNCING.get(func)
        if kind is None and func in _INDEXING and _has_mask_index(args):
            kind = "mask_index"  # x[mask], x[mask] = v: a nonzero inside, which the mode does not see
        if kind == "repeat_interleave" and kwargs.get("output_size") is not None:
            kind = None  # the output size is given: no read
        elif func is _aten._to_copy.default and _device_to_cpu(args, kwargs):
            kind = "to_cpu"
        elif func is _aten.copy_.default and args[0].device.type == "cpu" and args[1].device.type != "cpu":
            kind = "to_cpu"
        if kind is not None:
            self.counts[kind] += 1
        return func(*args, **kwargs)


@contextmanager
def count_host_reads() -> Iterator[HostReads]:
    """``with count_host_reads() as reads: ...``; then ``reads.total`` and ``reads.counts``."""
    reads = HostReads()
    original = torch.Tensor.tolist

    def counted_tolist(self):
        reads.counts["tolist"] += 1
        with torch.utils._python_dispatch._disable_current_modes():
            return original(self)

    torch.Tensor.tolist = counted_tolist
    try:
        with reads:
            yield reads
    finally:
        torch.Tensor.tolist = original
