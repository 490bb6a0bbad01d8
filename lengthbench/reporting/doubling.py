"""The doubling check: does twice the training budget still improve a method's models?

A preset counts as converged (issue #17, docs/benchmark.md "The doubling check") when training
the same method with twice the updates improves its error by less than a threshold (3 %) at the
decision length (the longest length scored by default: score the full history), **on the mean over
seeds** of each seed's own paired change (the mean of the per-seed ratios below, not the ratio of
the seed means). Each seed's pair is scored on the same scenes, so the change is paired scene by
scene:

    change_s = (mean(doubled_s) − mean(base_s)) / mean(base_s)      over the scenes both runs scored
    s.e._s   = sd(doubled_s − base_s) / sqrt(n) / mean(base_s)

(negative = the doubled run is better). The paired s.e. is about *those two trained models*
(how well the scenes pin their difference down); how much a retrained seed would move is what the
spread of ``change_s`` over seeds shows, so the verdict reads the mean over seeds, never one seed.

Inputs are run records with their per-sample files (``reporting.statistics``), typically the
copies ``lengthbench eval --split val --size N --into ROOT`` wrote for both budgets. The two budgets'
configs must be one config but for the budget (``preset.epochs`` / ``preset.updates``, and settings
that do not change training: ``BUDGET_FREE``), the doubled budget exactly twice the base, each seed
once per side, and both runs of a seed scored on the same scenes; anything else is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from lengthbench.core.errors import UserError
from lengthbench.engine.records import RunRecord
from lengthbench.reporting.statistics import PerSample, align_runs, per_sample_key, record_mismatch
from lengthbench.results import record_split

__all__ = ["DEFAULT_THRESHOLD", "PairChange", "DoublingCheck", "doubling_check", "render_doubling"]

DEFAULT_THRESHOLD = 0.03
BUDGET_KEYS = ("preset.epochs", "preset.updates")  # what a doubling changes
BUDGET_FREE = ("preset.checkpoint_every_steps", "preset.eval_batch_size")  # never change a trained model


@dataclass(frozen=True)
class PairChange:
    """One seed's base and doubled run at one length, over the scenes both scored."""

    seed: int
    obs_len: int
    base: float
    doubled: float
    n_scenarios: int
    se: float  # paired standard error of ``change`` (a fraction of ``base``)

    @property
    def change(self) -> float:
        """``(doubled − base) / base``: negative when doubling helped."""
        return (self.doubled - self.base) / self.base


@dataclass(frozen=True)
class DoublingCheck:
    """Every seed's pair at every length, and the verdict at ``decide_at``."""

    dataset: str
    method: str
    metric: str
    split: str
    threshold: float
    decide_at: int
    base_updates: int
    doubled_updates: int
    pairs: tuple[PairChange, ...]
    unpaired: tuple[int, ...] = ()  # seeds with a run at one budget only (left out)

    @property
    def lengths(self) -> list[int]:
        return sorted({p.obs_len for p in self.pairs})

    @property
    def seeds(self) -> list[int]:
        return sorted({p.seed for p in self.pairs})

    def changes(self, obs_len: int) -> np.ndarray:
        """``[seeds]`` each seed's relative change at ``obs_len``."""
        return np.array([p.change for p in self.pairs if p.obs_len == obs_len])

    def mean_change(self, obs_len: int) -> float:
        return float(self.changes(obs_len).mean())

    def seed_sd(self, obs_len: int) -> Optional[float]:
        """Standard deviation of the change over seeds (None with one seed)."""
        changes = self.changes(obs_len)
        return float(changes.std(ddof=1)) if changes.shape[0] > 1 else None

    @property
    def converged(self) -> bool:
        """Doubling improved the mean over seeds by less than ``threshold`` at ``decide_at``."""
        return self.mean_change(self.decide_at) > -self.threshold


def _deployed_updates(record: RunRecord) -> int:
    updates = record.training.get("target_updates")
    if updates is None:
        raise UserError(f"{record.location}: the record counts no training updates (written before schema 3, or a "
                        "method that trains nothing); the doubling check compares trained budgets")
    return int(updates)


def _flat(config: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_differences(base: RunRecord, doubled: RunRecord, budget: bool = True) -> list[str]:
    """``key: base value → doubled value`` for every config setting the two differ in besides the
    settings that do not change training (``BUDGET_FREE``) and, with ``budget``, the budget
    (``BUDGET_KEYS``)."""
    a, b = _flat(base.config or {}), _flat(doubled.config or {})
    skip = set(BUDGET_FREE) | (set(BUDGET_KEYS) if budget else set())
    return [f"{key}: {a.get(key, '(absent)')} → {b.get(key, '(absent)')}" for key in sorted(set(a) | set(b))
            if key not in skip and a.get(key) != b.get(key)]


def _by_seed(runs: Sequence[tuple[RunRecord, PerSample]], side: str) -> dict[int, tuple[RunRecord, PerSample]]:
    found: dict[int, tuple[RunRecord, PerSample]] = {}
    for record, values in runs:
        if record.seed in found:
            raise UserError(f"two {side} runs of seed {record.seed}: {found[record.seed][0].location} and "
                            f"{record.location}; name one config hash per budget")
        found[record.seed] = (record, values)
    return found


def _one_value(values: set, what: str, runs: Sequence[RunRecord]) -> object:
    if len(values) != 1:
        where = ", ".join(str(r.location) for r in runs)
        raise UserError(f"the runs differ in {what} ({', '.join(sorted(map(str, values)))}): {where}; "
                        f"compare one {what} at a time")
    return next(iter(values))


def doubling_check(base: Sequence[tuple[RunRecord, PerSample]], doubled: Sequence[tuple[RunRecord, PerSample]],
                   lengths: Sequence[int], metric: str = "minFDE_6", threshold: float = DEFAULT_THRESHOLD,
                   decide_at: Optional[int] = None) -> DoublingCheck:
    """Pair each base run with the doubled run of the same seed and measure the change per length.

    Args:
        base, doubled: ``(record, its per-sample values)`` per seed, one budget each.
        lengths: observation lengths to report; ``decide_at`` (default: the longest) must be one.

    Raises:
        UserError: naming the runs, when they are of different datasets, methods, scored splits or
            configs (besides the budget), when no seed has runs at both budgets (a seed with one is
            left out and listed in ``unpaired``), when a seed has two runs on one side, when the
            doubled budget is not twice the base, when a seed's two runs were scored on different
            scenes, or when a per-sample file does not hold (or does not match its record at) a
            length asked for.
    """
    if not base or not doubled:
        raise UserError("the doubling check needs runs of both budgets; found "
                        f"{len(base)} base and {len(doubled)} doubled run(s)")
    records = [r for r, _ in (*base, *doubled)]
    dataset = _one_value({r.dataset for r in records}, "dataset", records)
    method = _one_value({r.method for r in records}, "method", records)
    split = _one_value({record_split(r) for r in records}, "scored split", records)
    base_updates = _one_value({_deployed_updates(r) for r, _ in base}, "base updates", [r for r, _ in base])
    doubled_updates = _one_value({_deployed_updates(r) for r, _ in doubled}, "doubled updates",
                                 [r for r, _ in doubled])
    if doubled_updates <= base_updates:
        raise UserError(f"the doubled runs trained {doubled_updates} updates, the base runs {base_updates}: "
                        "pass the shorter budget as --base")
    if doubled_updates != 2 * base_updates:
        raise UserError(f"the doubled runs trained {doubled_updates} updates, {doubled_updates / base_updates:g}× "
                        f"the base runs' {base_updates}: the check compares U with exactly 2U")
    by_seed, partner = _by_seed(base, "base"), _by_seed(doubled, "doubled")
    differences = config_differences(base[0][0], doubled[0][0])
    if differences:
        raise UserError(f"{base[0][0].location} and {doubled[0][0].location} differ in more than the budget ("
                        + "; ".join(differences) + "): a doubling check changes the budget only")
    for side in (base, doubled):
        for record, _ in side[1:]:
            if config_differences(side[0][0], record, budget=False):
                raise UserError(f"{side[0][0].location} and {record.location} are one budget's runs of different "
                                "configs; name one config hash per budget")
    paired = sorted(set(by_seed) & set(partner))
    if not paired:
        raise UserError(f"seeds {sorted(by_seed)} at the base budget but {sorted(partner)} at the doubled one; "
                        "no seed has runs at both budgets")
    unpaired = tuple(sorted(set(by_seed) ^ set(partner)))
    lengths = sorted({int(n) for n in lengths})
    decide_at = lengths[-1] if decide_at is None else int(decide_at)
    if decide_at not in lengths:
        raise UserError(f"--decide-at {decide_at} is not among the lengths {lengths}")
    pairs = []
    for seed in paired:
        for obs_len in lengths:
            key = per_sample_key(obs_len, metric)
            runs = []
            for record, values in (by_seed[seed], partner[seed]):
                mean = record.metrics.get(obs_len, {})
                if metric not in mean:
                    raise UserError(f"{record.location}: no {metric} at {obs_len} steps; score the run at that "
                                    "length (lengthbench eval --lengths ...)")
                reason = record_mismatch(values, key, mean[metric], mean.get("count"))
                if reason:
                    raise UserError(f"{values.path or record.location}: {reason}")
                runs.append(values)
            common, aligned, counts = align_runs(runs, key)
            if aligned.shape[1] < 2 or any(count != common.shape[0] for count in counts):
                raise UserError(f"seed {seed}: its runs scored {counts[0]} and {counts[1]} scenes, {common.shape[0]} "
                                f"of them in common ({by_seed[seed][0].location}, {partner[seed][0].location}); "
                                "score both on the same scenes (lengthbench eval --split S --size N --into ROOT)")
            diff = aligned[1] - aligned[0]
            base_mean = float(aligned[0].mean())
            if base_mean == 0:
                raise UserError(f"seed {seed}: the base run's mean {metric} at {obs_len} steps is 0, so a relative "
                                "change is undefined; use a displacement metric")
            se = float(diff.std(ddof=1)) / math.sqrt(diff.shape[0]) / base_mean
            pairs.append(PairChange(seed=seed, obs_len=obs_len, base=base_mean, doubled=float(aligned[1].mean()),
                                    n_scenarios=int(diff.shape[0]), se=se))
    return DoublingCheck(dataset=str(dataset), method=str(method), metric=metric, split=str(split),
                         threshold=float(threshold), decide_at=decide_at, base_updates=int(base_updates),
                         doubled_updates=int(doubled_updates), pairs=tuple(pairs), unpaired=unpaired)


def _percent(value: float) -> str:
    return f"{100.0 * value:+.1f} %"


def render_doubling(check: DoublingCheck) -> str:
    """A markdown table (one row per seed × length, then the mean over seeds) and the verdict."""
    lines = [f"Doubling check: {check.method} on {check.dataset}, {check.metric} on {check.split}, "
             f"U = {check.base_updates:,} against 2U = {check.doubled_updates:,} updates", "",
             "| seed | length | U | 2U | change (paired s.e.) | scenes |", "|--:|--:|--:|--:|--:|--:|"]
    for p in sorted(check.pairs, key=lambda p: (p.obs_len, p.seed)):
        lines.append(f"| {p.seed} | {p.obs_len} | {p.base:.4f} | {p.doubled:.4f} | {_percent(p.change)} "
                     f"({100.0 * p.se:.1f} %) | {p.n_scenarios:,} |")
    for obs_len in check.lengths:
        sd = check.seed_sd(obs_len)
        spread = f" ± {100.0 * sd:.1f} % (sd over seeds)" if sd is not None else " (one seed)"
        lines.append(f"| mean | {obs_len} | | | **{_percent(check.mean_change(obs_len))}**{spread} | |")
    change = check.mean_change(check.decide_at)
    verdict = "converged" if check.converged else "not converged"
    lines += ["", f"At {check.decide_at} steps doubling changed the mean over {len(check.seeds)} seed(s) by "
                  f"{_percent(change)}: **{verdict}** (the rule: an improvement below {100.0 * check.threshold:g} %)."]
    if change > check.threshold:
        lines.append(f"The doubled runs are worse by {_percent(change)}: converged by the rule, but a longer schedule "
                     "that ends worse is worth a look (overfitting, or a run that went wrong).")
    if check.unpaired:
        lines.append(f"Left out, a run at one budget only: seed(s) {', '.join(map(str, check.unpaired))}.")
    if len(check.seeds) < 2:
        lines.append("One seed: the verdict cannot see how much a retrained seed would move; run a second seed.")
    return "\n".join(lines) + "\n"
