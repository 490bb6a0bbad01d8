"""How much of a probe's length gap each generator mechanism makes, from probe records.

A probe record (``run.run_probe``) holds the per-seed FDE of each probe at each length. Given the
record of the built-in data as generated (``base``) and records of the same probe with
mechanisms switched off (``--sim-off M``), the **share** of M is how much of the base gap goes
when M is off::

    gap(r)  = (mean FDE@shortest − mean FDE@full) / mean FDE@full      (means over r's seeds)
    share_M = 1 − gap(off M) / gap(base)

Shares need not add up to 1 (mechanisms interact; switching one off can make the scenes less
predictable at every length and the gap larger, a negative share). Their uncertainty comes from
the probe's seeds: a 95 % percentile bootstrap that resamples each record's seeds with
replacement, independently per record (the two lengths of one seed are resampled together; seeds
of different records share only a number, their data differ). The intervals cover that seed
noise only, not the sampling of the val scenes.

``verdict`` compares the share with a threshold t (the generator issue's "no single mechanism
gives more than a third of the gap") without dividing by a resampled base gap that may be near
zero: share > t exactly when ``(1 − t)·gap(base) − gap(off) > 0``, so the verdict is ``above``
when that difference's interval lies above zero, ``below`` when it lies below, else
``undecided``; a record with fewer than ``MIN_SEEDS`` seeds gets ``too few seeds``. The share's own
interval is left undefined when more than 2.5 % of the base draws are not positive.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from lengthbench.core.errors import UserError

__all__ = ["ShareRow", "load_probe_record", "mechanism_shares", "format_shares"]

BOOTSTRAP_ROUNDS = 10_000
BOOTSTRAP_SEED = 0
MIN_SEEDS = 3  # fewer seeds: the bootstrap interval is little more than the range of the values


@dataclass(frozen=True)
class ShareRow:
    """One record's gap and, for an ablation, its share of the base gap (fractions, not percent).

    ``gap``/``gap_ci``: the gap of means and its 95 % interval, in percent. ``share``/``share_ci``:
    None for the base row; ``share_ci`` also None when the base gap's draws are too often not
    positive for a ratio to mean anything. ``verdict``: ``below`` / ``above`` / ``undecided`` /
    ``too few seeds`` (module docstring); None for the base row.
    """

    label: str
    seeds: int
    gap: float
    gap_ci: tuple[float, float]
    share: float | None = None
    share_ci: tuple[float, float] | None = None
    verdict: str | None = None


def load_probe_record(path: str | Path) -> dict:
    """A probe record from ``path``; a one-line ``UserError`` if it is missing, not JSON or not a probe record."""
    from lengthbench.data.probe.run import RECORD_SCHEMA

    try:
        record = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: no such probe record") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise UserError(f"{path}: not a readable probe record ({error}); rerun the probe that wrote it") from None
    if not isinstance(record, dict) or record.get("schema") != RECORD_SCHEMA:
        found = record.get("schema") if isinstance(record, dict) else type(record).__name__
        raise UserError(f"{path}: not a probe record (schema {found!r}, expected {RECORD_SCHEMA!r})")
    return record


def _probe_fdes(record: dict, probe: str, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed FDE at the shortest and the full length: two arrays ``[seeds]``."""
    rows = [row for row in record.get("probes", []) if row.get("name") == probe]
    if not rows:
        names = ", ".join(row.get("name", "?") for row in record.get("probes", []))
        raise UserError(f"{source}: no probe {probe!r} in this record (it has: {names or 'none'})")
    try:
        lengths = rows[0]["per_length"]
        short, full = str(record["shortest_length"]), str(record["full_length"])
        values = (np.asarray(lengths[short]["fde"]["per_seed"], dtype=np.float64),
                  np.asarray(lengths[full]["fde"]["per_seed"], dtype=np.float64))
    except (KeyError, TypeError, ValueError) as error:
        raise UserError(f"{source}: probe {probe!r} has no per-seed FDE at its shortest and full lengths "
                        f"({error!r}); rerun the probe that wrote it") from None
    if values[0].size == 0 or values[0].shape != values[1].shape:
        raise UserError(f"{source}: probe {probe!r} has {values[0].size} and {values[1].size} per-seed values at its "
                        "two lengths; rerun the probe that wrote it")
    return values


def _gap(short: np.ndarray, full: np.ndarray) -> np.ndarray:
    """Gap of means in percent; inputs ``[..., seeds]``, output ``[...]``."""
    return 100.0 * (short.mean(axis=-1) - full.mean(axis=-1)) / full.mean(axis=-1)


def _bootstrap_gaps(short: np.ndarray, full: np.ndarray, rng: np.random.Generator, rounds: int) -> np.ndarray:
    """``[rounds]`` gaps, each from the record's seeds drawn with replacement (lengths kept together)."""
    pick = rng.integers(0, short.size, size=(rounds, short.size))
    return _gap(short[pick], full[pick])


def _rng(label: str) -> np.random.Generator:
    """The bootstrap's generator for one record, from its label: the same numbers whatever the
    order or company the records are given in."""
    return np.random.default_rng([BOOTSTRAP_SEED, zlib.crc32(label.encode())])


def _interval(values: np.ndarray) -> tuple[float, float]:
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)


# Settings that may differ between the records of one comparison: what is switched off, and the seeds.
_FREE_SETTINGS = frozenset({"sim_off", "seeds"})


def _scenes(record: dict, split: str) -> dict:
    """Which scenes a record's split holds: kind, generator seed and count. A cached split names
    them under ``sources``; a split generated with mechanisms off names them directly."""
    data = record.get("data", {}).get(split, {})
    sources = data.get("sources") or data
    return {key: sources.get(key) for key in ("kind", "seed", "count")}


def _same_setup(base: dict, other: dict, source: str, base_source: str) -> None:
    """Every probe setting but ``sim_off`` and ``seeds`` equal, and the same scenes' seeds and counts."""
    keys = (set(base["settings"]) | set(other["settings"])) - _FREE_SETTINGS
    for key in sorted(keys):
        if base["settings"].get(key) != other["settings"].get(key):
            raise UserError(f"{source}: probe setting {key} {other['settings'].get(key)!r} differs from "
                            f"{base_source}'s {base['settings'].get(key)!r}; rerun it with {base_source}'s settings")
    for split in ("train", "val"):
        mine, theirs = _scenes(other, split), _scenes(base, split)
        if mine != theirs:
            raise UserError(f"{source}: its {split} scenes {mine} are not {base_source}'s {theirs}; rerun it on "
                            "the same split")


def mechanism_shares(base: dict, ablations: Sequence[dict], probe: str = "mlp", threshold: float = 1 / 3,
                     sources: Sequence[str] | None = None, rounds: int = BOOTSTRAP_ROUNDS) -> list[ShareRow]:
    """The base record's gap and each ablation's gap and share of it, with 95 % bootstrap intervals.

    Args:
        base: a probe record without ``sim_off``.
        ablations: records of the same setup (dataset, lengths, sizes) with mechanisms off.
        probe: the probe row (``mlp``, ``ridge``; deterministic rows have one value and a zero-width interval).
        threshold: the share the verdict compares the interval with.
        sources: names of the records for messages (default ``record 0``, ``record 1``, …; base first).
    """
    names = list(sources) if sources is not None else [f"record {i}" for i in range(len(ablations) + 1)]
    if base["settings"].get("sim_off"):
        raise UserError(f"{names[0]}: the base record has mechanisms off ({', '.join(base['settings']['sim_off'])});"
                        " give the record of the data as generated first")
    base_short, base_full = _probe_fdes(base, probe, names[0])
    base_gap = float(_gap(base_short, base_full))
    if not base_gap > 0:
        raise UserError(f"{names[0]}: the base gap is {base_gap:+.2f} %; a share of a gap that is not positive "
                        "means nothing (more --train-size lets a probe use older history; see docs/probe.md)")
    base_draws = _bootstrap_gaps(base_short, base_full, _rng("as generated"), rounds)
    ratio_defined = float(np.mean(base_draws <= 0)) <= 0.025
    rows = [ShareRow("as generated", base_short.size, base_gap, _interval(base_draws))]
    for record, source in zip(ablations, names[1:]):
        off = record["settings"].get("sim_off") or []
        if not off:
            raise UserError(f"{source}: this record has no mechanism off; give it as the base (first) record")
        _same_setup(base, record, source, names[0])
        short, full = _probe_fdes(record, probe, source)
        gap = float(_gap(short, full))
        draws = _bootstrap_gaps(short, full, _rng(",".join(sorted(off))), rounds)
        share_ci = None
        if ratio_defined:
            with np.errstate(divide="ignore", invalid="ignore"):
                share_ci = _interval(1.0 - draws / base_draws)
        low, high = _interval((1.0 - threshold) * base_draws - draws)  # > 0 exactly where share > threshold
        if min(short.size, base_short.size) < MIN_SEEDS:
            verdict = "too few seeds"
        else:
            verdict = "above" if low > 0 else "below" if high < 0 else "undecided"
        rows.append(ShareRow("off: " + ", ".join(off), short.size, gap, _interval(draws),
                             1.0 - gap / base_gap, share_ci, verdict))
    return rows


def format_shares(rows: Sequence[ShareRow], threshold: float = 1 / 3) -> str:
    """A table: record, seeds, gap [95 % CI], share [95 % CI], verdict against ``threshold``."""
    from tabulate import tabulate

    table = []
    for row in rows:
        gap = f"{row.gap:+.1f} % [{row.gap_ci[0]:+.1f}, {row.gap_ci[1]:+.1f}]"
        if row.share is None:
            share = "—"
        elif row.share_ci is None:
            share = f"{row.share:+.2f} [undefined: base gap draws ≤ 0]"
        else:
            share = f"{row.share:+.2f} [{row.share_ci[0]:+.2f}, {row.share_ci[1]:+.2f}]"
        table.append([row.label, row.seeds, gap, share, row.verdict or "—"])
    return tabulate(table, headers=["scenes", "seeds", "gap [95 % CI]", "share of the base gap [95 % CI]",
                                    f"vs {threshold:.2f}"], disable_numparse=True)
