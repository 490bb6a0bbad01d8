"""``lengthbench tables``: the paper's tables from run records only (never trains)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lengthbench.cli.options import add_setup_filters

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("tables", help="write the paper's tables from run records (never trains)",
                            description="Render tables from run records only. Kinds: every registered table kind "
                                        "(compare, fixed-length, plugplay, efficiency, and TaPD's ablation, "
                                        "combination, backfill), or all.")
    parser.add_argument("--dataset", default=None, help="only these datasets, comma-separated (default: all)")
    parser.add_argument("--kind", default="compare", help="a table kind or 'all' (default compare)")
    parser.add_argument("--format", default="md",
                        help="md, tex or csv, or several comma-separated (md,tex,csv: one command writes a whole "
                             "leaderboard folder; default md)")
    parser.add_argument("--metric", default="minADE_6,minFDE_6", help="cell metric(s), comma-separated")
    parser.add_argument("--out", default=None, help="folder to write tables into (default: print)")
    add_setup_filters(parser)
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.registry import DATASETS, load_plugins
    from lengthbench.engine.records import ResultStore
    from lengthbench.reporting.tables.kinds import make_tables, table_kind
    from lengthbench.reporting.tables.rows import parse_metrics

    datasets = [x.strip() for x in args.dataset.split(",") if x.strip()] if args.dataset else None
    load_plugins()
    for name in datasets or ():
        DATASETS.get(name)  # an unknown name is the registry's error, naming the known ones
    kinds = None if args.kind == "all" else (table_kind(args.kind) and (args.kind,))
    formats = tuple(dict.fromkeys(x.strip() for x in args.format.split(",") if x.strip()))
    invocation = ["tables"]  # as options, from the parsed arguments, so it is true however it was called
    for key in ("dataset", "kind", "format", "metric", "preset", "budget", "runs_dir", "out"):
        value = ",".join(formats) if key == "format" else getattr(args, key, None)
        if value not in (None, ""):
            invocation += [f"--{key.replace('_', '-')}", str(value)]
    make_tables(ResultStore(args.runs_dir), kinds, datasets, parse_metrics(args.metric), formats,
                None if args.out is None else Path(args.out), invocation, preset=args.preset,
                budget=args.budget)
    return 0
