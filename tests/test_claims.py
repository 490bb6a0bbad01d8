"""The paper's claims checked on records (``lengthbench claims``): intervals, verdicts, missing seeds."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

from lengthbench.reporting.claims import (
    ClaimInputs,
    ClaimResult,
    combined_decision,
    decision_p,
    paired_interval,
    render_claims,
    verdict,
    welch_interval,
    with_holm,
)
from lengthbench.results import scored_on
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
    mean, low, high, p = paired_interval(np.array([1.0, 2.0, 3.0]))
    assert mean == 2.0 and low == pytest.approx(2.0 - 4.302653 / np.sqrt(3)) and high > 3.0
    assert p == pytest.approx(stats.ttest_1samp([1.0, 2.0, 3.0], 0.0).pvalue)


def _sloped(at_full: float, per_step: float, seed_slopes=(0.9, 1.0, 1.1), spread: float = 0.01):
    """Seed s: ``at_full + per_step·slope_s·(50 − n) + d_s`` (the seeds' gaps differ, so they spread)."""
    return {n: [at_full + per_step * k * (50 - n) + d for k, d in zip(seed_slopes, (-spread, 0.0, spread))]
            for n in LENGTHS}


def test_the_claims_on_records_where_they_hold() -> None:
    groups = {"ori": _group(_sloped(5.0, 0.02)),  # 10 steps: +0.8 m (0.72, 0.80, 0.88)
              "it": _group(_flat(4.9)), "tapd-ps": _group(_sloped(4.7, 0.004)),
              "tapd-oaf": _group(_sloped(4.6, 0.001)), "tapd": _group(_sloped(4.5, 0.001))}
    results = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}
    assert results["Ori degrades as history shortens"].estimate == pytest.approx(0.8)
    assert {r.verdict for r in results.values()} == {"confirmed"}, {k: r.verdict for k, r in results.items()}
    closed = results["TaPD closes at least 70% of Ori's 10-vs-50 gap"]
    assert closed.estimate == pytest.approx(0.3 * 0.8 - 0.04)  # 0.3·gap_Ori − gap_TaPD, in metres
    assert "gap closed at the seed means 95% (0.800 → 0.040)" in closed.detail
    assert "| **confirmed** |" in render_claims(list(results.values()), "md", "caption")


def _closing_row(groups) -> object:
    rows = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}
    return rows["TaPD closes at least 70% of Ori's 10-vs-50 gap"]


def test_the_paper_s_gap_reading_a_tapd_better_by_the_same_amount_everywhere_closes_nothing() -> None:
    """The paper's 0.255 → 0.050 is TaPD's own gap against Ori's: a TaPD 0.4 m better at every
    length, with Ori's gap unchanged, closes 0 % of it (the review's counter-example)."""
    ori = _sloped(1.20, 0.255 / 40)
    tapd = {n: [v - 0.4 for v in values] for n, values in ori.items()}
    closed = _closing_row({"ori": _group(ori), "tapd": _group(tapd)})
    assert closed.estimate == pytest.approx(-0.7 * 0.255)
    assert closed.verdict == "refuted" and "gap closed at the seed means 0%" in closed.detail


def test_closing_the_gap_is_not_confirmed_while_ori_s_gap_itself_is_not_shown() -> None:
    """The sim-av2 bench Ori records (gap +0.115 m, [−0.020, +0.250]) with a TaPD 0.1 m better at
    10 steps than at 50: the linear form's interval lies above 0, but Ori's gap is not shown."""
    ori = {10: [1.3107, 1.3278, 1.3460], 50: [1.2452, 1.2214, 1.1726]}
    ori.update({n: [1.25, 1.24, 1.23] for n in (20, 30, 40)})
    tapd = {n: [1.10, 1.11, 1.12] for n in LENGTHS}
    tapd[10] = [1.00, 1.01, 1.02]
    closed = _closing_row({"ori": _group(ori), "tapd": _group(tapd)})
    assert closed.low > 0  # the linear form alone would confirm it
    assert closed.verdict == "not shown" and "Ori's gap is not shown" in closed.detail


def test_pkd_most_at_short_lengths_needs_a_gain_at_the_short_length() -> None:
    """PKD hurting at the full length and doing nothing at the shortest has a larger gain short
    than full, but is no help at short lengths: not confirmed."""
    ps = _sloped(4.70, 0.0)
    oaf = {n: [v + (0.2 if n == 50 else 0.0) for v in values] for n, values in ps.items()}
    row = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", {"tapd-ps": _group(ps), "tapd-oaf": _group(oaf)},
                                                       "minFDE_6"))}["PKD helps most at short lengths"]
    assert row.low > 0 and row.verdict == "not shown", row
    assert "the gain at 10" in row.detail


def test_identical_seeds_show_nothing() -> None:
    """Seeds with identical values (a seed not applied, a copied record) are one seed's evidence."""
    ori = {n: [5.0 + 0.02 * (50 - n)] * 3 for n in LENGTHS}
    row = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", {"ori": _group(ori)}, "minFDE_6"))}[
        "Ori degrades as history shortens"]
    assert row.low == row.high == pytest.approx(0.8) and row.verdict == "not shown"
    assert "no spread over the seeds" in row.detail
    assert verdict(0.3, 0.3) == "not shown"


def test_a_miss_rate_claim_is_not_labelled_in_metres() -> None:
    groups = {"ori": _group({n: [0.2, 0.21, 0.22] for n in LENGTHS})}
    groups["ori"].records = [SimpleNamespace(metrics={n: {"MR_6": r.metrics[n]["minFDE_6"]} for n in LENGTHS})
                             for r in groups["ori"].records]
    row = tapd_claims(ClaimInputs("sim-av2", groups, "MR_6"))[0]
    assert row.quantity == "Ori MR_6(10) − Ori(50)"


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
    one_seed = _group(_flat(4.6))
    one_seed.records = one_seed.records[:1]
    groups = {"ori": _group(_sloped(5.0, 0.0)), "tapd": _group(_flat(4.0)), "tapd-oaf": one_seed}
    results = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}
    assert results["IT recovers the short lengths"].verdict == "not run"
    assert "it (0 seeds)" in results["IT recovers the short lengths"].detail
    assert results["TBM helps at short lengths"].verdict == "too few seeds"
    assert "tapd-oaf (1 seed)" in results["TBM helps at short lengths"].detail
    assert results["PKD helps"].verdict == "not run"  # tapd-ps has none at all
    assert results["Ori degrades as history shortens"].verdict == "not shown"
    closed = results["TaPD closes at least 70% of Ori's 10-vs-50 gap"]
    assert "nothing to close" in closed.detail and "Ori's gap is not shown" in closed.detail
    assert closed.verdict == "not shown"


def test_a_claim_of_two_parts_is_confirmed_only_by_both_and_refuted_by_either_at_half_the_level() -> None:
    assert combined_decision([("confirmed", 0.01), ("confirmed", 0.03)]) == ("confirmed", 0.03)  # both must reject
    assert combined_decision([("confirmed", 0.01), ("not shown", 0.40)]) == ("not shown", 0.40)
    assert combined_decision([("not shown", 0.40), ("refuted", 0.01)]) == ("refuted", pytest.approx(0.02))
    assert combined_decision([("confirmed", 0.001), ("refuted", 0.02)]) == ("refuted", pytest.approx(0.04))
    # a part refuted at 95 % but not at 97.5 %: two chances to refute, so not enough (Bonferroni)
    assert combined_decision([("not shown", 0.40), ("refuted", 0.03)]) == ("not shown", pytest.approx(0.06))
    assert combined_decision([])[0] == "not shown"


def test_pkd_hurting_at_the_short_length_refutes_most_at_short_lengths() -> None:
    ps = _sloped(4.70, 0.0)
    oaf = {n: [v + (0.3 if n == 10 else 0.0) for v in values] for n, values in ps.items()}  # PKD: worse at 10
    row = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", {"tapd-ps": _group(ps), "tapd-oaf": _group(oaf)},
                                                       "minFDE_6"))}["PKD helps most at short lengths"]
    assert row.high < 0 and row.verdict == "refuted" and "(refuted)" in row.detail


def test_an_ori_better_with_less_history_has_no_gap_to_close() -> None:
    ori = _sloped(5.0, -0.01)  # Ori 0.4 m better at 10 steps than at 50
    closed = _closing_row({"ori": _group(ori), "tapd": _group(_flat(4.0))})
    assert closed.verdict == "not shown" and "Ori is better with the short history" in closed.detail


def test_the_caption_names_the_split_and_the_samples_scored() -> None:
    def record(split, count):
        notes = {"eval_split": split} if split else {}
        return SimpleNamespace(notes=notes, metrics={10: {"minFDE_6": 1.0, "count": count},
                                                      50: {"minFDE_6": 1.0, "count": count}})

    assert scored_on([record("test", 5000.0), record("test", 5000.0)]) == "test (5000 samples)"
    assert scored_on([record(None, 500.0), record("test", 5000.0)]) == "test (5000 samples) + val (500 samples)"
    assert scored_on([]) == "no records"


def _rows(groups, **inputs) -> dict:
    return {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6", **inputs))}


def test_a_seed_without_the_metric_at_a_length_is_left_out_of_the_claims_that_read_that_length() -> None:
    """A record lacking minFDE_6 at 30 steps no longer crashes the claims (KeyError before): the
    claims averaged over every length leave that seed out and say so; those at 10 and 50 keep it."""
    groups = {"ori": _group(_sloped(5.0, 0.02)), "it": _group(_flat(4.9)), "tapd-ps": _group(_sloped(4.7, 0.004))}
    del groups["it"].records[2].metrics[30]
    rows = _rows(groups)
    assert rows["Parameter sharing beats IT"].verdict == "confirmed"
    assert "2/3 seeds" in rows["Parameter sharing beats IT"].detail
    assert "3/3 seeds" in rows["IT recovers the short lengths"].detail
    del groups["it"].records[1].metrics[30]
    row = _rows(groups)["Parameter sharing beats IT"]
    assert row.verdict == "too few seeds"
    assert "it (1 seed; seeds 1, 2 lack minFDE_6 at 10/20/30/40/50)" in row.detail, row.detail


def test_two_seeds_with_identical_values_show_nothing_even_beside_a_spread_group() -> None:
    """IT's three seeds identical (a seed that changed nothing) against Ori's spread seeds: Welch
    alone would confirm IT's recovery; one seed's evidence counted three times shows nothing. Two of
    three identical (a copied record) likewise."""
    groups = {"ori": _group({n: [1.33, 1.34, 1.35] for n in LENGTHS}), "it": _group({n: [1.20] * 3 for n in LENGTHS})}
    row = _rows(groups)["IT recovers the short lengths"]
    assert row.low > 0 and row.verdict == "not shown"
    assert "it: two seeds with identical values" in row.detail, row.detail
    groups["it"] = _group({n: [1.20, 1.20, 1.22] for n in LENGTHS})
    assert _rows(groups)["IT recovers the short lengths"].verdict == "not shown"
    groups["it"] = _group({n: [1.19, 1.20, 1.21] for n in LENGTHS})
    assert _rows(groups)["IT recovers the short lengths"].verdict == "confirmed"


def test_methods_scored_on_different_scenes_are_not_compared() -> None:
    groups = {"ori": _group(_sloped(5.0, 0.02)), "it": _group(_flat(4.9))}
    rows = _rows(groups, scored_on={"ori": "test (5000 samples)", "it": "val (500 samples)"})
    row = rows["IT recovers the short lengths"]
    assert row.verdict == "not comparable" and "ori test (5000 samples); it val (500 samples)" in row.detail
    assert rows["Ori degrades as history shortens"].verdict == "confirmed"  # one method: nothing to mix
    mixed = _rows(groups, scored_on={"ori": "test (5000 samples) + val (500 samples)"})
    assert mixed["Ori degrades as history shortens"].verdict == "not comparable"
    same = _rows(groups, scored_on={"ori": "test (5000 samples)", "it": "test (5000 samples)"})
    assert same["IT recovers the short lengths"].verdict == "confirmed"


def test_methods_evaluated_under_different_protocols_are_a_user_error() -> None:
    from lengthbench.core.errors import UserError

    groups = {"ori": _group(_sloped(5.0, 0.02)), "it": _group(_flat(4.9))}
    groups["it"].standard_lengths = (5, 10, 15, 20)
    groups["it"].t_obs = 20
    with pytest.raises(UserError, match="different protocols.*ori: lengths 10/20/30/40/50, t_obs 50.*it: lengths "
                                        "5/10/15/20, t_obs 20"):
        tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))


def test_the_rendered_claims_give_the_per_claim_level_and_holm_over_the_tested_claims() -> None:
    results = with_holm(tapd_claims(ClaimInputs("sim-av2", {"ori": _group(_sloped(5.0, 0.02))}, "minFDE_6")))
    text = render_claims(results, "md", "caption")
    assert len(results) == 7
    ori = results[0]
    assert ori.verdict == "confirmed" and ori.p_holm == pytest.approx(ori.p_value)  # the only claim tested
    assert all(math.isnan(r.p_holm) for r in results[1:])  # not run: outside the family
    assert "confirmed with at most 2.5% chance, so across the 1 claim tested at most 2.5% for at least one" in text
    assert text.rstrip().endswith("over the 1 claim tested: 1 of the 1 confirmed or refuted verdicts hold "
                                  "family-wise (Holm p < 0.05)."), text
    assert render_claims([], "md", "caption").rstrip().endswith("No claim could be tested on these records.")


def _result(verdict_: str, p: float) -> ClaimResult:
    return ClaimResult("c", "q", 0.0, 0.0, 0.0, verdict_, "", p)


def test_holm_steps_down_over_the_tested_claims_only() -> None:
    results = [_result("confirmed", 0.01), _result("refuted", 0.02), _result("not shown", 0.30),
               _result("not shown", math.nan), _result("not run", math.nan), _result("too few seeds", math.nan)]
    adjusted = [r.p_holm for r in with_holm(results)]
    # Four tested (NaN counts as 1): 4·0.01, max(0.04, 3·0.02), max(0.06, 2·0.30), 1.
    assert adjusted[:4] == pytest.approx([0.04, 0.06, 0.60, 1.0])
    assert all(math.isnan(a) for a in adjusted[4:])
    text = render_claims(with_holm(results), "md", "caption")
    assert "| **confirmed** | 0.01 (0.04) |" in text and "| **refuted** | 0.02 (0.06) |" in text
    assert "1 of the 2 confirmed or refuted verdicts hold family-wise" in text
    assert "p_value,p_holm" in render_claims(with_holm(results), "csv", "")


def test_a_verdict_forced_to_not_shown_has_no_p_below_the_level() -> None:
    assert math.isnan(decision_p("not shown", 0.001))  # e.g. identical seeds: the test alone would have decided
    assert decision_p("confirmed", 0.001) == 0.001 and decision_p("not shown", 0.2) == 0.2


def test_a_decided_claim_without_its_p_is_a_claim_set_error() -> None:
    with pytest.raises(ValueError, match="'c' is confirmed with decision p nan"):
        with_holm([_result("confirmed", math.nan)])


def test_a_refuting_part_between_the_levels_leaves_most_at_short_lengths_not_shown() -> None:
    """The gain-difference part's interval lies below 0 at 95 % (p 0.038), not at 97.5 %: with two
    parts that could each refute, that is not a refutation."""
    ps = {10: [5.00, 4.99, 5.03], 50: [4.50, 4.47, 4.52]}
    oaf = {10: [5.07, 5.05, 4.96], 50: [4.24, 4.27, 4.30]}
    fill = {n: [4.7, 4.7, 4.7] for n in (20, 30, 40)}
    groups = {"tapd-ps": _group({**ps, **fill}), "tapd-oaf": _group({**oaf, **fill})}
    rows = {r.claim: r for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6"))}
    row = rows["PKD helps most at short lengths"]
    assert row.high < 0 and row.verdict == "not shown" and row.p_value == pytest.approx(0.076, abs=0.001)


def test_the_share_claim_s_p_is_the_larger_of_its_gap_s_and_its_share_s() -> None:
    ori, tapd = _sloped(5.0, 0.02, seed_slopes=(0.7, 1.0, 1.3)), _sloped(4.5, -0.005)  # a noisy gap; TaPD none
    row = _closing_row({"ori": _group(ori), "tapd": _group(tapd)})
    ori_gap = np.array(ori[10]) - np.array(ori[50])
    tapd_gap = np.array(tapd[10]) - np.array(tapd[50])
    gap_p, share_p = paired_interval(ori_gap).p, welch_interval(0.3 * ori_gap, tapd_gap).p
    assert share_p < gap_p < 0.05  # so taking the smaller (an invalid rule) would differ
    assert row.verdict == "confirmed" and row.p_value == pytest.approx(gap_p)


def test_each_claim_s_p_agrees_with_its_verdict_on_random_records() -> None:
    """The decision p is below 0.05 exactly where the claim was confirmed or refuted, over random
    records that reach every verdict (and both sides of the share claim's gap test)."""
    rng = np.random.default_rng(0)
    seen: dict[str, set] = {}
    for _ in range(300):
        groups = {}
        for method in ("ori", "it", "tapd-ps", "tapd-oaf", "tapd"):
            slope, base, noise = rng.normal(0.0, 0.01), rng.normal(5.0, 0.1), rng.uniform(0.001, 0.1)
            groups[method] = _group({n: list(base + slope * (50 - n) + rng.normal(0.0, noise, 3)) for n in LENGTHS})
        for r in tapd_claims(ClaimInputs("sim-av2", groups, "minFDE_6")):
            seen.setdefault(r.claim, set()).add(r.verdict)
            assert (r.p_value < 0.05) == (r.verdict in ("confirmed", "refuted")), r
    assert all({"confirmed", "refuted", "not shown"} <= verdicts for verdicts in seen.values()), seen


def test_the_caption_names_each_method_s_forecaster_updates() -> None:
    """The caption's per-method updates are the tables' own budget text (``target_updates_text``)."""
    from lengthbench.reporting.tables.budget import target_updates_text

    group = _group(_flat(4.9))
    for record in group.records:
        record.dataset, record.training = "sim-av2", {}
    assert target_updates_text(group.records) == ""  # the caption then says "no training"
    for record, updates in zip(group.records, (32000, 32000, 64000)):
        record.training = {"target_updates": updates}
    assert target_updates_text(group.records) == "sim-av2 U=32000/64000"


def test_the_tbm_claim_names_both_forecasters_schedules_and_a_fine_tuning_rate_scale() -> None:
    from tapd.claims import forecaster_schedule, schedules_compared

    def group(stages, options=None):
        record = SimpleNamespace(training={"models": {"oaf": {"stages": stages}}}, config={"options": options or {}})
        return SimpleNamespace(records=[record])

    tapd = group([{"stage": "oaf_pretrain", "updates": 16000}, {"stage": "oaf_finetune", "updates": 16000}])
    oaf = group([{"stage": "oaf_pretrain", "updates": 32000}])
    text = schedules_compared({"tapd": tapd, "tapd-oaf": oaf}, "tapd", "tapd-oaf")
    assert ("TaPD's forecaster trained oaf_pretrain 16000 + oaf_finetune 16000 updates, TaPD-OAF's oaf_pretrain "
            "32000 updates") in text and "learning rate" not in text
    scaled = group(tapd.records[0].training["models"]["oaf"]["stages"], {"finetune_lr_scale": 0.1})
    assert forecaster_schedule(scaled).endswith("updates (fine-tuning at 0.1x the preset's learning rate)")
    assert forecaster_schedule(SimpleNamespace(records=[SimpleNamespace(training={})])) == "not recorded"
    assert schedules_compared({"tapd": tapd}, "tapd", "tapd-oaf") == "schedules not recorded"
