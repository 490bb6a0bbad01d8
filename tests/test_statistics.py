"""The lead tests of ``lengthbench.reporting.statistics``: calibration (the issue's simulation),
direction, Holm, scipy agreement, alignment by scenario id, and files that must be refused."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from scipy import stats

from lengthbench.core.errors import DataError
from lengthbench.reporting.statistics import (
    LeadTest,
    PerSample,
    Untested,
    align_runs,
    compare_runs,
    holm_adjust,
    load_per_sample,
    paired_t_test,
    record_mismatch,
    welch_test,
    with_holm,
)

KEY = "10/minFDE_6"


def _runs(values: np.ndarray, ids: np.ndarray) -> list[PerSample]:
    """One PerSample per row of ``values`` ([seeds, N])."""
    return [PerSample(ids, {KEY: row}, path=f"seed{s}/per_sample.npz") for s, row in enumerate(values)]


def _simulated_table(rng: np.random.Generator, methods: int = 2, seeds: int = 3, n: int = 2000,
                     seed_std: float = 0.02, noise: float = 0.5) -> tuple[list[PerSample], list[PerSample]]:
    """Methods equal in expectation: per-sample value = scenario difficulty + seed offset + noise.
    Returns the runs of the best and the second best by mean (as a table ranks them)."""
    ids = np.array([f"s{i:05d}" for i in range(n)])
    difficulty = rng.uniform(1.0, 3.0, n)
    runs = [_runs(difficulty + rng.normal(0, seed_std, (seeds, 1)) + rng.normal(0, noise, (seeds, n)), ids)
            for _ in range(methods)]
    order = np.argsort([np.mean([r.values[KEY].mean() for r in method]) for method in runs])
    return runs[order[0]], runs[order[1]]


def _old_per_scenario_significant(best: list[PerSample], second: list[PerSample]) -> bool:
    """What the tables did before: seeds averaged per scenario, scenarios as the pairs."""
    diff = np.mean([r.values[KEY] for r in best], axis=0) - np.mean([r.values[KEY] for r in second], axis=0)
    return stats.wilcoxon(diff).pvalue < 0.05


def test_equal_methods_with_three_seeds_are_rarely_a_significant_lead() -> None:
    """The issue's simulation: 3 seeds, seed std 0.02, per-sample noise 0.5, 2,000 samples. The
    per-scenario test called a lead significant in about a third of the tables; seeds as the unit
    keep it near the nominal 5 % (here at most 10 % over 200 tables)."""
    rng = np.random.default_rng(2024)
    significant = old = 0
    for _ in range(200):
        best, second = _simulated_table(rng)
        result = compare_runs(best, second, KEY)
        assert isinstance(result, LeadTest) and result.test == "welch" and result.estimate < 0
        significant += with_holm([result])[0].significant
        old += _old_per_scenario_significant(best, second)
    assert significant / 200 <= 0.10, f"false-positive rate {significant / 200:.3f}"
    assert old / 200 >= 0.2, "the simulation must show the old test's failure, or it tests nothing"


def test_choosing_best_and_second_among_four_does_not_inflate_the_rate() -> None:
    rng = np.random.default_rng(7)
    hits = sum(compare_runs(*_simulated_table(rng, methods=4, n=500), KEY).significant for _ in range(100))
    assert hits / 100 <= 0.10


def test_a_real_seed_level_lead_is_found() -> None:
    """A lead of 0.1 (five times the seed std) with 3 seeds: found in most tables (power ~0.9)."""
    rng = np.random.default_rng(3)
    ids = np.array([f"s{i}" for i in range(2000)])
    found = 0
    for _ in range(40):
        base = rng.uniform(1, 3, 2000)
        best = _runs(base - 0.1 + rng.normal(0, 0.02, (3, 1)) + rng.normal(0, 0.5, (3, 2000)), ids)
        second = _runs(base + rng.normal(0, 0.02, (3, 1)) + rng.normal(0, 0.5, (3, 2000)), ids)
        result = compare_runs(best, second, KEY)
        found += result.significant
        assert not result.significant or result.ci_low < result.estimate < result.ci_high < 0
    assert found >= 28


def test_mean_and_median_of_opposite_signs_is_not_a_significant_lead() -> None:
    """The issue's direction example: the mean favours the best (the ranking), 78 % of the samples
    favour the other; Wilcoxon (a median test) rejected with p ~ 1e-24 and the table called it a lead."""
    rng = np.random.default_rng(1)
    n = 2000
    favours_other = rng.random(n) < 0.78
    diff = np.where(favours_other, rng.uniform(0.05, 0.10, n), -rng.exponential(0.3, n))
    diff += -0.0072 - diff.mean()   # the mean difference, exactly
    second = rng.uniform(1, 3, n)
    best = second + diff
    assert np.median(diff) > 0 > diff.mean() and (diff > 0).mean() > 0.7
    assert stats.wilcoxon(diff).pvalue < 1e-10, "a median test rejects, in the other direction"
    ids = np.array([f"s{i}" for i in range(n)])
    result = compare_runs(_runs(best[None], ids), _runs(second[None], ids), KEY)
    assert result.test == "paired-t" and result.estimate == pytest.approx(-0.0072)
    assert result.ci_low < 0 < result.ci_high and result.p_value > 0.05 and not result.significant
    # the interval was (−0.0168, +0.0022)
    assert (result.ci_low, result.ci_high) == pytest.approx((-0.0171, 0.0027), abs=1e-4)


def test_a_lead_needs_its_sign_and_an_interval_below_zero() -> None:
    common = dict(test="paired-t", df=99.0, n_best=1, n_second=1, n_scenarios=100)
    assert LeadTest(estimate=-0.1, ci_low=-0.15, ci_high=-0.05, p_value=1e-6, **common).significant
    assert not LeadTest(estimate=0.1, ci_low=0.05, ci_high=0.15, p_value=1e-6, **common).significant
    assert not LeadTest(estimate=-0.1, ci_low=-0.2, ci_high=0.01, p_value=1e-6, **common).significant
    assert not LeadTest(estimate=-0.1, ci_low=-0.15, ci_high=-0.05, p_value=0.01, p_adjusted=0.06,
                        **common).significant, "the decision uses the adjusted p"


def test_holm_equals_a_hand_computation() -> None:
    # sorted: 0.005·4 = 0.02; 0.01·3 = 0.03; 0.03·2 = 0.06; 0.04·1 = 0.04 → max so far 0.06
    np.testing.assert_allclose(holm_adjust([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm_adjust([0.5, 0.9]), [1.0, 1.0])
    np.testing.assert_allclose(holm_adjust([0.02]), [0.02])
    assert holm_adjust([]).shape == (0,)
    common = dict(test="welch", estimate=-1.0, ci_low=-2.0, ci_high=-0.5, df=4.0, n_best=3, n_second=3,
                  n_scenarios=10)
    adjusted = with_holm([LeadTest(p_value=p, **common) for p in (0.01, 0.04, 0.03, 0.005)])
    assert [t.p_adjusted for t in adjusted] == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert [t.significant for t in adjusted] == [True, False, False, True]


@pytest.mark.parametrize("n_best, n_second", [(2, 2), (3, 3), (3, 5), (5, 2)])
def test_welch_matches_scipy(n_best, n_second) -> None:
    rng = np.random.default_rng(n_best * 10 + n_second)
    a, b = rng.normal(1.0, 0.05, n_best), rng.normal(1.02, 0.2, n_second)
    estimate, low, high, p, df = welch_test(a, b)
    reference = stats.ttest_ind(a, b, equal_var=False)
    assert p == pytest.approx(reference.pvalue, rel=1e-10) and df == pytest.approx(reference.df, rel=1e-10)
    interval = reference.confidence_interval(0.95)
    assert (low, high) == pytest.approx((interval.low, interval.high), rel=1e-10)
    assert estimate == pytest.approx(a.mean() - b.mean())


def test_paired_t_matches_scipy() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.normal(1.0, 0.3, 400), rng.normal(1.01, 0.3, 400)
    estimate, low, high, p, df = paired_t_test(a - b)
    reference = stats.ttest_rel(a, b)
    interval = reference.confidence_interval(0.95)
    assert p == pytest.approx(reference.pvalue, rel=1e-10) and df == reference.df
    assert (low, high) == pytest.approx((interval.low, interval.high), rel=1e-10)
    ids = np.array([f"s{i}" for i in range(400)])
    result = compare_runs(_runs(a[None], ids), _runs(b[None], ids), KEY)
    assert result.p_value == pytest.approx(reference.pvalue, rel=1e-10)


def test_compare_runs_uses_per_seed_means_for_welch() -> None:
    rng = np.random.default_rng(11)
    ids = np.array([f"s{i}" for i in range(50)])
    best, second = rng.normal(1, 0.3, (3, 50)), rng.normal(1.05, 0.3, (2, 50))
    result = compare_runs(_runs(best, ids), _runs(second, ids), KEY)
    reference = stats.ttest_ind(best.mean(axis=1), second.mean(axis=1), equal_var=False)
    assert result.test == "welch" and result.unit == "seeds" and (result.n_best, result.n_second) == (3, 2)
    assert result.p_value == pytest.approx(reference.pvalue, rel=1e-10)


def test_no_spread_is_an_exact_difference() -> None:
    assert paired_t_test(np.zeros(5))[3] == 1.0
    estimate, low, high, p, _ = paired_t_test(np.full(5, -0.1))
    assert p == 0.0 and low == high == estimate == pytest.approx(-0.1)
    assert welch_test(np.ones(3), np.ones(2))[3] == 1.0


def test_one_seed_against_several_and_missing_keys_are_untested() -> None:
    ids = np.array(["a", "b", "c"])
    one, three = _runs(np.ones((1, 3)), ids), _runs(np.ones((3, 3)), ids)
    assert isinstance(compare_runs(three, one, KEY), Untested)
    assert "3 seed(s) against 1" in compare_runs(three, one, KEY).reason
    assert "has no values of this metric at this length" in compare_runs(one, one, "20/minFDE_6").reason
    assert isinstance(compare_runs(_runs(np.ones((1, 1)), ids[:1]), _runs(np.ones((1, 1)), ids[:1]), KEY), Untested)


def test_alignment_is_by_scenario_id_on_the_sorted_intersection() -> None:
    first = PerSample(np.array(["c", "a", "b", "d"]), {KEY: np.array([3.0, 1.0, 2.0, 4.0])}, "x")
    second = PerSample(np.array(["b", "e", "a", "c"]), {KEY: np.array([20.0, 50.0, 10.0, 30.0])}, "y")
    ids, values, counts = align_runs([first, second], KEY)
    assert list(ids) == ["a", "b", "c"] and counts == (4, 4)
    np.testing.assert_array_equal(values, [[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])
    result = compare_runs([first], [second], KEY)
    assert result.n_scenarios == 3 and result.scenarios_differ
    same = compare_runs([first], [first], KEY)
    assert not same.scenarios_differ


def test_a_lead_that_reverses_on_the_common_scenarios_is_not_significant() -> None:
    """The best by its shown mean (over its own scenarios) is worse on the scenarios both have."""
    ids = np.array([f"s{i}" for i in range(200)])
    rng = np.random.default_rng(1)
    second_values = rng.normal(1.0, 0.01, 200)
    best_values = np.concatenate([rng.normal(1.1, 0.01, 100), rng.normal(0.0, 0.01, 100)])
    best = PerSample(ids, {KEY: best_values}, "best")
    second = PerSample(ids[:100], {KEY: second_values[:100]}, "second")
    assert best_values.mean() < second_values[:100].mean()
    result = compare_runs([best], [second], KEY)
    assert result.p_value < 1e-10 and result.estimate > 0 and not result.significant


# --- files ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_per_sample_values_are_refused_naming_the_file(tmp_path, bad) -> None:
    values = np.array([0.5, bad, 0.7])
    np.savez(tmp_path / "per_sample.npz", scenario_id=np.array(["x", "y", "z"]), **{KEY: values})
    with pytest.raises(DataError, match=r"per_sample\.npz: key '10/minFDE_6' holds 1 non-finite value\(s\) \(y="):
        load_per_sample(tmp_path)
    (tmp_path / "per_sample.npz").unlink()
    torch.save({"scenario_id": ["x", "y", "z"], KEY: torch.tensor(values)}, tmp_path / "per_sample.pt")
    with pytest.raises(DataError, match=r"per_sample\.pt: key '10/minFDE_6' holds 1 non-finite"):
        load_per_sample(tmp_path)


def test_per_sample_pt_and_malformed_files(tmp_path) -> None:
    arrays = {"scenario_id": ["x", "y"], KEY: torch.tensor([0.5, 0.7], dtype=torch.float64)}
    torch.save(arrays, tmp_path / "per_sample.pt")
    loaded = load_per_sample(tmp_path)
    assert list(loaded.scenario_ids) == ["x", "y"] and loaded.values[KEY].tolist() == [0.5, 0.7]
    cases = [
        ({KEY: np.ones(2)}, "scenario_id"),
        ({"scenario_id": np.array(["x"]), KEY: np.ones(2)}, "2 values for 1"),
        ({"scenario_id": np.array(["x", "x"]), KEY: np.ones(2)}, "scenario ids repeat"),
        ({"scenario_id": np.array(["x", "y"]), KEY: np.ones((2, 2))}, "shape"),
        ({"scenario_id": np.array(["x", "y"]), KEY: np.array(["a", "b"])}, "does not hold numbers"),
    ]
    for arrays, message in cases:
        np.savez(tmp_path / "per_sample.npz", **arrays)
        with pytest.raises(DataError, match=message):
            load_per_sample(tmp_path)
    assert load_per_sample(tmp_path / "nothing") is None


class _Payload:
    def __reduce__(self):
        return (print, ("never run",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("name, content", [
    ("per_sample.npz", b"PK\x03\x04 not a zip at all"),
    ("per_sample.npz", b"garbage"),
    ("per_sample.pt", pickle.dumps({"scenario_id": _Payload()})),
    ("per_sample.pt", b"garbage"),
])
def test_unreadable_files_are_a_data_error(tmp_path, name, content) -> None:
    (tmp_path / name).write_bytes(content)
    with pytest.raises(DataError, match=name.replace(".", r"\.")):
        load_per_sample(tmp_path)


def test_pickled_object_arrays_are_refused(tmp_path) -> None:
    np.savez(tmp_path / "per_sample.npz", scenario_id=np.array(["x"]), **{KEY: np.array([object()], dtype=object)})
    with pytest.raises(DataError, match="not a readable .npz"):
        load_per_sample(tmp_path)


def test_per_sample_values_must_be_the_records() -> None:
    run = PerSample(np.array(["a", "b"]), {KEY: np.array([1.0, 2.0])}, "r/per_sample.npz")
    assert record_mismatch(run, KEY, 1.5, 2.0) is None
    assert record_mismatch(run, KEY, 1.5, None) is None
    assert "holds 2 values" in record_mismatch(run, KEY, 1.5, 4.0)
    assert "stale" in record_mismatch(run, KEY, 1.6, 2.0)
    assert "has no values" in record_mismatch(run, "20/minFDE_6", 1.5, 2.0)
