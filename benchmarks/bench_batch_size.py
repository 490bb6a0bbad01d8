"""What a training sample costs at each batch size: the ``bench`` preset's Ori step at batch 8–64.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_batch_size.py --benchmark-enable -s -p no:cacheprovider

The same 64 built-in ``sim-av2`` val samples are trained on as 64 / B optimiser steps of batch B
(zero_grad, forward, Ori's loss at the full length, backward, clip 5.0, AdamW) of the ``compact``
DeMo, one thread, the batch sizes interleaved per round. Each batch is collated on its own, so it is
padded to its own largest scene, as in training. A sweep's cost is samples × cost per sample, so
this says what a smaller batch at the same number of updates saves (the preset's batch is sized in
``docs/benchmark.md``; whether a smaller batch reaches the same error in as many updates is a
training question this benchmark does not answer).

Reported: milliseconds per sample at each batch size, and the per-sample cost of batch 16 relative
to batch 32 (informational; no target).
"""

from __future__ import annotations

import os

import torch
from _bench import interleaved, optimiser_step, report, sim_av2_val_samples, timed_only

from lengthbench.backbones import CONFIGS, build_demo
from lengthbench.core.method import truncated_loss
from lengthbench.core.protocol import AV2

SAMPLES = int(os.environ.get("LENGTHBENCH_BENCH_SAMPLES", "64"))
BATCHES = (8, 16, 32, 64)


def _epoch(samples: list, batch_size: int):
    """One pass over ``samples`` as optimiser steps of ``batch_size`` (a fresh model per batch size)."""
    from lengthbench.data.sample import collate

    torch.manual_seed(0)
    model = build_demo(CONFIGS["compact"], t_fut=60).train()
    batches = [collate(samples[i:i + batch_size]) for i in range(0, len(samples), batch_size)]
    current = {}
    step = optimiser_step(model, lambda: truncated_loss(model, current["batch"], AV2.t_obs, AV2))

    def run() -> list[float]:
        losses = []
        for batch in batches:
            current["batch"] = batch
            losses.append(step())
        return losses

    return run


def test_each_batch_size_covers_the_samples_once(tmp_path) -> None:
    """Correctness (default suite): every batch size takes len / B steps over the same samples and
    every step's loss is finite."""
    samples = sim_av2_val_samples(tmp_path, 8)
    for batch_size in (2, 4, 8):
        losses = _epoch(samples, batch_size)()
        assert len(losses) == len(samples) // batch_size
        assert all(torch.isfinite(torch.tensor(loss)) for loss in losses)


def test_cost_per_sample_by_batch_size(benchmark, tmp_path) -> None:
    """Timed: one pass over the samples per batch size, interleaved, 5 rounds."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    samples = sim_av2_val_samples(tmp_path, SAMPLES)
    passes = {f"batch_{b}": _epoch(samples, b) for b in BATCHES if SAMPLES % b == 0}
    benchmark.pedantic(passes["batch_32"], rounds=1, iterations=1, warmup_rounds=0)
    seconds = interleaved(passes, rounds=5, warmup=1)
    per_sample = {name: 1000 * seconds[name] / SAMPLES for name in passes}
    ratio, cpu_ratio = seconds.ratio("batch_16", "batch_32")
    listed = ", ".join(f"{name.split('_')[1]}: {ms:.2f}" for name, ms in per_sample.items())
    report(benchmark, f"Ori training, compact DeMo, 1 thread, ms per sample by batch size ({listed}); "
                      "per-sample cost of batch 16 / batch 32", ratio, "report", True, cpu_ratio,
           seconds.ratio_spread("batch_16", "batch_32"),
           **{f"{name}_ms_per_sample": round(ms, 3) for name, ms in per_sample.items()})
