"""The doubling check (``reporting.doubling``, ``lengthbench doubling``): each seed's U run against its
2U run, paired scene by scene; the verdict on the mean over seeds; runs that cannot be compared refused."""

from __future__ import annotations

import numpy as np
import pytest

from lengthbench.cli import main
from lengthbench.core.errors import UserError
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.reporting.doubling import doubling_check, render_doubling
from lengthbench.reporting.statistics import PerSample

IDS = np.array([f"s{i:03d}" for i in range(200)])


def _run(values: dict[int, np.ndarray], seed: int, updates: int, hash_: str, ids: np.ndarray = IDS,
         split: str = "val-5000", method: str = "ori", lr: float = 4e-3) -> tuple[RunRecord, PerSample]:
    """A scored run: record means and counts from ``values`` ({length: [N]}), its per-sample file."""
    metrics = {n: {"minFDE_6": float(v.mean()), "count": float(v.shape[0])} for n, v in values.items()}
    record = RunRecord(method=method, dataset="sim-av1", protocol={"name": "av1"},
                       config={"preset": {"epochs": updates // 10, "lr": lr, "eval_batch_size": 64}},
                       seed=seed, metrics=metrics, config_hash=hash_, notes={"eval_split": split},
                       training={"target_updates": updates})
    per_sample = PerSample(ids, {f"{n}/minFDE_6": v for n, v in values.items()}, path=f"{hash_}-s{seed}")
    return record, per_sample


def _pair(rng, seed: int, factor20: float, factor5: float = 1.0):
    """A seed's U run and its 2U run whose values are the U run's times a factor (plus noise)."""
    base = {5: rng.uniform(0.5, 1.5, IDS.shape[0]), 20: rng.uniform(0.3, 1.0, IDS.shape[0])}
    doubled = {5: base[5] * factor5, 20: base[20] * factor20 + rng.normal(0, 0.01, IDS.shape[0])}
    return _run(base, seed, 100, "aaaaaaaaaaaa"), _run(doubled, seed, 200, "bbbbbbbbbbbb")


def test_change_is_paired_and_relative_and_the_verdict_reads_the_seed_mean() -> None:
    rng = np.random.default_rng(0)
    (b0, d0), (b1, d1) = _pair(rng, 0, 0.95, 1.10), _pair(rng, 1, 0.99)
    check = doubling_check([b0, b1], [d0, d1], lengths=[5, 20])
    assert check.decide_at == 20 and check.seeds == [0, 1] and check.lengths == [5, 20]
    seed0 = next(p for p in check.pairs if p.seed == 0 and p.obs_len == 20)
    base, doubled = b0[1].values["20/minFDE_6"], d0[1].values["20/minFDE_6"]
    assert seed0.change == pytest.approx((doubled.mean() - base.mean()) / base.mean())
    assert seed0.se == pytest.approx((doubled - base).std(ddof=1) / np.sqrt(200) / base.mean())
    assert seed0.change == pytest.approx(-0.05, abs=0.005)
    assert check.mean_change(20) == pytest.approx(-0.03, abs=0.005)
    assert check.mean_change(5) == pytest.approx(0.05, abs=1e-9)  # seed 0 +10 %, seed 1 unchanged
    # −5 % and −1 % average to −3 %: the rule needs an improvement below 3 %
    assert check.converged is (check.mean_change(20) > -0.03)
    strict = doubling_check([b0, b1], [d0, d1], lengths=[5, 20], threshold=0.05)
    assert strict.converged
    loose = doubling_check([b0, b1], [d0, d1], lengths=[5, 20], threshold=0.01)
    assert not loose.converged
    text = render_doubling(strict)
    assert "**converged**" in text and "U = 100 against 2U = 200" in text and "| 0 | 20 |" in text


def test_one_seed_says_it_cannot_see_the_seed_spread() -> None:
    rng = np.random.default_rng(1)
    b0, d0 = _pair(rng, 0, 0.90)
    b2, _ = _pair(rng, 2, 0.90)
    check = doubling_check([b0, b2], [d0], lengths=[20])  # seed 2 has no 2U run: left out, and said so
    assert not check.converged and check.seed_sd(20) is None and check.seeds == [0] and check.unpaired == (2,)
    text = render_doubling(check)
    assert "not converged" in text and "One seed" in text and "one budget only: seed(s) 2" in text


def test_scenes_are_matched_by_id_not_by_position() -> None:
    rng = np.random.default_rng(2)
    base = {20: rng.uniform(0.3, 1.0, 200)}
    order = rng.permutation(200)
    b = _run(base, 0, 100, "aaaaaaaaaaaa")
    d = _run({20: base[20][order] - 0.05}, 0, 200, "bbbbbbbbbbbb", ids=IDS[order])
    pair = doubling_check([b], [d], lengths=[20]).pairs[0]  # every scene 0.05 better: no paired spread
    assert pair.change == pytest.approx(-0.05 / base[20].mean()) and pair.se == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("problem, match", [
    ("seeds", "no seed has runs at both budgets"),
    ("updates", "pass the shorter budget as --base"),
    ("not twice", "4× the base runs' 100: the check compares U with exactly 2U"),
    ("lr", r"differ in more than the budget \(preset.lr: 0.004 → 0.008\)"),
    ("two configs on one side", "one budget's runs of different configs"),
    ("a seed twice", "two doubled runs of seed 0"),
    ("other scenes", "scored 200 and 200 scenes, 100 of them in common"),
    ("zero", "relative change is undefined"),
    ("split", "scored split"),
    ("method", "method"),
    ("length", "no minFDE_6 at 5 steps"),
    ("stale", "stale file"),
])
def test_runs_that_cannot_be_compared_are_refused(problem: str, match: str) -> None:
    rng = np.random.default_rng(3)
    values = {20: rng.uniform(0.3, 1.0, 200)}
    base = [_run(values, 0, 100, "aaaaaaaaaaaa")]
    doubled = [_run(values, 0, 200, "bbbbbbbbbbbb")]
    lengths = [20]
    if problem == "seeds":
        doubled = [_run(values, 1, 200, "bbbbbbbbbbbb")]
    elif problem == "not twice":
        doubled = [_run(values, 0, 400, "bbbbbbbbbbbb")]
    elif problem == "lr":
        doubled = [_run(values, 0, 200, "bbbbbbbbbbbb", lr=8e-3)]
    elif problem == "two configs on one side":
        base.append(_run(values, 1, 100, "cccccccccccc", lr=8e-3))
        doubled.append(_run(values, 1, 200, "bbbbbbbbbbbb"))
    elif problem == "a seed twice":
        doubled.append(_run(values, 0, 200, "dddddddddddd"))
    elif problem == "other scenes":
        doubled = [_run(values, 0, 200, "bbbbbbbbbbbb", ids=np.array([f"s{i:03d}" for i in range(100, 300)]))]
    elif problem == "zero":
        zeros = {20: np.zeros(200)}
        base, doubled = [_run(zeros, 0, 100, "aaaaaaaaaaaa")], [_run(zeros, 0, 200, "bbbbbbbbbbbb")]
    elif problem == "updates":
        doubled = [_run(values, 0, 100, "bbbbbbbbbbbb")]
    elif problem == "split":
        doubled = [_run(values, 0, 200, "bbbbbbbbbbbb", split="val")]
    elif problem == "method":
        doubled = [_run(values, 0, 200, "bbbbbbbbbbbb", method="it")]
    elif problem == "length":
        lengths = [5, 20]
    elif problem == "stale":
        record, per_sample = doubled[0]
        doubled = [(record, PerSample(IDS, {"20/minFDE_6": values[20] + 0.5}, path="stale"))]
    with pytest.raises(UserError, match=match):
        doubling_check(base, doubled, lengths=lengths)


def test_command_reads_both_budgets_from_a_runs_root(tmp_path, capsys) -> None:
    """``lengthbench doubling`` finds each hash's seeds and their per-sample files, writes the table."""
    rng = np.random.default_rng(4)
    store = ResultStore(tmp_path / "runs")
    for seed in (0, 1):
        for record, per_sample in _pair(rng, seed, 0.99):
            store.save(record)
            np.savez(store.run_dir(record.dataset, record.method, record.config_hash, seed) / "per_sample.npz",
                     scenario_id=per_sample.scenario_ids, **per_sample.values)
    out = tmp_path / "doubling.md"
    assert main(["doubling", "--runs-dir", str(tmp_path / "runs"), "--dataset", "sim-av1", "--base", "aaaaaaaaaaaa",
                 "--doubled", "bbbbbbbbbbbb", "--out", str(out)]) == 0
    text = out.read_text()
    assert "**converged**" in text and "| mean | 20 |" in text and "| mean | 5 |" in text
    assert main(["doubling", "--runs-dir", str(tmp_path / "runs"), "--dataset", "sim-av1", "--base", "cccccccccccc",
                 "--doubled", "bbbbbbbbbbbb"]) == 2
    assert "no complete sim-av1/ori record with config hash cccccccccccc" in capsys.readouterr().err


def test_only_the_budget_and_settings_that_do_not_train_may_differ() -> None:
    """``eval_batch_size`` (and the checkpoint interval) do not change a trained model: allowed."""
    rng = np.random.default_rng(5)
    values = {20: rng.uniform(0.3, 1.0, 200)}
    base, doubled = _run(values, 0, 100, "aaaaaaaaaaaa"), _run(values, 0, 200, "bbbbbbbbbbbb")
    doubled[0].config["preset"]["eval_batch_size"] = 128
    assert doubling_check([base], [doubled], lengths=[20]).pairs[0].change == pytest.approx(0.0)


def test_a_worse_doubled_run_is_converged_by_the_rule_and_flagged() -> None:
    rng = np.random.default_rng(6)
    values = {20: rng.uniform(0.3, 1.0, 200)}
    base, worse = _run(values, 0, 100, "aaaaaaaaaaaa"), _run({20: values[20] * 1.2}, 0, 200, "bbbbbbbbbbbb")
    check = doubling_check([base], [worse], lengths=[20])
    text = render_doubling(check)
    assert check.converged and "The doubled runs are worse by +20.0 %" in text, text


@pytest.mark.parametrize("flags, message", [
    (["--base", "4626*", "--doubled", "bbbbbbbbbbbb"], "--base '4626*': not a config hash"),
    (["--base", "aaaaaaaaaaaa", "--doubled", "bbbbbbbbbbbb", "--threshold", "-3"], "--threshold -3.0: give a positive"),
])
def test_command_refuses_patterns_for_hashes_and_a_threshold_that_is_not_positive(tmp_path, capsys, flags,
                                                                                 message) -> None:
    assert main(["doubling", "--runs-dir", str(tmp_path), "--dataset", "sim-av1", *flags]) == 2
    assert message in capsys.readouterr().err
