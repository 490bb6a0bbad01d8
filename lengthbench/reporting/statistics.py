"""Paired per-sample statistics: is the best method's lead over the second best real?

Records hold means only. Per-sample values live in an optional file beside a record,
``<run dir>/per_sample.npz`` (preferred) or ``<run dir>/per_sample.pt``:

==========================  =============  ===============================================
key                         value          meaning
==========================  =============  ===============================================
``scenario_id``             str  [N]       the validation samples, in evaluation order
``<obs_len>/<metric>``      float [N]      e.g. ``"10/minFDE_6"``: that metric per sample at
                                           that length (NaN marks a sample not scored)
``backfill/<obs_len>/<m>``  float [N]      the same for backfill metrics (optional)
==========================  =============  ===============================================

``.npz``: written with ``numpy.savez(path, **arrays)`` (keys may contain ``/``). ``.pt``: a
``torch.save`` of a dict with the same keys (tensors or arrays; ``scenario_id`` a list of str).
The evaluator (``runner.save_per_sample``) writes the scored samples only (focal future fully
observed); a file may instead list every sample with NaN for unscored ones. Either way the nanmean
of ``"<L>/<m>"`` equals the record's ``metrics[L][m]``.

Seeds are pooled by **averaging per sample** (scenario): a method's value for a sample is its
mean over seeds, so the unit of the test stays the scenario and the number of pairs is the
number of scenarios, not inflated by seeds. Two methods are paired by ``scenario_id`` (their
common scenarios, in the first method's order); samples that are NaN in either are dropped.

The test is the Wilcoxon signed-rank test on the paired differences (two-sided). When it is
undefined (every difference zero, or fewer than 2 non-zero pairs) the paired t-test is the
fallback; when that is undefined too (zero variance) p = 1 if the mean difference is 0. The
confidence interval is a percentile bootstrap of the mean difference (``best − second``; a lead
is a negative difference, lower being better), with a fixed generator seed so tables are
reproducible.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Mapping, Optional, Sequence

import numpy as np
from scipy import stats

from lengthbench.core.errors import DataError

__all__ = [
    "PER_SAMPLE_NAMES",
    "PerSample",
    "PairedResult",
    "load_per_sample",
    "per_sample_key",
    "pool_seeds",
    "paired_comparison",
    "bootstrap_mean_ci",
    "compare_runs",
]

PER_SAMPLE_NAMES: Final = ("per_sample.npz", "per_sample.pt")
DEFAULT_ALPHA: Final = 0.05
DEFAULT_RESAMPLES: Final = 2000


def per_sample_key(obs_len: int, metric: str, backfill: bool = False) -> str:
    """The per-sample file key of a metric at a length (``"10/minFDE_6"``)."""
    return f"{'backfill/' if backfill else ''}{int(obs_len)}/{metric}"


@dataclass(frozen=True)
class PerSample:
    """Per-sample values of one run.

    Attributes:
        scenario_ids: ``[N]`` sample identities in evaluation order.
        values: ``{key: [N] float64}``, keys as ``per_sample_key``.
        path: where they were read from.
    """

    scenario_ids: np.ndarray
    values: Mapping[str, np.ndarray]
    path: str = ""

    def get(self, key: str) -> Optional[np.ndarray]:
        return self.values.get(key)


def _as_array(value, path: Path, key: str) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 1:
        raise DataError(path, f"key {key!r} has shape {array.shape}, expected one value per sample [N]")
    return array


def _read_mapping(path: Path) -> Mapping[str, object]:
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as archive:
                return {key: archive[key] for key in archive.files}
        except (OSError, ValueError) as error:
            raise DataError(path, f"not a readable .npz file ({error}); delete it and re-evaluate") from None
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as error:
        raise DataError(path, f"not a readable .pt file ({str(error).splitlines()[0]}); delete it and re-evaluate") from None
    if not isinstance(data, dict):
        raise DataError(path, "holds no dict of per-sample arrays")
    return data


def load_per_sample(run_dir: str | Path) -> Optional[PerSample]:
    """The per-sample values beside a record, or None when the run has no per-sample file.

    Raises:
        DataError: the file exists but is malformed (no ``scenario_id``, lengths differ, …).
    """
    run_dir = Path(run_dir)
    path = next((run_dir / name for name in PER_SAMPLE_NAMES if (run_dir / name).exists()), None)
    if path is None:
        return None
    data = _read_mapping(path)
    if "scenario_id" not in data:
        raise DataError(path, "has no 'scenario_id' array; the evaluator must write the sample order")
    ids = np.asarray([str(x) for x in list(data["scenario_id"])])
    values = {}
    for key, value in data.items():
        if key == "scenario_id":
            continue
        array = _as_array(value, path, key)
        if array.shape[0] != ids.shape[0]:
            raise DataError(path, f"key {key!r} has {array.shape[0]} values for {ids.shape[0]} scenario ids")
        values[key] = array
    return PerSample(scenario_ids=ids, values=values, path=str(path))


def _align(ids: Sequence[np.ndarray], arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Restrict arrays to the scenarios common to all, in the first one's order."""
    if all(len(i) == len(ids[0]) and np.array_equal(i, ids[0]) for i in ids):
        return ids[0], list(arrays)
    if any(len(np.unique(i)) != len(i) for i in ids):
        raise ValueError("scenario ids repeat and their orders differ; cannot pair samples")
    common = set(ids[0]).intersection(*map(set, ids[1:]))
    order = np.asarray([s for s in ids[0] if s in common])
    aligned = []
    for sample_ids, array in zip(ids, arrays):
        position = {s: n for n, s in enumerate(sample_ids)}
        aligned.append(array[[position[s] for s in order]])
    return order, aligned


def pool_seeds(runs: Sequence[PerSample], key: str) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """``(scenario_ids [N], per-sample mean over seeds [N])`` for ``key``, or None if a seed lacks it."""
    present = [run for run in runs if run.get(key) is not None]
    if not present or len(present) != len(runs):
        return None
    ids, arrays = _align([run.scenario_ids for run in present], [run.values[key] for run in present])
    stacked = np.vstack(arrays)  # [S, N]
    with warnings.catch_warnings():  # a scenario scored in no seed stays NaN without a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        pooled = np.nanmean(stacked, axis=0)
    return ids, pooled


def bootstrap_mean_ci(diff: np.ndarray, level: float = 0.95, resamples: int = DEFAULT_RESAMPLES,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``mean(diff)``; ``diff`` is ``[N]`` with N ≥ 1."""
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    for start in range(0, resamples, 500):  # chunks keep memory at 500 × N
        stop = min(start + 500, resamples)
        draws = rng.integers(0, diff.shape[0], size=(stop - start, diff.shape[0]))
        means[start:stop] = diff[draws].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class PairedResult:
    """Best versus second best on the same samples.

    Attributes:
        n: number of paired samples.
        mean_diff: mean of ``best − second`` (negative: the best is lower, i.e. better).
        ci_low, ci_high: bootstrap confidence interval of ``mean_diff``.
        p_value: two-sided p of the paired test.
        test: ``"wilcoxon"`` or ``"ttest"`` (the fallback actually used).
        significant: ``p_value < alpha``.
    """

    n: int
    mean_diff: float
    ci_low: float
    ci_high: float
    p_value: float
    test: str
    significant: bool


def _paired_p(diff: np.ndarray) -> tuple[float, str]:
    if np.count_nonzero(diff) >= 2:
        try:
            return float(stats.wilcoxon(diff, zero_method="wilcox", alternative="two-sided").pvalue), "wilcoxon"
        except ValueError:
            pass  # undefined for these differences: fall back to the t-test below
    if diff.shape[0] >= 2 and np.std(diff) > 0:
        return float(stats.ttest_1samp(diff, 0.0).pvalue), "ttest"
    return (1.0 if float(np.mean(diff)) == 0.0 else 0.0), "ttest"


def paired_comparison(best: np.ndarray, second: np.ndarray, alpha: float = DEFAULT_ALPHA,
                      level: float = 0.95, resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> Optional[PairedResult]:
    """Paired test of ``best`` against ``second`` (both ``[N]`` over the same samples, NaN dropped).

    Returns None when fewer than 2 samples are scored in both.
    """
    best = np.asarray(best, dtype=np.float64)
    second = np.asarray(second, dtype=np.float64)
    if best.shape != second.shape:
        raise ValueError(f"paired_comparison: shapes differ, {best.shape} vs {second.shape}")
    keep = ~(np.isnan(best) | np.isnan(second))
    diff = best[keep] - second[keep]
    if diff.shape[0] < 2:
        return None
    p_value, test = _paired_p(diff)
    low, high = bootstrap_mean_ci(diff, level=level, resamples=resamples, seed=seed)
    return PairedResult(n=int(diff.shape[0]), mean_diff=float(diff.mean()), ci_low=low, ci_high=high,
                        p_value=p_value, test=test, significant=p_value < alpha)


def compare_runs(best: Sequence[PerSample], second: Sequence[PerSample], key: str,
                 alpha: float = DEFAULT_ALPHA) -> Optional[PairedResult]:
    """Pool each method's seeds for ``key``, pair by scenario, test; None when data is missing."""
    pooled_best = pool_seeds(best, key)
    pooled_second = pool_seeds(second, key)
    if pooled_best is None or pooled_second is None:
        return None
    try:
        _, (a, b) = _align([pooled_best[0], pooled_second[0]], [pooled_best[1], pooled_second[1]])
    except ValueError:
        return None
    return paired_comparison(a, b, alpha=alpha)
