"""Keep freed memory in the process instead of handing it back to the OS after every tensor.

A training step allocates and frees the same large buffers again and again (the lane encoder's
``[lane points, channels]`` activations are ~5 MB at the ``bench`` preset). glibc's malloc serves a
block above its mmap threshold (128 KiB at start, raised dynamically up to the size of the largest
freed mmapped block) with a fresh ``mmap`` and returns it with ``munmap`` on free, and trims the heap
top once more than twice that threshold is free. Each new block is then faulted in page by page and
zeroed by the kernel: measured on the ``bench`` Ori step (compact DeMo, batch 32, 1 thread),
≈ 14,000 page faults per step with glibc's defaults against ≈ 50 with the settings below, and the
step 1.23× faster on an idle 2-core machine (per round 1.18–1.64; ≈ 1.5× beside two training jobs);
TaPD's stage-1 step (5 lengths stacked) ≈ 14,400 → 150 faults, only 1.07× (rounds 0.97–1.23);
peak resident memory unchanged (``benchmarks/bench_allocator.py``, which also checks that the
losses are bit for bit the same: only where memory comes from changes, and torch aligns every
tensor to 64 bytes either way).

``retain_freed_memory`` sets, through ``mallopt``, the two thresholds that glibc also reads from
``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_``: blocks up to 32 MiB (the most glibc's own
dynamic threshold would reach on 64-bit; larger blocks, as a paper-size model has, still come from
mmap: not measured whether a higher threshold helps there) come from the heap, and up to 1 GiB of
free heap top is kept. The cost is that the process's resident memory stays near its peak instead
of shrinking between steps. It does nothing off glibc (macOS, musl, Windows), where either variable
or a ``glibc.malloc.`` tunable in ``GLIBC_TUNABLES`` is already set (the user's choice wins), or
with ``LENGTHBENCH_MALLOC_TUNING=0``. Run records note the outcome (``notes["malloc_retained"]``). Called by
``run_method`` (so every sweep worker, Slurm job and torchrun rank) and by the command line
before any subcommand; the first call in a process decides.
"""

from __future__ import annotations

import ctypes
import os
import sys

from lengthbench.core.options import FALSE_WORDS

__all__ = ["retain_freed_memory", "retained", "MMAP_THRESHOLD", "TRIM_THRESHOLD", "OPT_OUT"]

# mallopt parameter numbers, from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 * 1024 * 1024  # the most glibc's own dynamic threshold reaches on 64-bit
TRIM_THRESHOLD = 1024 * 1024 * 1024
OPT_OUT = "LENGTHBENCH_MALLOC_TUNING"
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")

_applied: bool | None = None  # None: not tried yet in this process


def _glibc_mallopt():
    """glibc's ``mallopt``, or None where the C library is not glibc."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):  # glibc only (musl's mallopt is a stub)
            return None
        mallopt = ctypes.CDLL(None).mallopt  # the C library this process already runs on
    except (OSError, ValueError, AttributeError):
        return None
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return mallopt


def retain_freed_memory() -> bool:
    """Apply the settings above once per process; True if this process runs with them.

    Idempotent (the first call decides). Safe to call in spawned workers and in every rank.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get(OPT_OUT, "1").strip().lower() in FALSE_WORDS:
        return False
    if any(name in os.environ for name in _USER_SETTINGS) or "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    # mallopt returns 1 on success, 0 on refusal, and setting either threshold switches glibc's
    # dynamic adjustment off: the mmap threshold first, so that a refused one (a glibc with a lower
    # limit) leaves the process with glibc's defaults rather than half tuned.
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied


def retained() -> bool:
    """Whether this process runs with the settings (False before ``retain_freed_memory`` is called)."""
    return bool(_applied)
