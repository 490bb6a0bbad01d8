"""The TaPD paper's claims about observation length, checked on run records (``lengthbench claims``).

Each claim is phrased so that a quantity above its threshold confirms it (minFDE_6 by default,
lower is better, so "A beats B" is B − A > 0); ``short`` is the protocol's shortest length (10
on AV2-timed data, 5 on AV1-timed), ``full`` its t_obs. The methods: ``ori`` (trained at the
full length), ``it`` (one model per length), ``tapd-ps`` (parameter sharing only), ``tapd-oaf``
(PS + PKD), ``tapd`` (PS + PKD + TBM). Intervals and verdicts: ``lengthbench.reporting.claims``.
"""

from __future__ import annotations

import numpy as np

from lengthbench.reporting.claims import (
    NOT_SHOWN,
    ClaimInputs,
    ClaimResult,
    SeedValues,
    not_run,
    paired_interval,
    register_claims,
    verdict,
    welch_interval,
)

CLOSED_SHARE = 0.7  # "TaPD closes at least 70 % of Ori's gap"


def forecaster_schedule(group) -> str:
    """``oaf_pretrain 32000 + oaf_finetune 32000 updates``: the stages that trained a TaPD variant's
    deployed OAF, from its first seed's record ("not recorded" where the record has none)."""
    training = (getattr(group.records[0], "training", None) or {}) if group is not None and group.records else {}
    stages = ((training.get("models") or {}).get("oaf") or {}).get("stages") or []
    return " + ".join(f"{s.get('stage')} {s.get('updates')}" for s in stages) + " updates" if stages else "not recorded"


def schedules_compared(groups, with_tbm: str, without: str) -> str:
    """The caveat of the TBM claim: the two forecasters' training schedules differ besides the TBM
    (TaPD adds a fine-tuning stage on completed inputs: under ``budget=updates`` in place of half
    the pre-training, under ``budget=paper`` on top of it)."""
    if with_tbm not in groups or without not in groups:
        return "schedules not recorded"
    return (f"not the TBM alone: TaPD's forecaster trained {forecaster_schedule(groups[with_tbm])}, "
            f"TaPD-OAF's {forecaster_schedule(groups[without])}, so the difference includes the fine-tuning stage")


@register_claims("tapd")
def tapd_claims(inputs: ClaimInputs) -> list[ClaimResult]:
    values = SeedValues(inputs)
    some = next(iter(inputs.groups.values()), None)
    if some is None:
        return []
    lengths = some.standard_lengths
    short, full = min(lengths), some.t_obs
    m = inputs.metric
    results: list[ClaimResult] = []

    def welch_claim(claim: str, quantity: str, methods, a, b, detail: str = "Welch over seeds") -> None:
        missing = values.missing(methods)
        if missing:
            results.append(not_run(claim, quantity, missing))
            return
        estimate, low, high = welch_interval(a(), b())
        seeds = "/".join(str(values.seeds(x)) for x in methods)
        results.append(ClaimResult(claim, quantity, estimate, low, high, verdict(low, high),
                                   f"{detail}, {seeds} seeds"))

    def over_lengths(method: str) -> np.ndarray:
        return np.mean([values.at(method, n) for n in lengths], axis=0)

    quantity = f"Ori {m}({short}) − Ori({full}), m"
    missing = values.missing(["ori"])
    if missing:
        results.append(not_run("Ori degrades as history shortens", quantity, missing))
    else:
        est, low, high = paired_interval(values.at("ori", short) - values.at("ori", full))
        results.append(ClaimResult("Ori degrades as history shortens", quantity, est, low, high, verdict(low, high),
                                   f"paired over {values.seeds('ori')} seeds (one model, two lengths)"))
    welch_claim("IT recovers the short lengths", f"Ori {m}({short}) − IT({short}), m", ["ori", "it"],
                lambda: values.at("ori", short), lambda: values.at("it", short))
    welch_claim("Parameter sharing beats IT", f"IT − TaPD-PS, {m} averaged over {len(lengths)} lengths, m",
                ["it", "tapd-ps"], lambda: over_lengths("it"), lambda: over_lengths("tapd-ps"))
    welch_claim("PKD helps", f"TaPD-PS − TaPD-OAF, {m} averaged over {len(lengths)} lengths, m",
                ["tapd-ps", "tapd-oaf"], lambda: over_lengths("tapd-ps"), lambda: over_lengths("tapd-oaf"))
    welch_claim("PKD helps most at short lengths",
                f"PKD's gain at {short} minus at {full}: (PS − OAF)({short}) − (PS − OAF)({full}), m",
                ["tapd-ps", "tapd-oaf"],
                lambda: values.at("tapd-ps", short) - values.at("tapd-ps", full),
                lambda: values.at("tapd-oaf", short) - values.at("tapd-oaf", full),
                detail="Welch over seeds of each model's own short − full difference")
    welch_claim("TBM helps at short lengths", f"TaPD-OAF {m}({short}) − TaPD({short}), m", ["tapd-oaf", "tapd"],
                lambda: values.at("tapd-oaf", short), lambda: values.at("tapd", short),
                detail="Welch over seeds; " + schedules_compared(inputs.groups, "tapd", "tapd-oaf"))

    # Closing at least 70 % of a positive gap, (Ori(s) − TaPD(s)) ≥ 0.7·(Ori(s) − Ori(f)), is
    # 0.3·Ori(s) + 0.7·Ori(f) − TaPD(s) ≥ 0: one value per Ori seed (its own two lengths stay
    # paired) against TaPD's seeds, a Welch interval in metres like the other claims.
    claim = f"TaPD closes at least {CLOSED_SHARE:.0%} of Ori's {short}-vs-{full} gap"
    quantity = (f"{1 - CLOSED_SHARE:.1f}·Ori({short}) + {CLOSED_SHARE:.1f}·Ori({full}) − TaPD({short}), m "
                f"(> 0 iff the share closed exceeds {CLOSED_SHARE:.0%})")
    missing = values.missing(["ori", "tapd"])
    if missing:
        results.append(not_run(claim, quantity, missing))
    else:
        ori_short, ori_full, tapd_short = values.at("ori", short), values.at("ori", full), values.at("tapd", short)
        bar = (1 - CLOSED_SHARE) * ori_short + CLOSED_SHARE * ori_full
        estimate, low, high = welch_interval(bar, tapd_short)
        gap = float(ori_short.mean() - ori_full.mean())
        seeds = f"{values.seeds('ori')}/{values.seeds('tapd')} seeds"
        if gap > 0:
            share = (float(ori_short.mean()) - float(tapd_short.mean())) / gap
            results.append(ClaimResult(claim, quantity, estimate, low, high, verdict(low, high),
                                       f"Welch over seeds, {seeds}; share closed at the seed means {share:.0%} "
                                       f"of a {gap:.3f} m gap"))
        else:  # no gap to close: a share of it means nothing, whatever the interval says
            results.append(ClaimResult(claim, quantity, estimate, low, high, NOT_SHOWN,
                                       f"Ori shows no gap ({short} − {full} = {gap:+.3f} m at the seed means): "
                                       f"nothing to close; {seeds}"))
    return results
