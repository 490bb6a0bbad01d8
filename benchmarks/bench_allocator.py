"""What keeping freed memory in the process (``engine.allocator.retain_freed_memory``) buys a CPU step.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_allocator.py --benchmark-enable -s -p no:cacheprovider

The malloc settings are process-wide and are read once, so the two sides cannot share a process:
each round starts one child process with glibc's defaults and one with ``retain_freed_memory``
(interleaved, alternating which goes first), and each child times ``STEPS`` optimiser steps of the
``bench`` preset's Ori (compact DeMo, batch 32 of built-in ``sim-av2`` val scenes, 1 thread;
zero_grad, forward, Ori's loss at the full length, backward, clip 5.0, AdamW) after 3 warm-up steps.
Each child reports its median step (wall and CPU time), its page faults per step and its peak
resident memory. ``LENGTHBENCH_BENCH_METHOD=tapd`` times TaPD's stage-1 step instead (the OAF on
the 5 lengths stacked, + PKD; ``TaPD.stage1_loss``), same preset and batch;
``LENGTHBENCH_BENCH_MODEL=small LENGTHBENCH_BENCH_BATCH=16`` Ori at the ``quick`` preset's size.

Target: none to meet (informational); the line says the measured speed-up and its per-round spread.
The correctness test (default suite) checks that the settings change nothing but where memory
comes from: the losses of 3 steps are bit for bit equal with and without them.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
from _bench import report, timed_only

from lengthbench.engine.allocator import OPT_OUT

BATCH = int(os.environ.get("LENGTHBENCH_BENCH_BATCH", "32"))
_RESULT = "bench_allocator result: "  # the child's one result line on stdout
METHOD = os.environ.get("LENGTHBENCH_BENCH_METHOD", "ori")
MODEL = os.environ.get("LENGTHBENCH_BENCH_MODEL", "compact")  # Ori's DeMo size (``small``: the quick preset's)
STEPS = 20
ROUNDS = 6


def _child(tuned: bool, cache: Path, batch: int, steps: int, warmup: int) -> dict:
    """Run one side in a fresh process; its JSON report."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES"):
        env.pop(name, None)  # glibc's defaults on the default side, nothing of the user's on either
    env[OPT_OUT] = "1" if tuned else "0"
    args = [sys.executable, __file__, "--child", "tuned" if tuned else "default", str(cache), str(batch),
            str(steps), str(warmup)]
    done = subprocess.run(args, env=env, capture_output=True, text=True, check=False)
    results = [line[len(_RESULT):] for line in done.stdout.splitlines() if line.startswith(_RESULT)]
    if done.returncode != 0 or len(results) != 1:
        raise RuntimeError(f"benchmark child failed (exit {done.returncode}, {' '.join(args)}):\n{done.stderr[-3000:]}")
    return json.loads(results[0])


def _run_child(tuned: bool, cache: str, batch: int, steps: int, warmup: int) -> None:
    """The child's side: time ``steps`` steps and print one JSON line."""
    import resource
    import time

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from lengthbench.engine.allocator import retain_freed_memory, retained

    retain_freed_memory()  # before torch allocates anything; the default side has the opt-out set
    import torch
    from _bench import optimiser_step, sim_av2_val_batch

    from lengthbench.backbones import CONFIGS, build_demo
    from lengthbench.core.method import truncated_loss
    from lengthbench.core.protocol import AV2

    torch.set_num_threads(1)
    data = sim_av2_val_batch(Path(cache), batch)
    torch.manual_seed(0)
    if METHOD == "tapd":
        step = _tapd_stage1_step(data)
    else:
        model = build_demo(CONFIGS[MODEL], t_fut=60).train()
        step = optimiser_step(model, lambda: truncated_loss(model, data, AV2.t_obs, AV2))
    losses = [step() for _ in range(warmup)]
    wall, cpu = [], []
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        start, start_cpu = time.perf_counter(), time.process_time()
        losses.append(step())
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(_RESULT + json.dumps({"applied": retained(), "tuned_side": tuned, "losses": [float(x).hex() for x in losses],
                      "wall": statistics.median(wall) if wall else None,
                      "cpu": statistics.median(cpu) if cpu else None,
                      "faults_per_step": (usage.ru_minflt - faults) / max(steps, 1),
                      "max_rss_mb": usage.ru_maxrss / 1024}))


def _tapd_stage1_step(data: dict):
    """TaPD's stage-1 optimiser step at the ``bench`` preset (as ``bench_train_step.py`` builds it)."""
    from _bench import optimiser_step

    from lengthbench.core.config import RunConfig
    from lengthbench.core.presets import get_preset
    from lengthbench.engine.runner import build_method
    from tapd.schedule import alpha_schedule

    tapd = build_method(RunConfig.parse(method="tapd", dataset="sim-av2", preset="bench"))[0]
    tapd._alpha = alpha_schedule(tapd.options["alpha_schedule"], get_preset("bench").epochs)  # set by fit()
    tapd.train_mode(True)
    return optimiser_step(tapd.oaf, lambda: tapd.stage1_loss(data, epoch=1, step=0))


def _prepare(cache: Path, batch: int) -> None:
    """Build the val cache once, in this process, so the children only read it."""
    from _bench import sim_av2_val_batch

    sim_av2_val_batch(cache, batch)


def test_the_settings_leave_every_loss_bit_for_bit_alone(tmp_path) -> None:
    """Correctness (default suite): 3 steps from the same weights and batch give the same losses,
    to the last bit, with glibc's defaults and with the retained-memory settings."""
    if not sys.platform.startswith("linux"):
        pytest.skip("the settings are glibc's (Linux)")
    _prepare(tmp_path, 4)
    default = _child(False, tmp_path, 4, steps=0, warmup=3)
    tuned = _child(True, tmp_path, 4, steps=0, warmup=3)
    if not tuned["applied"]:
        pytest.skip("mallopt not available here (not glibc)")
    assert default["applied"] is False
    assert len(tuned["losses"]) == 3
    assert tuned["losses"] == default["losses"]


def test_retained_memory_step_speed(benchmark, tmp_path) -> None:
    """Timed: interleaved child processes, glibc's defaults vs the retained-memory settings."""
    timed_only(benchmark)
    _prepare(tmp_path, BATCH)
    rounds: list[tuple[dict, dict]] = []
    for r in range(ROUNDS):
        order = (False, True) if r % 2 == 0 else (True, False)
        got = {tuned: _child(tuned, tmp_path, BATCH, STEPS, warmup=3) for tuned in order}
        rounds.append((got[False], got[True]))
    assert all(t["applied"] for _, t in rounds), "mallopt not applied in the tuned child"
    assert not any(d["applied"] for d, _ in rounds), "the default child ran with the settings"
    per_round = [d["wall"] / t["wall"] for d, t in rounds]
    wall = statistics.median(d["wall"] for d, _ in rounds) / statistics.median(t["wall"] for _, t in rounds)
    cpu = statistics.median(d["cpu"] for d, _ in rounds) / statistics.median(t["cpu"] for _, t in rounds)
    extra = {
        "step_default_s": round(statistics.median(d["wall"] for d, _ in rounds), 4),
        "step_retained_s": round(statistics.median(t["wall"] for _, t in rounds), 4),
        "faults_per_step_default": round(statistics.median(d["faults_per_step"] for d, _ in rounds)),
        "faults_per_step_retained": round(statistics.median(t["faults_per_step"] for _, t in rounds)),
        "max_rss_mb_default": round(max(d["max_rss_mb"] for d, _ in rounds)),
        "max_rss_mb_retained": round(max(t["max_rss_mb"] for _, t in rounds)),
    }
    print("\n" + ", ".join(f"{k} {v}" for k, v in extra.items()))
    what = "TaPD stage-1" if METHOD == "tapd" else f"Ori ({MODEL} DeMo)"
    report(benchmark, f"bench {what} step, batch {BATCH}: glibc defaults / retained freed memory", wall,
           "informational", True, cpu_ratio=cpu, spread=(min(per_round), max(per_round)), **extra)


if __name__ == "__main__":
    if len(sys.argv) != 7 or sys.argv[1] != "--child" or sys.argv[2] not in ("tuned", "default"):
        sys.exit("usage: bench_allocator.py --child tuned|default CACHE BATCH STEPS WARMUP "
                 "(run the benchmark with pytest: see the docstring)")
    _run_child(sys.argv[2] == "tuned", sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]))
