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
is already set (the user's choice wins), or with ``LENGTHBENCH_MALLOC_TUNING=0``. Called by
``run_method`` (so every sweep worker, Slurm job and torchrun rank) and by the command line
before any subcommand; the first call in a process decides.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["retain_freed_memory", "MMAP_THRESHOLD", "TRIM_THRESHOLD", "OPT_OUT"]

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
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        if not hasattr(libc, "gnu_get_libc_version"):  # only glibc has it; musl's mallopt is a stub
            return None
        mallopt = libc.mallopt
    except (OSError, AttributeError):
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
    if os.environ.get(OPT_OUT, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if any(name in os.environ for name in _USER_SETTINGS):
        return False
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    # mallopt returns 1 on success, 0 on error; the trim threshold first, since setting the mmap
    # threshold is what switches glibc's dynamic adjustment off.
    _applied = bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)) and bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    return _applied
