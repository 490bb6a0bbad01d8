"""Metrics: ``forecast_metrics`` (batched torch) vs the av2 package's per-sample functions.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/bench_metrics.py --benchmark-enable -s -p no:cacheprovider

Both sides compute minADE/minFDE/MR for K = 1 and 6 and brier-minFDE_6 on the same 10,000
samples (6 modes, 60 steps). The av2 side is what one would write with the official functions:
per sample, sort the modes by probability, take the top K, ``compute_ade``, ``compute_fde``,
``compute_is_missed_prediction``, ``compute_brier_fde``, pick the best endpoint. Target: ≥ 50×
faster, same values (checked on 300 samples in the default suite).
"""

from __future__ import annotations

import numpy as np
import torch
from _bench import interleaved, report, timed_only
from av2.datasets.motion_forecasting.eval import metrics as av2_metrics

from lengthbench.core.metrics import forecast_metrics

SAMPLES = 10_000
MODES, STEPS = 6, 60
KS = (1, 6)
TARGET = 50.0


def make_data(samples: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float32 ``traj [S, K, T, 2]``, ``prob [S, K]``, ``gt [S, T, 2]``: noisy modes around a random walk."""
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal(size=(samples, STEPS, 2)), axis=1)
    noise = rng.normal(scale=rng.uniform(0.1, 3.0, size=(samples, MODES, 1, 1)), size=(samples, MODES, STEPS, 2))
    traj = gt[:, None] + 0.3 * noise.cumsum(axis=2)
    logits = rng.normal(size=(samples, MODES))
    prob = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    return traj.astype(np.float32), prob.astype(np.float32), gt.astype(np.float32)


def av2_per_sample(traj: np.ndarray, prob: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """The official per-sample functions, one sample at a time (best of the top K by endpoint error)."""
    keys = [f"{m}_{k}" for k in KS for m in ("minADE", "minFDE", "MR")] + [f"brier_minFDE_{max(KS)}"]
    out: dict[str, list[float]] = {key: [] for key in keys}
    for b in range(traj.shape[0]):
        order = np.argsort(-prob[b], kind="stable")
        for k in KS:
            top = order[:k]
            forecasts = traj[b, top].astype(np.float64)
            target = gt[b].astype(np.float64)
            ade = av2_metrics.compute_ade(forecasts, target)
            fde = av2_metrics.compute_fde(forecasts, target)
            missed = av2_metrics.compute_is_missed_prediction(forecasts, target, miss_threshold_m=2.0)
            best = int(np.argmin(fde))
            out[f"minADE_{k}"].append(ade[best])
            out[f"minFDE_{k}"].append(fde[best])
            out[f"MR_{k}"].append(float(missed[best]))
            if k == max(KS):
                p = prob[b, top].astype(np.float64)
                brier = av2_metrics.compute_brier_fde(forecasts, target, p / p.sum(), normalize=False)
                out[f"brier_minFDE_{k}"].append(brier[best])
    return {key: np.asarray(values) for key, values in out.items()}


def ours(traj: np.ndarray, prob: np.ndarray, gt: np.ndarray) -> dict[str, torch.Tensor]:
    return forecast_metrics(torch.from_numpy(traj), torch.from_numpy(prob), torch.from_numpy(gt), ks=KS)


def test_metrics_equal_av2_per_sample() -> None:
    """Correctness (default suite): the same values as the official functions."""
    traj, prob, gt = make_data(300, seed=1)
    reference = av2_per_sample(traj, prob, gt)
    result = ours(traj, prob, gt)
    for key, value in reference.items():
        np.testing.assert_allclose(result[key].numpy(), value, rtol=1e-5, atol=1e-4, err_msg=key)


def test_metrics_speed_vs_av2(benchmark) -> None:
    """Timed: 10,000 samples, ours vs the av2 loop, side by side."""
    timed_only(benchmark)
    torch.set_num_threads(1)
    traj, prob, gt = make_data(SAMPLES)
    benchmark.pedantic(ours, args=(traj, prob, gt), rounds=5, iterations=1, warmup_rounds=1)
    seconds = interleaved({"ours": lambda: ours(traj, prob, gt), "av2": lambda: av2_per_sample(traj, prob, gt)},
                          rounds=3)
    ratio, cpu_ratio = seconds.ratio("av2", "ours")
    report(benchmark, f"metrics on {SAMPLES:,} samples: forecast_metrics {1e3 * seconds['ours']:.1f} ms, "
                      f"av2 per-sample functions {1e3 * seconds['av2']:.0f} ms (av2/ours)",
           ratio, f">= {TARGET:.0f}x", ratio >= TARGET, cpu_ratio,
           ours_ms=round(1e3 * seconds["ours"], 2), av2_ms=round(1e3 * seconds["av2"], 1))
