"""A run's numbers beside the published leaderboard rows of the same setup.

The repository's ``leaderboards/<dataset>/compare.csv`` (written by ``lengthbench tables``) holds,
per method, config hash and observation length, the mean and std over seeds of every metric; a
subfolder's ``compare.csv`` (``leaderboards/sim-av2/quick/``: the README demo's own preset, three
seeds of Ori) is read too, so a run finds the rows of its own config wherever they were published.
``lengthbench run`` ends by printing its own per-length minADE_6 / minFDE_6 beside the rows of
the same method and **config hash** (same preset, budget, model, data — any seed) and how far it
is from their mean, in metres and in the leaderboard's seed standard deviations; the rows of one
file only: the first that has the hash and was scored on the run's own split and sample count (its
``scored_on`` column), else the first that has the hash, with a note that its scenes differ (the
dataset's own board, then its subfolders, sorted). A
run of another setup is shown beside the method's one published setup, flagged as such; with
several published setups, beside none.

``LENGTHBENCH_LEADERBOARDS`` points at another leaderboards folder (default: the one beside the
package, present in a clone).
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Optional

from lengthbench.results import scored_on

__all__ = ["leaderboards_dir", "leaderboard_files", "published_rows", "format_beside_published"]

_METRICS = ("minADE_6", "minFDE_6")


def leaderboards_dir() -> Path:
    override = os.environ.get("LENGTHBENCH_LEADERBOARDS")
    return Path(override) if override else Path(__file__).resolve().parents[2] / "leaderboards"


def leaderboard_files(dataset: str) -> list[Path]:
    """``compare.csv`` of ``dataset``'s leaderboard folder, then of its subfolders (sorted)."""
    folder = leaderboards_dir() / dataset
    return [path for path in [folder / "compare.csv", *sorted(folder.glob("*/compare.csv"))] if path.is_file()]


def published_rows(dataset: str, method: str) -> list[dict[str, str]]:
    """The compare rows of ``method`` on ``dataset`` in every leaderboard file of the dataset (empty
    when there is none); each row's ``_file`` is the file it came from."""
    rows = []
    for path in leaderboard_files(dataset):
        try:
            with path.open(newline="") as handle:
                rows += [{**row, "_file": str(path)} for row in csv.DictReader(handle) if row.get("method") == method]
        except (OSError, csv.Error):
            continue
    return rows


def _number(text: Optional[str]) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def format_beside_published(record) -> str:
    """Lines comparing ``record``'s per-length minADE_6 / minFDE_6 with the published row of its
    method and config hash, or one line saying why there is none."""
    rows = published_rows(record.dataset, record.method)
    if not rows:
        return (f"published leaderboard: no {record.method} row in the compare.csv files of "
                f"{leaderboards_dir() / record.dataset}")
    same = [row for row in rows if row.get("config_hash") == record.config_hash]
    if same:
        setup = f"same config {record.config_hash}"
    else:  # another setup (preset, budget, model): shown, but the difference is not the seed's alone
        hashes = sorted({row.get("config_hash", "?") for row in rows})
        if len(hashes) > 1:
            return (f"published leaderboard: {leaderboards_dir() / record.dataset} has {record.method} for configs "
                    f"{', '.join(hashes)}, not this run's {record.config_hash}: no row of the same setup to "
                    "compare with")
        same = rows
        setup = (f"config {hashes[0]}, ANOTHER SETUP than this run's {record.config_hash} (preset, budget or "
                 "model differ; the difference is mostly the setup's)")
    run_scored = scored_on([record])  # the same function wrote the boards' scored_on column
    files = list(dict.fromkeys(row["_file"] for row in same))
    # a board scored on the run's own split and sample count first: the same config scored on other scenes
    # (the benchmark's test-split board beside a run scored on val) differs by more than its seeds
    where = next((f for f in files if any(r.get("scored_on") == run_scored for r in same if r["_file"] == f)),
                 files[0])
    same = [row for row in same if row["_file"] == where]  # one file's rows: its means and its seeds
    table = {(int(row["obs_len"]), row.get("metric", "")): row for row in same if row.get("obs_len", "").isdigit()}
    seeds = sorted({row.get("n_seeds", "?") for row in same})
    theirs = sorted({row.get("scored_on") or "" for row in same})
    lines = [f"beside the published leaderboard ({where}, {setup}; mean ± std over {'/'.join(seeds)} seed(s)):"]
    if theirs != [run_scored]:
        scored = " + ".join(t for t in theirs if t) or "a split the file does not record"
        if "" in theirs or "not recorded" in run_scored:
            lines.append(f"  NOTE: the published rows are scored on {scored}, this run on {run_scored}: whether "
                         "they are the same scenes is not recorded")
        else:
            lines.append(f"  NOTE: the published rows are scored on {scored}, this run on {run_scored}: other "
                         "scenes, so the difference is not the seed's alone")
    lines.append("  obs_len  metric     this run   published          difference")
    for length in sorted(record.metrics):
        for metric in _METRICS:
            row = table.get((int(length), metric))
            mine = record.metrics[length].get(metric, math.nan)
            if row is None:
                lines.append(f"  {length:>7}  {metric:<9} {mine:>9.3f}   (no published value)")
                continue
            mean, std = _number(row.get("mean")), _number(row.get("std"))
            spread = f" ± {std:.3f}" if math.isfinite(std) else "        "
            diff = mine - mean
            scaled = f" = {diff / std:+.1f} std" if math.isfinite(std) and std > 0 else ""
            relative = f" ({100 * diff / mean:+.1f} %)" if mean else ""
            lines.append(f"  {length:>7}  {metric:<9} {mine:>9.3f}   {mean:>7.3f}{spread}   {diff:+.3f} m"
                         f"{relative}{scaled}")
    return "\n".join(lines)
