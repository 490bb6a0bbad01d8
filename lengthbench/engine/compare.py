"""``lengthbench compare``: train or reuse every dataset × method × seed, then the comparison table.

Each run goes through ``lengthbench.engine.runner.run_method``, which reuses a complete record with the
same config hash and seed, so re-running ``compare`` trains nothing it already has. The table is
built from exactly the records this call produced or reused (every length they were evaluated
at), never from other records in the store. Progress lines go to stderr, the table to stdout.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Mapping, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.protocol import parse_lengths
from lengthbench.core.registry import DATASETS, METHODS
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.engine.runner import RunSpec, run_method
from lengthbench.reporting.tables.kinds import DEFAULT_METRICS, build_compare, group_records, parse_metrics, write_tables
from lengthbench.reporting.tables.model import Table

__all__ = ["parse_names", "parse_seeds", "compare_specs", "run_compare", "compare_table", "requested_lengths", "compare_from_args"]


def parse_names(text: str, flag: str) -> list[str]:
    """``"ori, it,tapd"`` → ``["ori", "it", "tapd"]`` (order kept, duplicates dropped)."""
    names = list(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    if not names:
        raise UserError(f"{flag}: name at least one, comma-separated")
    return names


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` → ``[0, 1, 2]``."""
    try:
        return [int(x) for x in parse_names(text, "--seeds")]
    except ValueError:
        raise UserError(f"--seeds {text}: write whole numbers separated by commas, e.g. 0,1,2") from None


def compare_specs(args: argparse.Namespace) -> list[RunSpec]:
    """One RunSpec per dataset × method × seed (names checked first, so a typo trains nothing)."""
    methods = parse_names(args.methods, "--methods")
    datasets = parse_names(args.dataset, "--dataset")
    seeds = parse_seeds(args.seeds)
    for name in methods:
        METHODS.get(name)  # an unknown name raises the registry's "did you mean" error
    for name in datasets:
        DATASETS.get(name)
    return [RunSpec(method=method, dataset=dataset, seed=seed, preset=args.preset, backbone=args.backbone,
                    data_root=args.data_root, cache_dir=args.cache_dir, runs_dir=args.runs_dir,
                    lengths=args.lengths, train_lengths=args.train_lengths, windows=args.windows,
                    set_options=list(args.set), device=args.device, workers=args.workers, resume=args.resume)
            for dataset in datasets for method in methods for seed in seeds]


def run_compare(specs: Sequence[RunSpec], log: Callable[[str], None]) -> list[RunRecord]:
    """``run_method`` for each spec (reusing records by config hash); the records in spec order."""
    records = []
    for number, spec in enumerate(specs, 1):
        log(f"[{number}/{len(specs)}] {spec.method} on {spec.dataset}, seed {spec.seed}")
        records.append(run_method(spec, log=log))
    return records


def requested_lengths(datasets: Sequence[str], text: Optional[str]) -> dict[str, tuple[int, ...]]:
    """``{dataset: the lengths --lengths names (default: the protocol's)}``."""
    lengths = {}
    for name in datasets:
        protocol = DATASETS.get(name).protocol
        try:
            lengths[name] = tuple(parse_lengths(text, protocol)) if text else tuple(protocol.lengths)
        except ValueError as error:
            raise UserError(str(error)) from None
    return lengths


def compare_table(records: Sequence[RunRecord], runs_dir: Optional[str] = None,
                  metrics: tuple[str, ...] = DEFAULT_METRICS,
                  lengths: Optional[Mapping[str, Sequence[int]]] = None) -> Table:
    """The compare table of exactly ``records`` (every length they hold, or those of ``lengths[dataset]``)."""
    groups = group_records(records, ResultStore(runs_dir))
    return build_compare(groups, metrics, all_lengths=True, select_default=False, lengths=lengths)


def _log(text: str) -> None:
    print(text, file=sys.stderr)


def compare_from_args(args: argparse.Namespace) -> int:
    """``lengthbench compare``: run or reuse, then print the table in ``--format``."""
    specs = compare_specs(args)
    lengths = requested_lengths(list(dict.fromkeys(s.dataset for s in specs)), args.lengths)
    metrics = parse_metrics(args.metric) if args.metric else DEFAULT_METRICS
    records = run_compare(specs, log=_log)
    for path in write_tables([compare_table(records, args.runs_dir, metrics=metrics, lengths=lengths)], args.format,
                             args.out):
        _log(f"wrote {path}")
    return 0
