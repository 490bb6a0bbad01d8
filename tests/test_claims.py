"""The paper's claims checked on records (``lengthbench claims``): intervals, verdicts, missing seeds."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lengthbench.reporting.claims import ClaimInputs, paired_interval, render_claims, verdict
from tapd.claims import tapd_claims

LENGTHS = (10, 20, 30, 40, 50)


def _group(by_length_and_seed: dict[int, list[float]]) -> SimpleNamespace:
    seeds = len(next(iter(by_length_and_seed.values())))
    records = [SimpleNamespace(metrics={n: {"minFDE_6": values[s]} for n, values in by_length_and_seed.items()})
               for s in range(seeds)]
    return SimpleNamespace(records=records, standard_lengths=LENGTHS, t_obs=50)


def _flat(value: float, spread: float = 0.01) -> dict[int, list[float]]:
    return {n: [value - spread, value, value + spread] for n in LENGTHS}


def test_verdicts_follow_the_interval() -> None:
    assert verdict(0.1, 0.5) == "confirmed" and verdict(-0.5, -0.1) == "refuted" and verdict(-0.1, 0.2) == "not shown"
    assert verdict(0.8, 0.9, threshold=0.7) == "confirmed"
    mean, low, high = paired_interval(np.array([1.0, 2.0, 3.0]))
    assert mean == 2.0 and low == pytest.approx(2.0 - 4.302653 / np.sqrt(3)) and high > 3.0


def test_the_claims_on_records_where_they_hold() -> None:
    ori = {n: [5.0 + 0.02 * (50 - n) + d for d in (-0.01, 0.0, 0.01)] for n in LENGTHS}  # 10 steps: +0.8 m
    groups = {"ori": _group(ori), "it": _group(_flat(4.9)), "tapd-ps": _group(_flat(4.7)),
              "tapd-oaf": _group({n: [4.6 - 0.001 * (50 - n) + d for d in (-0.01, 0.0, 0.01)] for n in LENGTHS}),
              "tapd": _group({n: [4.5 + d for d in (-0.01, 0.0, 0.01)] for n in LENGTHS})}
    results = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}
    assert results["Ori degrades as history shortens"].estimate == pytest.approx(0.8)
    assert {r.verdict for r in results.values()} == {"confirmed"}, {k: r.verdict for k, r in results.items()}
    closed = results["TaPD closes at least 70% of Ori's 10-vs-50 gap"]
    assert closed.estimate == pytest.approx(0.3 * 5.8 + 0.7 * 5.0 - 4.5)  # the linear form, in metres
    assert "share closed at the seed means 163%" in closed.detail
    assert "| **confirmed** |" in render_claims(list(results.values()), "md", "caption")


def test_the_tbm_claim_names_the_two_forecasters_schedules() -> None:
    """TaPD vs TaPD-OAF is the TBM *and* a fine-tuning stage: the detail says which schedules."""
    def oaf(*stages):
        return {"models": {"oaf": {"stages": [{"stage": s, "updates": u} for s, u in stages]}}}

    tapd, tapd_oaf = _group(_flat(4.5)), _group(_flat(4.6))
    tapd.records[0].training = oaf(("oaf_pretrain", 32000), ("oaf_finetune", 32000))
    tapd_oaf.records[0].training = oaf(("oaf_pretrain", 64000))
    results = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", {"tapd": tapd, "tapd-oaf": tapd_oaf},
                                                           "minFDE_6"))}
    detail = results["TBM helps at short lengths"].detail
    assert ("TaPD's forecaster trained oaf_pretrain 32000 + oaf_finetune 32000 updates, TaPD-OAF's oaf_pretrain "
            "64000 updates, so the difference includes the fine-tuning stage") in detail, detail
    tapd_oaf.records[0].training = {}
    detail = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", {"tapd": tapd, "tapd-oaf": tapd_oaf},
                                                          "minFDE_6"))}["TBM helps at short lengths"].detail
    assert "TaPD-OAF's not recorded" in detail


def test_a_claim_without_two_seeds_is_not_run_and_a_flat_ori_has_no_gap_to_close() -> None:
    groups = {"ori": _group(_flat(5.0)), "tapd": _group(_flat(4.0))}
    results = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}
    assert results["IT recovers the short lengths"].verdict == "not run"
    assert "it (0 seeds)" in results["IT recovers the short lengths"].detail
    assert results["Ori degrades as history shortens"].verdict == "not shown"
    assert "no gap" in results["TaPD closes at least 70% of Ori's 10-vs-50 gap"].detail
    assert results["TaPD closes at least 70% of Ori's 10-vs-50 gap"].verdict == "not shown"


def test_closing_the_gap_needs_a_gap_even_when_the_interval_is_clear() -> None:
    groups = {"ori": _group(_flat(5.0)), "tapd": _group(_flat(3.0))}  # TaPD far better, Ori flat
    closed = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}[
        "TaPD closes at least 70% of Ori's 10-vs-50 gap"]
    assert closed.low > 0 and closed.verdict == "not shown" and "no gap" in closed.detail
