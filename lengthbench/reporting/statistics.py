"""Is the best method's lead over the second best real? Tests of the mean difference that a table ranks by.

Per-sample files
----------------
Records hold means only. Per-sample values live in an optional file beside a record,
``<run dir>/per_sample.npz`` (preferred) or ``<run dir>/per_sample.pt``:

==========================  =============  ===============================================
key                         value          meaning
==========================  =============  ===============================================
``scenario_id``             str  [N]       the scored validation samples (unique ids)
``<obs_len>/<metric>``      float [N]      e.g. ``"10/minFDE_6"``: that metric per sample at
                                           that length
``backfill/<obs_len>/<m>``  float [N]      the same for backfill metrics (optional)
==========================  =============  ===============================================

The ids are the cache's ``CachedSplit.sample_ids``: a scene's scenario id, or
``"<id>#<source index>"`` where its split holds that id more than once (procedural AV1 names are
random 31-bit integers and repeat by chance: sim-av1's 5,000 val scenes hold one such pair).

``.npz``: written with ``numpy.savez(path, **arrays)`` (keys may contain ``/``). ``.pt``: a
``torch.save`` of a dict with the same keys (tensors or arrays; ``scenario_id`` a list of str),
read with ``weights_only=True``. The evaluator (``runner.save_per_sample``) writes the scored
samples only (focal future fully observed), so the mean of ``"<L>/<m>"`` is the record's
``metrics[L][m]`` and its length the record's ``count``; the tables check both before testing
(a file written by one process of a multi-process run, or a stale one, is not used).

Every value must be finite: a file with a NaN or an infinity, a repeated scenario id, a key of
the wrong shape or type, or one that cannot be read is a ``DataError`` naming the file — never
silently dropped (a dropped sample would change the mean that is tested against the one shown).

Which scenarios are paired
--------------------------
The runs behind a comparison (every seed of both methods) are aligned by ``scenario_id``: the
**sorted intersection** of their id sets. When the sets differ (``LeadTest.scenarios_differ``)
the test uses the common scenarios only and the table says so in a footnote.

The test
--------
The ranking is by the mean over seeds of each seed's mean over scenarios; so the test is about
the **mean** difference ``best − second`` (negative: the best is lower, i.e. better, for every
metric lengthbench reports), two-sided, and its confidence interval is of that same difference.

- **≥ 2 seeds of each method: seeds are the unit.** Welch's t-test on the per-seed means
  (``scipy.stats.ttest_ind(equal_var=False)``), each seed's mean taken over the common
  scenarios; the interval is the Welch interval (t quantile at the Welch–Satterthwaite degrees
  of freedom). Why Welch rather than a bootstrap over seeds and scenarios together: a seed's
  mean is an average over thousands of scenarios, so it is close to normal (central limit
  theorem) and Welch's test is then nearly exact even with 2–3 seeds, and it allows the two
  methods different seed-to-seed spreads. A bootstrap over 2–3 seeds has only a handful of
  distinct resamples and its percentile interval is too narrow (it divides the seed variance by
  n instead of n − 1 and ignores the t tail), which is exactly the over-confidence this module
  must avoid. The scenarios are the same for every run, so their shared difficulty cancels in the
  difference; what the test sees is the seed-to-seed variation of training (plus each seed's own
  per-sample noise, already inside its mean). Simulated (two methods equal in expectation, 3
  seeds, seed std 0.02, per-sample noise 0.5, 2,000 scenarios): a lead is called significant in
  about 3.5 % of tables, below the nominal 5 % since Welch is conservative with 3 seeds (the old
  per-scenario test on seed-averaged values: 28–33 %, and 73–77 % at 25,000 scenarios).
- **One seed of each method: the scenarios are the unit** and the test is about *those two
  trained models*, not about the methods (it cannot see how much retraining would move them;
  the table's footnote says so). The paired t-test of the mean of the per-scenario differences
  (``scipy.stats.ttest_rel``), with its t interval. Why not Wilcoxon or the sign test: they
  test the median (or the symmetry of the differences) while the table ranks by the mean, and
  the two can disagree in sign (a lead in the mean with 78 % of scenarios favouring the other
  method). Why not a paired bootstrap of the mean: with N in the thousands the t-test of the
  mean is accurate (central limit theorem), deterministic, and its interval and p value agree by
  construction (the 95 % interval excludes 0 exactly when p < 0.05), which a resampling interval
  beside a separate test does not guarantee.
- **One seed of one method and several of the other**: untested (``Untested``) — a seed-level
  test needs a spread of each method, and a per-scenario test would ignore the spread of the
  method with several seeds.

A lead is **significant** only when (1) the test rejects at ``alpha`` after the Holm
adjustment over all tests that table makes (``holm_adjust``; ``LeadTest.p_adjusted``), (2) the
estimate has the lead's sign (``best − second < 0``) and (3) its confidence interval
(``level``, unadjusted) lies below zero. Choosing best and second on the data that is tested does
not inflate the error: with two rows it is exactly a two-sided test with a sign check; with more,
the gap between the two lowest means is smaller than between two rows fixed in advance. Where
several rows tie for second, the best is tested against each and the largest p is kept (the
lead must beat all of them: an intersection–union test, valid without further adjustment).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final, Mapping, Optional, Sequence, Union

import numpy as np
from scipy import stats

from lengthbench.core.errors import DataError

__all__ = [
    "PER_SAMPLE_NAMES",
    "DEFAULT_ALPHA",
    "DEFAULT_LEVEL",
    "WELCH",
    "PAIRED_T",
    "PerSample",
    "LeadTest",
    "Untested",
    "load_per_sample",
    "per_sample_key",
    "align_runs",
    "welch_test",
    "paired_t_test",
    "holm_adjust",
    "with_holm",
    "record_mismatch",
    "missing_key_reason",
    "compare_runs",
]

PER_SAMPLE_NAMES: Final = ("per_sample.npz", "per_sample.pt")
DEFAULT_ALPHA: Final = 0.05
DEFAULT_LEVEL: Final = 0.95
WELCH: Final = "welch"
PAIRED_T: Final = "paired-t"


def per_sample_key(obs_len: int, metric: str, backfill: bool = False) -> str:
    """The per-sample file key of a metric at a length (``"10/minFDE_6"``)."""
    return f"{'backfill/' if backfill else ''}{int(obs_len)}/{metric}"


@dataclass(frozen=True)
class PerSample:
    """Per-sample values of one run.

    Attributes:
        scenario_ids: ``[N]`` unique sample identities (str).
        values: ``{key: [N] float64}``, keys as ``per_sample_key``, every value finite.
        path: where they were read from.
    """

    scenario_ids: np.ndarray
    values: Mapping[str, np.ndarray]
    path: str = ""

    def get(self, key: str) -> Optional[np.ndarray]:
        return self.values.get(key)


# --- reading --------------------------------------------------------------------------------------------


def _as_array(value, path: Path, key: str) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(path, f"key {key!r} does not hold numbers; delete the file and re-evaluate") from None
    if array.ndim != 1:
        raise DataError(path, f"key {key!r} has shape {array.shape}, expected one value per sample [N]")
    return array


def _read_mapping(path: Path) -> Mapping[str, object]:
    """The file's arrays; any failure to read it (garbage, a zip that is not one, a pickled object,
    a payload refused by ``weights_only``) is a ``DataError`` naming the file."""
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as archive:
                return {key: archive[key] for key in archive.files}
        except Exception as error:  # noqa: BLE001  OSError, ValueError (pickled arrays), BadZipFile, …
            first = (str(error).splitlines() or [type(error).__name__])[0]
            raise DataError(path, f"not a readable .npz file of arrays ({first}); delete it and re-evaluate") from None
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001  UnpicklingError (a refused payload), RuntimeError, EOFError, …
        first = (str(error).splitlines() or [type(error).__name__])[0]
        raise DataError(path, f"not a readable .pt file ({first}); delete it and re-evaluate") from None
    if not isinstance(data, dict):
        raise DataError(path, "holds no dict of per-sample arrays; delete it and re-evaluate")
    return data


def load_per_sample(run_dir: str | Path) -> Optional[PerSample]:
    """The per-sample values beside a record, or None when the run has no per-sample file.

    Raises:
        DataError: naming the file, when it cannot be read, has no ``scenario_id``, repeats a
            scenario id, holds a key of the wrong shape or length, or any non-finite value.
    """
    run_dir = Path(run_dir)
    path = next((run_dir / name for name in PER_SAMPLE_NAMES if (run_dir / name).exists()), None)
    if path is None:
        return None
    data = _read_mapping(path)
    if "scenario_id" not in data:
        raise DataError(path, "has no 'scenario_id' array; the evaluator must write the sample order")
    raw_ids = data["scenario_id"]
    if hasattr(raw_ids, "ndim") and raw_ids.ndim != 1:
        raise DataError(path, f"'scenario_id' has shape {tuple(raw_ids.shape)}, expected [N]")
    ids = np.asarray([str(x) for x in list(raw_ids)], dtype=str)
    unique, counts = np.unique(ids, return_counts=True)
    if unique.shape[0] != ids.shape[0]:
        repeated = ", ".join(map(repr, unique[counts > 1][:3]))
        raise DataError(path, f"scenario ids repeat ({repeated}); samples cannot be paired: re-evaluate the run")
    values = {}
    for key, value in data.items():
        if key == "scenario_id":
            continue
        if not isinstance(key, str):
            raise DataError(path, f"key {key!r} is not a string")
        array = _as_array(value, path, key)
        if array.shape[0] != ids.shape[0]:
            raise DataError(path, f"key {key!r} has {array.shape[0]} values for {ids.shape[0]} scenario ids")
        bad = ~np.isfinite(array)
        if bad.any():
            where = ", ".join(f"{ids[i]}={array[i]}" for i in np.flatnonzero(bad)[:3])
            raise DataError(path, f"key {key!r} holds {int(bad.sum())} non-finite value(s) ({where}); per-sample "
                                  "values must be finite (unscored samples are left out, not NaN): re-evaluate the run")
        values[key] = array
    return PerSample(scenario_ids=ids, values=values, path=str(path))


def missing_key_reason(key: str) -> str:
    """The reason (one text for every run, so a footnote counts them) when a file lacks ``key``."""
    kind = "backfill metric" if key.startswith("backfill/") else "metric"
    return f"a run's per-sample file has no values of this {kind} at this length"


def record_mismatch(run: PerSample, key: str, value: float, count: Optional[float]) -> Optional[str]:
    """Why ``run``'s per-sample values for ``key`` are not the ones behind a record's ``value``
    (mean) and ``count`` (samples), or None when they are (mean within 1e-6 relative)."""
    array = run.get(key)
    if array is None:
        return missing_key_reason(key)
    if count is not None and int(count) != array.shape[0]:
        return (f"{run.path} holds {array.shape[0]} values of {key!r} where its record counts {int(count)} samples "
                "(written by one process of a multi-process run, or stale): re-evaluate the run")
    if array.shape[0] and not math.isclose(float(array.mean()), float(value), rel_tol=1e-6, abs_tol=1e-9):
        return (f"{run.path}: the mean of {key!r} is {array.mean():.6g}, its record says {value:.6g} (stale file): "
                "re-evaluate the run")
    return None


# --- tests ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LeadTest:
    """The test of a best's lead over the second best (see the module docstring).

    Attributes:
        test: ``"welch"`` (seeds are the unit) or ``"paired-t"`` (one seed each; scenarios are the unit).
        estimate: mean difference ``best − second`` on the common scenarios (negative: a lead).
        ci_low, ci_high: ``level`` confidence interval of ``estimate`` (unadjusted).
        p_value: two-sided p of the test (unadjusted).
        df: the t distribution's degrees of freedom.
        n_best, n_second: seeds of each method.
        n_scenarios: common scenarios used; ``scenario_counts``: each run's own count.
        p_adjusted: Holm-adjusted p within the table (``with_holm``); None before adjustment.
        alpha, level: the test's level and the interval's coverage.
    """

    test: str
    estimate: float
    ci_low: float
    ci_high: float
    p_value: float
    df: float
    n_best: int
    n_second: int
    n_scenarios: int
    scenario_counts: tuple[int, ...] = ()
    p_adjusted: Optional[float] = None
    alpha: float = DEFAULT_ALPHA
    level: float = DEFAULT_LEVEL

    @property
    def unit(self) -> str:
        """``"seeds"`` or ``"scenarios"``: what the test treats as independent observations."""
        return "seeds" if self.test == WELCH else "scenarios"

    @property
    def scenarios_differ(self) -> bool:
        """Some run had scenarios the others lack (the test used the common ones only)."""
        return any(count != self.n_scenarios for count in self.scenario_counts)

    @property
    def p(self) -> float:
        """The p value the decision uses: Holm-adjusted when adjusted, else the test's own."""
        return self.p_value if self.p_adjusted is None else self.p_adjusted

    @property
    def significant(self) -> bool:
        """The test rejects (``p < alpha``), the estimate is a lead (< 0) and its interval lies below 0."""
        return bool(self.p < self.alpha and self.estimate < 0 and self.ci_high < 0)


@dataclass(frozen=True)
class Untested:
    """Why a lead could not be tested (a footnote reason, e.g. ``"no per-sample file"``)."""

    reason: str


def _degenerate(estimate: float) -> tuple[float, float, float]:
    """No spread at all: the difference is exact (p = 1 when it is 0, else 0), the interval a point."""
    return (1.0 if estimate == 0.0 else 0.0), estimate, estimate


def welch_test(best: np.ndarray, second: np.ndarray, level: float = DEFAULT_LEVEL
               ) -> tuple[float, float, float, float, float]:
    """Welch's t-test of ``mean(best) − mean(second)`` (per-seed means, ≥ 2 of each).

    Returns ``(estimate, ci_low, ci_high, p_value, df)``; p and df equal
    ``scipy.stats.ttest_ind(best, second, equal_var=False)``'s.
    """
    best, second = np.asarray(best, dtype=np.float64), np.asarray(second, dtype=np.float64)
    if best.shape[0] < 2 or second.shape[0] < 2:
        raise ValueError("welch_test: needs at least 2 values of each group")
    estimate = float(best.mean() - second.mean())
    va, vb = best.var(ddof=1) / best.shape[0], second.var(ddof=1) / second.shape[0]
    se2 = va + vb
    if se2 == 0.0:
        p, low, high = _degenerate(estimate)
        return estimate, low, high, p, float(best.shape[0] + second.shape[0] - 2)
    df = float(se2 ** 2 / (va ** 2 / (best.shape[0] - 1) + vb ** 2 / (second.shape[0] - 1)))
    se = math.sqrt(se2)
    p = float(2.0 * stats.t.sf(abs(estimate) / se, df))
    half = float(stats.t.ppf(0.5 + level / 2.0, df)) * se
    return estimate, estimate - half, estimate + half, p, df


def paired_t_test(diff: np.ndarray, level: float = DEFAULT_LEVEL) -> tuple[float, float, float, float, float]:
    """Paired t-test of ``mean(diff)`` (``diff = best − second`` per scenario, ≥ 2 of them).

    Returns ``(estimate, ci_low, ci_high, p_value, df)``; p equals ``scipy.stats.ttest_rel``'s.
    """
    diff = np.asarray(diff, dtype=np.float64)
    n = diff.shape[0]
    if n < 2:
        raise ValueError("paired_t_test: needs at least 2 paired values")
    estimate = float(diff.mean())
    sd = float(diff.std(ddof=1))
    if sd == 0.0:
        p, low, high = _degenerate(estimate)
        return estimate, low, high, p, float(n - 1)
    se = sd / math.sqrt(n)
    df = float(n - 1)
    p = float(2.0 * stats.t.sf(abs(estimate) / se, df))
    half = float(stats.t.ppf(0.5 + level / 2.0, df)) * se
    return estimate, estimate - half, estimate + half, p, df


def holm_adjust(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p values (same order as given): the i-th smallest of m becomes
    ``max over j ≤ i of min(1, (m − j + 1) · p_(j))``."""
    p = np.asarray(p_values, dtype=np.float64)
    m = p.shape[0]
    if m == 0:
        return p
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted


def with_holm(tests: Sequence[LeadTest]) -> list[LeadTest]:
    """The tests with ``p_adjusted`` set by Holm's adjustment over all of them."""
    adjusted = holm_adjust([t.p_value for t in tests])
    return [replace(t, p_adjusted=float(a)) for t, a in zip(tests, adjusted, strict=True)]


def align_runs(runs: Sequence[PerSample], key: str) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``(common ids [N] sorted, values [R, N], each run's own count)`` of ``key`` over ``runs``
    restricted to the sorted intersection of their scenario ids. Every run must hold ``key``."""
    common = runs[0].scenario_ids
    for run in runs[1:]:
        common = np.intersect1d(common, run.scenario_ids)
    common = np.unique(common)  # sorted (also for a single run)
    rows = []
    for run in runs:
        order = np.argsort(run.scenario_ids, kind="stable")
        position = order[np.searchsorted(run.scenario_ids, common, sorter=order)]
        rows.append(run.values[key][position])
    counts = tuple(int(run.scenario_ids.shape[0]) for run in runs)
    return common, (np.vstack(rows) if rows else np.zeros((0, 0))), counts


def compare_runs(best: Sequence[PerSample], second: Sequence[PerSample], key: str, alpha: float = DEFAULT_ALPHA,
                 level: float = DEFAULT_LEVEL) -> Union[LeadTest, Untested]:
    """Test the lead of ``best`` (its seeds' per-sample values) over ``second`` for ``key``:
    Welch on per-seed means with ≥ 2 seeds of each, the paired t-test with one of each (module
    docstring); ``Untested`` with the reason otherwise. ``p_adjusted`` is left to the table."""
    if not best or not second:
        return Untested("no runs")
    for run in (*best, *second):
        if run.get(key) is None:
            return Untested(missing_key_reason(key))
    if (len(best) == 1) != (len(second) == 1):
        return Untested(f"{len(best)} seed(s) against {len(second)}: a seed-level test needs ≥ 2 seeds of each "
                        "method, a per-scenario one would ignore the seed spread")
    ids, values, counts = align_runs([*best, *second], key)
    if ids.shape[0] < 2:
        return Untested(f"{ids.shape[0]} scenario(s) common to the runs' per-sample files")
    if len(best) == 1:
        estimate, low, high, p, df = paired_t_test(values[0] - values[1], level)
        test = PAIRED_T
    else:
        means = values.mean(axis=1)
        estimate, low, high, p, df = welch_test(means[:len(best)], means[len(best):], level)
        test = WELCH
    return LeadTest(test=test, estimate=estimate, ci_low=low, ci_high=high, p_value=p, df=df, n_best=len(best),
                    n_second=len(second), n_scenarios=int(ids.shape[0]), scenario_counts=counts, alpha=alpha,
                    level=level)
