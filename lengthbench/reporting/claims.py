"""A paper's claims, each checked on the run records with a 95 % interval over seeds.

A *claim set* (``register_claims``; TaPD's is ``tapd.claims``) turns the records of one dataset
and training setup into ``ClaimResult``s: the quantity the claim is about (e.g. Ori's minFDE_6 at
10 steps minus at 50), its estimate, a 95 % interval with **seeds as the unit**, and a verdict:

- ``confirmed``: the interval lies entirely on the claimed side of the claim's threshold;
- ``refuted``: it lies entirely on the other side;
- ``not shown``: it contains the threshold (the seeds cannot tell), or it has no width (the seeds
  gave identical values: one seed's worth of evidence, whatever its estimate);
- ``not run``: a method it needs has no record of this setup; ``too few seeds``: each has one at
  least, one of them fewer than 2 (named in the detail); a seed counts for a claim only when its
  record has the metric at every length the claim reads (the seeds that lack it are named);
- ``not comparable``: the methods were scored on different splits or scene sets
  (``ClaimInputs.scored_on``), so their difference is not one of models.

Seeds of one method with identical values at every length the claim reads (a copied record, a seed
that changed nothing) make the verdict ``not shown``: they are one seed's evidence counted twice.

A claim with k parts (PKD helps *most at short lengths*: a larger gain at the shortest length
than at the full one, and a gain there at all) is confirmed only when every part is (an
intersection-union test: its p is the largest part's), refuted when one part is refuted at
(1 − 95 %)/k (Bonferroni over the parts, any of which can refute: its p is k times the smallest
refuting part's); ``combined_decision``.

Intervals: the same model at two lengths is a per-seed paired difference (t interval over the
seeds); two methods are independent samples of seeds (Welch). A claim about a share ("closes
70 % of the gap") is tested in its linear form (see ``tapd.claims``), which keeps each model's
own lengths paired, and only where the gap itself is shown.

Multiplicity: each verdict is at its own 95 % (a false ``confirmed`` has at most a 2.5 % chance per
claim, so at most N × 2.5 % over N tested claims, 17.5 % for TaPD's 7, whatever their dependence).
``with_holm`` adds the family-wise reading: each tested claim carries the p of its decision
(``ClaimResult.p_value``: the two-sided t or Welch p against 0, or the combination above; the
verdict is confirmed or refuted iff it is below 0.05) and Holm's step-down over the claims that
were tested gives ``p_holm``; a verdict with ``p_holm`` ≥ 0.05 does not hold family-wise. Holm on
two-sided p bounds the chance of any verdict on a claim whose difference is 0; a verdict of the
wrong sign on a non-zero difference is bounded the same way only under the usual independence
conditions, and these claims share methods (Ori in three, TaPD-PS and TaPD-OAF in four). The
rendered table (``render_claims``, which applies ``with_holm``) shows both p and counts under its
rows the verdicts that hold family-wise; the family is the claims of one table, so a claim's Holm p
rises as more of them become testable.

``lengthbench claims --dataset D [--preset P] [--budget B]`` prints them (Markdown) or writes
``claims.md`` / ``claims.csv`` (``--out DIR``), e.g. into ``leaderboards/<dataset>/``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from lengthbench.reporting.statistics import holm_adjust, paired_t_test, welch_test
from lengthbench.reporting.tables.groups import RunGroup

__all__ = ["ClaimResult", "ClaimInputs", "CLAIM_SETS", "register_claims", "SeedValues", "Interval",
           "paired_interval", "welch_interval", "verdict", "combined_decision", "decision_p",
           "with_holm", "metric_unit", "render_claims", "LEVEL"]

LEVEL = 0.95
ALPHA = 1 - LEVEL  # a verdict is decided at p < ALPHA
CONFIRMED, REFUTED, NOT_SHOWN, NOT_RUN, TOO_FEW = "confirmed", "refuted", "not shown", "not run", "too few seeds"
NOT_COMPARABLE = "not comparable"


@dataclass(frozen=True)
class ClaimResult:
    """One claim checked: ``claim`` (the paper's statement), ``quantity`` (what is estimated, with
    the side that confirms it), the estimate and its interval, the verdict and how it was tested;
    ``p_value`` the two-sided p of the verdict's decision (NaN where nothing was tested or nothing
    can be shown), ``p_holm`` its Holm-adjusted value over the claims tested together (``with_holm``)."""

    claim: str
    quantity: str
    estimate: float
    low: float
    high: float
    verdict: str
    detail: str
    p_value: float = math.nan
    p_holm: float = math.nan


@dataclass(frozen=True)
class ClaimInputs:
    """The run groups of one dataset and setup (one group per method: the one with most seeds) and,
    per method, the split and scene count its records were scored on (``results.scored_on``; a
    method not in it is not checked)."""

    dataset: str
    groups: dict[str, RunGroup]
    metric: str
    scored_on: Mapping[str, str] = field(default_factory=dict)


ClaimSet = Callable[[ClaimInputs], list[ClaimResult]]
CLAIM_SETS: dict[str, ClaimSet] = {}


def register_claims(name: str) -> Callable[[ClaimSet], ClaimSet]:
    def add(function: ClaimSet) -> ClaimSet:
        CLAIM_SETS[name] = function
        return function
    return add


class SeedValues:
    """Per-seed metric values of the methods in a ``ClaimInputs``, restricted to the seeds whose
    records have the metric at every length in ``lengths`` (the lengths one claim reads;
    ``needing`` makes that view)."""

    def __init__(self, inputs: ClaimInputs, lengths: Sequence[int] = ()) -> None:
        self.inputs = inputs
        self.lengths = tuple(lengths)

    def needing(self, lengths: Sequence[int]) -> "SeedValues":
        """The same records, counting only the seeds that have the metric at each of ``lengths``."""
        return SeedValues(self.inputs, lengths)

    def _has_all(self, record) -> bool:
        return all(self.inputs.metric in record.metrics.get(n, {}) for n in self.lengths)

    def _records(self, method: str) -> list:
        group = self.inputs.groups.get(method)
        return [r for r in group.records if self._has_all(r)] if group else []

    def lacking(self, method: str) -> list:
        """The seeds of ``method`` whose record lacks the metric at one of the lengths."""
        group = self.inputs.groups.get(method)
        return [getattr(r, "seed", i) for i, r in enumerate(group.records) if not self._has_all(r)] if group else []

    def seeds(self, method: str) -> int:
        return len(self._records(method))

    def at(self, method: str, length: int) -> np.ndarray:
        """``[seeds]`` the metric of ``method`` at ``length`` (seed order)."""
        return np.asarray([r.metrics[length][self.inputs.metric] for r in self._records(method)], dtype=np.float64)

    def missing(self, methods: Sequence[str]) -> Optional[str]:
        """None when every method has ≥ 2 usable seeds, else what is missing."""
        def one(m: str) -> str:
            lacking = self.lacking(m)
            lacks = (f"; seed{'s' if len(lacking) > 1 else ''} {', '.join(map(str, lacking))} "
                     f"lack{'s' if len(lacking) == 1 else ''} {self.inputs.metric} at "
                     f"{'/'.join(map(str, self.lengths))}") if lacking else ""
            return f"{m} ({self.seeds(m)} seed{'s' if self.seeds(m) != 1 else ''}{lacks})"
        short = [one(m) for m in methods if self.seeds(m) < 2]
        return f"needs ≥ 2 seeds of {', '.join(short)}" if short else None

    def scenes_differ(self, methods: Sequence[str]) -> Optional[str]:
        """None when the methods were scored on one split and scene set, else what each was."""
        scored = {m: self.inputs.scored_on[m] for m in methods if m in self.inputs.scored_on}
        if len(set(scored.values())) <= 1 and not any(" + " in v for v in scored.values()):
            return None
        return ("scored on different scenes: " + "; ".join(f"{m} {v}" for m, v in scored.items())
                + " (score them on one split: lengthbench eval --runs-dir SRC --split test --into DST)")

    def not_run(self, claim: str, quantity: str, methods: Sequence[str]) -> Optional["ClaimResult"]:
        """The row of a claim its records cannot test (``not run`` / ``too few seeds`` /
        ``not comparable``), or None."""
        why = self.missing(methods)
        if why is not None:
            absent = any(m not in self.inputs.groups for m in methods)
            return not_run(claim, quantity, why, NOT_RUN if absent else TOO_FEW)
        differ = self.scenes_differ(methods)
        return not_run(claim, quantity, differ, NOT_COMPARABLE) if differ else None

    def repeated(self, methods: Sequence[str]) -> str:
        """The note (``""`` when none) naming the methods two of whose seeds have identical values at
        every length the claim reads: one seed's evidence counted twice, so nothing is shown."""
        names = []
        for m in methods:
            rows = [tuple(r.metrics[n][self.inputs.metric] for n in self.lengths) for r in self._records(m)]
            if len(set(rows)) < len(rows):
                names.append(m)
        return (f"; {', '.join(names)}: two seeds with identical values (a copied record or a seed that changed "
                f"nothing?), so nothing is shown") if names else ""

    def judged(self, outcome: str, methods: Sequence[str]) -> tuple[str, str]:
        """``(verdict, note)``: ``outcome`` unless seeds repeat (then ``not shown`` and why)."""
        note = self.repeated(methods)
        return (NOT_SHOWN, note) if note else (outcome, "")


class Interval(NamedTuple):
    """An estimate, its interval at ``LEVEL`` and the two-sided p of the test against 0."""

    estimate: float
    low: float
    high: float
    p: float


def paired_interval(diffs: np.ndarray, level: float = LEVEL) -> Interval:
    """Mean of per-seed differences and its t interval (≥ 2 seeds; ``statistics.paired_t_test``)."""
    estimate, low, high, p, _ = paired_t_test(diffs, level)
    return Interval(estimate, low, high, p)


def welch_interval(a: np.ndarray, b: np.ndarray, level: float = LEVEL) -> Interval:
    """mean(a) − mean(b) and its Welch interval (≥ 2 seeds each)."""
    estimate, low, high, p, _ = welch_test(a, b, level)
    return Interval(estimate, low, high, p)


def verdict(low: float, high: float, threshold: float = 0.0) -> str:
    """``confirmed`` when the interval lies above ``threshold`` (every claim is phrased so that
    larger confirms), ``refuted`` below, ``not shown`` across it or when it has no width (no spread
    over the seeds: identical seeds are one seed's evidence)."""
    if not (math.isfinite(low) and math.isfinite(high)) or low == high:
        return NOT_SHOWN
    if low > threshold:
        return CONFIRMED
    if high < threshold:
        return REFUTED
    return NOT_SHOWN


def combined_decision(parts: Sequence[tuple[str, float]]) -> tuple[str, float]:
    """``(verdict, decision p)`` of a claim whose ``(verdict, p)`` parts must all hold: confirmed when
    every part is (p: the largest, an intersection-union test); refuted when k·(smallest refuting p)
    < 0.05 (Bonferroni over the k parts, as any one of them refutes; that is the p); else not shown."""
    if not parts:
        return NOT_SHOWN, math.nan
    refuting = [p for v, p in parts if v == REFUTED]
    if refuting:
        p = min(1.0, len(parts) * min(refuting))
        return (REFUTED if p < ALPHA else NOT_SHOWN), p
    return (CONFIRMED if all(v == CONFIRMED for v, _ in parts) else NOT_SHOWN), max(p for _, p in parts)


def decision_p(outcome: str, p: float) -> float:
    """``p``, unless the verdict was forced to ``not shown`` (identical seeds, an interval without
    width, no gap to close) where the test alone would have decided (p < 0.05): then NaN, so that a
    p below 0.05 always means a confirmed or refuted verdict."""
    return p if outcome in DECIDED or p >= ALPHA else math.nan


DECIDED = (CONFIRMED, REFUTED)
TESTED = (*DECIDED, NOT_SHOWN)


def with_holm(results: Sequence[ClaimResult]) -> list[ClaimResult]:
    """The results with ``p_holm`` set by Holm's step-down over the claims that were tested (verdict
    confirmed, refuted or not shown; a NaN decision p counts as 1: tested, nothing shown). Claims not
    run, with too few seeds or not comparable are not in the family."""
    tested = [i for i, r in enumerate(results) if r.verdict in TESTED]
    for i in tested:
        r = results[i]
        if r.verdict in DECIDED and not r.p_value < ALPHA:
            raise ValueError(f"claim {r.claim!r} is {r.verdict} with decision p {r.p_value}: a claim set must give "
                             f"each decided claim the p of its decision (below {ALPHA:.2f})")
    adjusted = holm_adjust([1.0 if math.isnan(results[i].p_value) else results[i].p_value for i in tested])
    out = list(results)
    for i, a in zip(tested, adjusted, strict=True):
        out[i] = replace(out[i], p_holm=float(a))
    return out


def spread_note(low: float, high: float) -> str:
    """What the detail adds when an interval has no width."""
    return "; no spread over the seeds (identical values), so nothing is shown" if low == high else ""


def metric_unit(metric: str) -> str:
    """``", m"`` for the displacement metrics (minADE, minFDE, brier-minFDE), ``""`` for a miss rate."""
    return "" if metric.upper().startswith("MR") else ", m"


def not_run(claim: str, quantity: str, why: str, verdict: str = NOT_RUN) -> ClaimResult:
    return ClaimResult(claim, quantity, math.nan, math.nan, math.nan, verdict, why)


def render_claims(results: Sequence[ClaimResult], fmt: str, caption: str) -> str:
    """Markdown (a caption, then one row per claim) or CSV, with Holm's adjustment over the claims
    tested (``with_holm``)."""
    results = with_holm(results)
    if fmt == "csv":
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["claim", "quantity", "estimate", "ci_low", "ci_high", "verdict", "p_value", "p_holm",
                         "detail"])
        for r in results:
            writer.writerow([r.claim, r.quantity, f"{r.estimate:.6g}", f"{r.low:.6g}", f"{r.high:.6g}", r.verdict,
                             f"{r.p_value:.6g}", f"{r.p_holm:.6g}", r.detail])
        return out.getvalue()

    def number(value: float) -> str:
        return "—" if not math.isfinite(value) else f"{value:+.3f}"

    def p_text(value: float) -> str:
        return "—" if not math.isfinite(value) else ("< 0.001" if value < 0.001 else f"{value:.3g}")

    lines = [f"**{caption}**", "",
             "| claim | quantity (> threshold confirms) | estimate | 95 % interval | verdict | p (Holm) | how |",
             "|:--|:--|--:|:-:|:-:|:-:|:--|"]
    for r in results:
        interval = "—" if not math.isfinite(r.low) else f"[{r.low:+.3f}, {r.high:+.3f}]"
        p = "—" if not math.isfinite(r.p_holm) else f"{p_text(r.p_value)} ({p_text(r.p_holm)})"
        lines.append(f"| {r.claim} | {r.quantity} | {number(r.estimate)} | {interval} | **{r.verdict}** | {p} "
                     f"| {r.detail} |")
    lines += ["", multiplicity_note(results)]
    return "\n".join(lines) + "\n"


def multiplicity_note(results: Sequence[ClaimResult]) -> str:
    """The line under a claims table: each verdict at its own level, and which hold after Holm."""
    one_sided = ALPHA / 2
    tested = [r for r in results if r.verdict in TESTED]
    decided = [r for r in tested if r.verdict in DECIDED]
    holding = [r for r in decided if r.p_holm < ALPHA]
    if not tested:
        return "No claim could be tested on these records."
    claims = f"{len(tested)} claim{'' if len(tested) == 1 else 's'} tested"
    held = (f"{len(holding)} of the {len(decided)} confirmed or refuted verdicts hold family-wise (Holm p < "
            f"{ALPHA:.2f})" if decided else "none was confirmed or refuted")
    return (f"Each verdict is at its own {LEVEL:.0%}: a claim that does not hold is confirmed with at most "
            f"{one_sided:.1%} chance, so across the {claims} at most {min(1.0, len(tested) * one_sided):.1%} "
            f"for at least one. p is the p of each verdict's decision (the two-sided test against 0; the "
            f"combination of its parts for a claim of several, whose interval is its first part's), (Holm) its "
            f"step-down adjustment over the {claims}: {held}.")
