"""The TaPD paper's claims about observation length, checked on run records (``lengthbench claims``).

Each claim is phrased so that a quantity above its threshold confirms it (minFDE_6 by default,
lower is better, so "A beats B" is B − A > 0); ``short`` is the protocol's shortest length (10
on AV2-timed data, 5 on AV1-timed), ``full`` its t_obs. The methods: ``ori`` (trained at the
full length), ``it`` (one model per length), ``tapd-ps`` (parameter sharing only), ``tapd-oaf``
(PS + PKD), ``tapd`` (PS + PKD + TBM). Intervals and verdicts: ``lengthbench.reporting.claims``.
"The short lengths" are read as the shortest one: each claim about them compares errors at
``short`` (against ``full`` where it is about a gap), not every length below t_obs; the two claims
averaged over all lengths say so in their quantity.

"TaPD closes at least 70 % of Ori's gap" is the paper's reading (its results section: the minFDE_6
gap between 10 and 50 steps on Argoverse 2 "is reduced from 0.255 (Ori) to 0.050", i.e. by 80 %;
Argoverse 1, 0.264 to 0.060, by 77 %): TaPD's own short-vs-full gap against Ori's,
1 − gap_TaPD / gap_Ori ≥ 0.7, not how far TaPD's short-history error comes down towards Ori's full
one (which a TaPD better at every length by the same amount would pass with its gap unchanged).
"""

from __future__ import annotations

import numpy as np

from lengthbench.reporting.claims import (
    CONFIRMED,
    NOT_SHOWN,
    REFUTED,
    ClaimInputs,
    ClaimResult,
    SeedValues,
    combined_decision,
    decision_p,
    metric_unit,
    paired_interval,
    register_claims,
    spread_note,
    verdict,
    welch_interval,
)

CLOSED_SHARE = 0.7  # "TaPD closes at least 70 % of Ori's gap"


def forecaster_schedule(group) -> str:
    """``oaf_pretrain 32000 + oaf_finetune 32000 updates``: the stages that trained a TaPD variant's
    deployed OAF, from its first seed's record ("not recorded" where the record has none), with the
    fine-tuning's learning-rate scale where it is not the preset's."""
    record = group.records[0] if group is not None and group.records else None
    training = (getattr(record, "training", None) or {}) if record is not None else {}
    stages = ((training.get("models") or {}).get("oaf") or {}).get("stages") or []
    if not stages:
        return "not recorded"
    options = ((getattr(record, "config", None) or {}).get("options") or {})
    scale = options.get("finetune_lr_scale", 1.0)
    scaled = f" (fine-tuning at {scale}x the preset's learning rate)" if float(scale) != 1.0 else ""
    return " + ".join(f"{s.get('stage')} {s.get('updates')}" for s in stages) + " updates" + scaled


def schedules_compared(groups, with_tbm: str, without: str) -> str:
    """The caveat of the TBM claim: the two forecasters' training schedules differ besides the TBM
    (TaPD adds a fine-tuning stage on completed inputs: under ``budget=updates`` in place of half
    the pre-training, under ``budget=paper`` on top of it)."""
    if with_tbm not in groups or without not in groups:
        return "schedules not recorded"
    return (f"not the TBM alone: TaPD's forecaster trained {forecaster_schedule(groups[with_tbm])}, "
            f"TaPD-OAF's {forecaster_schedule(groups[without])}, so the difference includes the fine-tuning stage")


def protocol_of(inputs: ClaimInputs, methods) -> tuple[tuple[int, ...], int]:
    """``(lengths, t_obs)`` the claims' methods were evaluated under (any group's where none of them
    has records); a user error if they differ."""
    from lengthbench.core.errors import UserError

    groups = {m: g for m, g in inputs.groups.items() if m in methods} or inputs.groups
    seen = {m: (tuple(g.standard_lengths), int(g.t_obs)) for m, g in groups.items()}
    if len(set(seen.values())) > 1:
        raise UserError(f"claims on {inputs.dataset}: the methods' records have different protocols ("
                        + "; ".join(f"{m}: lengths {'/'.join(map(str, p[0]))}, t_obs {p[1]}" for m, p in seen.items())
                        + "); score them on one protocol (lengthbench eval --lengths ...)")
    return next(iter(seen.values()))


CLAIM_METHODS = ("ori", "it", "tapd-ps", "tapd-oaf", "tapd")


@register_claims("tapd")
def tapd_claims(inputs: ClaimInputs) -> list[ClaimResult]:
    if not inputs.groups:
        return []
    lengths, full = protocol_of(inputs, CLAIM_METHODS)
    short = min(lengths)
    everywhere, ends, shortest = (SeedValues(inputs).needing(x) for x in (lengths, (short, full), (short,)))
    m, unit = inputs.metric, metric_unit(inputs.metric)
    results: list[ClaimResult] = []

    def untestable(values: SeedValues, claim: str, quantity: str, methods) -> bool:
        row = values.not_run(claim, quantity, methods)
        if row is not None:
            results.append(row)
        return row is not None

    def welch_claim(values: SeedValues, claim: str, quantity: str, methods, a, b,
                    detail: str = "Welch over seeds") -> None:
        if untestable(values, claim, quantity, methods):
            return
        estimate, low, high, p = welch_interval(a(values), b(values))
        outcome, repeated = values.judged(verdict(low, high), methods)
        seeds = "/".join(str(values.seeds(x)) for x in methods)
        results.append(ClaimResult(claim, quantity, estimate, low, high, outcome,
                                   f"{detail}, {seeds} seeds{spread_note(low, high)}{repeated}",
                                   decision_p(outcome, p)))

    def over_lengths(values: SeedValues, method: str) -> np.ndarray:
        return np.mean([values.at(method, n) for n in lengths], axis=0)

    def gap(method: str) -> np.ndarray:
        """``[seeds]`` each model's own short − full difference (its two lengths paired)."""
        return ends.at(method, short) - ends.at(method, full)

    claim, quantity = "Ori degrades as history shortens", f"Ori {m}({short}) − Ori({full}){unit}"
    if not untestable(ends, claim, quantity, ["ori"]):
        est, low, high, p = paired_interval(gap("ori"))
        outcome, repeated = ends.judged(verdict(low, high), ["ori"])
        results.append(ClaimResult(claim, quantity, est, low, high, outcome,
                                   f"paired over {ends.seeds('ori')} seeds (one model, two lengths)"
                                   f"{spread_note(low, high)}{repeated}", decision_p(outcome, p)))
    welch_claim(shortest, "IT recovers the short lengths", f"Ori {m}({short}) − IT({short}){unit}", ["ori", "it"],
                lambda v: v.at("ori", short), lambda v: v.at("it", short))
    welch_claim(everywhere, "Parameter sharing beats IT",
                f"IT − TaPD-PS, {m} averaged over {len(lengths)} lengths{unit}", ["it", "tapd-ps"],
                lambda v: over_lengths(v, "it"), lambda v: over_lengths(v, "tapd-ps"))
    welch_claim(everywhere, "PKD helps", f"TaPD-PS − TaPD-OAF, {m} averaged over {len(lengths)} lengths{unit}",
                ["tapd-ps", "tapd-oaf"], lambda v: over_lengths(v, "tapd-ps"), lambda v: over_lengths(v, "tapd-oaf"))

    # Two parts: PKD's gain is larger at the shortest length than at the full one, and it is a gain
    # there at all (a PKD that hurts at the full length and does nothing short would pass the first).
    claim = "PKD helps most at short lengths"
    quantity = f"PKD's gain at {short} minus at {full}: (PS − OAF)({short}) − (PS − OAF)({full}){unit}"
    pkd = ["tapd-ps", "tapd-oaf"]
    if not untestable(ends, claim, quantity, pkd):
        estimate, low, high, p = welch_interval(gap("tapd-ps"), gap("tapd-oaf"))
        g_est, g_low, g_high, g_p = welch_interval(ends.at("tapd-ps", short), ends.at("tapd-oaf", short))
        gain_verdict = verdict(g_low, g_high)
        combined, both_p = combined_decision([(verdict(low, high), p), (gain_verdict, g_p)])
        outcome, repeated = ends.judged(combined, pkd)
        seeds = f"{ends.seeds('tapd-ps')}/{ends.seeds('tapd-oaf')} seeds"
        results.append(ClaimResult(
            claim, quantity, estimate, low, high, outcome,
            f"Welch over seeds of each model's own {short} − {full} difference, {seeds}; and the gain at {short}, "
            f"PS − OAF = {g_est:+.3f} [{g_low:+.3f}, {g_high:+.3f}] ({gain_verdict}"
            f"{spread_note(g_low, g_high)}): both must hold; either refutes only with p < 0.025 (Bonferroni over "
            f"the two){spread_note(low, high)}{repeated}",
            decision_p(outcome, both_p)))
    welch_claim(shortest, "TBM helps at short lengths", f"TaPD-OAF {m}({short}) − TaPD({short}){unit}",
                ["tapd-oaf", "tapd"], lambda v: v.at("tapd-oaf", short), lambda v: v.at("tapd", short),
                detail="Welch over seeds; " + schedules_compared(inputs.groups, "tapd", "tapd-oaf"))

    # Closing at least 70 % of Ori's gap, 1 − gap_TaPD / gap_Ori ≥ 0.7 with gap_Ori > 0, is
    # 0.3·gap_Ori − gap_TaPD ≥ 0: one value per Ori seed against one per TaPD seed (each model's
    # two lengths paired), a Welch interval in metres like the other claims. The linear form means
    # the share only where Ori's gap is positive, so the verdict needs Ori's gap shown too.
    claim = f"TaPD closes at least {CLOSED_SHARE:.0%} of Ori's {short}-vs-{full} gap"
    quantity = (f"{1 - CLOSED_SHARE:.1f}·[Ori({short}) − Ori({full})] − [TaPD({short}) − TaPD({full})]{unit} "
                f"(> 0 iff TaPD's gap is under {1 - CLOSED_SHARE:.0%} of Ori's)")
    if not untestable(ends, claim, quantity, ["ori", "tapd"]):
        ori_gap, tapd_gap = gap("ori"), gap("tapd")
        estimate, low, high, share_p = welch_interval((1 - CLOSED_SHARE) * ori_gap, tapd_gap)
        _, gap_low, gap_high, gap_p = paired_interval(ori_gap)
        gap_verdict, share_verdict = verdict(gap_low, gap_high), verdict(low, high)
        seeds = f"{ends.seeds('ori')}/{ends.seeds('tapd')} seeds"
        ori_mean, tapd_mean = float(ori_gap.mean()), float(tapd_gap.mean())
        at_means = (f"gap closed at the seed means {1 - tapd_mean / ori_mean:.0%} ({ori_mean:.3f} → {tapd_mean:.3f})"
                    if ori_mean > 0 else f"Ori's gap at the seed means is {ori_mean:+.3f}: nothing to close")
        gap_interval = f"[{gap_low:+.3f}, {gap_high:+.3f}]{spread_note(gap_low, gap_high)}"
        if gap_verdict == CONFIRMED:
            outcome, why = share_verdict, f"Ori's gap shown, {gap_interval}"
        elif gap_verdict == REFUTED:
            outcome, why = NOT_SHOWN, f"Ori is better with the short history, {gap_interval}: no gap to close"
        else:
            outcome, why = NOT_SHOWN, f"Ori's gap is not shown ({gap_interval}), so a share of it is not either"
        outcome, repeated = ends.judged(outcome, ["ori", "tapd"])
        # Decided only with Ori's gap confirmed, so both tests must reject: the larger p decides.
        results.append(ClaimResult(claim, quantity, estimate, low, high, outcome,
                                   f"Welch over seeds, {seeds}; {at_means}; {why}{spread_note(low, high)}{repeated}",
                                   decision_p(outcome, max(gap_p, share_p))))
    return results
