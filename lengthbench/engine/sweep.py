"""Run many configs: one after another, or several at once on one machine (``compare --jobs N``).

With ``jobs > 1`` each run goes to its own process (spawned, so no torch state is shared) with
``cpu_count // jobs`` torch threads; the runs are independent (their own run folders and locks, the
same record reuse by config hash as ``run_method``). The feature caches every run needs are
prepared first, in this process, so that no two workers build the same cache. Records come back
in the order of the configs. A run that fails stops the sweep with its error: with several jobs
its error is logged the moment it happens (not when the runs queued before it are done), no queued
run starts after it, and the runs in flight finish (their work is not thrown away) before the error
is raised. The runs that finished keep their records, and rerunning the sweep reuses them. Workers report progress as
lines tagged with their run (``[2/6 ori s1] [train main] …``), never as bars: several bars on one
terminal would overwrite each other.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from typing import Any, Callable, Optional, Sequence

import torch

from lengthbench.core.config import RunConfig
from lengthbench.core.errors import UserError
from lengthbench.core.progress import configure, say
from lengthbench.engine.records import ResultStore, RunRecord

__all__ = ["run_many", "prepare_data", "threads_per_job", "run_in_pool"]

Log = Callable[[str], None]


def threads_per_job(jobs: int, cpus: Optional[int] = None) -> int:
    """Torch threads for each of ``jobs`` concurrent runs: the machine's cores split evenly (≥ 1)."""
    return max(1, (cpus or os.cpu_count() or 1) // jobs)


def prepare_data(configs: Sequence[RunConfig], log: Log) -> None:
    """Build (or verify) every feature cache the configs read, once each, before runs start."""
    from lengthbench.core.registry import METHODS
    from lengthbench.data.cache import load_split
    from lengthbench.engine.runner import run_splits

    seen = set()
    for config in configs:
        trained = METHODS.get(config.method).needs_training
        for split, (windows, size) in run_splits(config, config.resolved_preset(), trained).items():
            key = (config.dataset, config.data_root, config.cache_dir, split, windows, size)
            if key not in seen:
                seen.add(key)
                load_split(config.dataset, split, data_root=config.data_root, cache_dir=config.cache_dir,
                           windows=windows, size=size, workers=config.workers or 1, log=log)


def _run_one(config: RunConfig, threads: int, number: int, total: int) -> str:
    """A worker: one run with ``threads`` torch threads; returns its record's path."""
    from lengthbench.engine.runner import run_method

    torch.set_num_threads(threads)
    tag = f"[{number}/{total} {config.method} s{config.seed}]"
    configure(mode="off" if os.environ.get("LENGTHBENCH_PROGRESS") == "off" else "lines", prefix=f"{tag} ")
    record = run_method(config, log=say)
    return str(record.location)


def run_in_pool(pool: Executor, calls: Sequence[tuple[str, Callable[..., Any], tuple]], jobs: int,
                log: Log) -> list[Any]:
    """``fn(*args)`` of each ``(tag, fn, args)`` in ``pool``, at most ``jobs`` at a time; the results
    in the calls' order. Submitted only as a slot frees (a pool queues eagerly: a future it has handed
    to a worker's queue can no longer be cancelled), so at the first failure no further call starts:
    the failure is logged with its tag at once, those running finish, then its error is raised."""
    results: list[Any] = [None] * len(calls)
    running: dict[Future, int] = {}
    next_call, failure = 0, None
    while running or (failure is None and next_call < len(calls)):
        while failure is None and next_call < len(calls) and len(running) < jobs:
            _, fn, args = calls[next_call]
            running[pool.submit(fn, *args)] = next_call
            next_call += 1
        done, _ = wait(running, return_when=FIRST_COMPLETED)
        for future in done:
            index = running.pop(future)
            error = future.exception()
            if error is None:
                results[index] = future.result()
            elif failure is None:
                failure = error
                log(f"{calls[index][0]} failed: {error}; {len(calls) - next_call} queued run(s) will not start, "
                    f"waiting for the {len(running)} running")
            else:
                log(f"{calls[index][0]} failed too: {error}")
    if failure is not None:
        raise failure
    return results


def run_many(configs: Sequence[RunConfig], log: Log = say, jobs: int = 1) -> list[RunRecord]:
    """``run_method`` for each config (records reused by config hash); the records in config order."""
    from lengthbench.engine.runner import run_method

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise UserError(f"--jobs {jobs!r}: give a whole number >= 1")
    total = len(configs)
    if jobs == 1 or total <= 1:
        records = []
        for number, config in enumerate(configs, 1):
            log(f"[{number}/{total}] {config.method} on {config.dataset}, seed {config.seed}")
            records.append(run_method(config, log=log))
        return records
    prepare_data(configs, log)
    threads = threads_per_job(min(jobs, total))
    log(f"{total} runs, {min(jobs, total)} at a time, {threads} torch thread(s) each")
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, total), mp_context=context) as pool:
        calls = [(f"[{number}/{total} {config.method} s{config.seed}]", _run_one, (config, threads, number, total))
                 for number, config in enumerate(configs, 1)]
        paths = run_in_pool(pool, calls, min(jobs, total), log)
    store = ResultStore()
    return [store.load(path) for path in paths]
