"""``lengthbench plot``: error-versus-length curves, gaps to the full length, qualitative scenes."""

from __future__ import annotations

import argparse
from pathlib import Path

from lengthbench.cli.options import add_setup_filters, positive_int

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plot", help="error-versus-length plots and qualitative figures",
                            description="Plot minADE/minFDE versus observation length, gaps, and scenes; titles name "
                                        "the runs' preset, budget and seeds, and a method with runs of several "
                                        "setups gets a curve per setup (--preset/--budget keep one). "
                                        "The length curves also run through the lengths of the eval sets "
                                        "`lengthbench eval --lengths` stored beside the records.")
    parser.add_argument("--kind", choices=("length", "gap", "scene", "all"), default="all",
                        help="length: error versus length (records and stored eval sets); gap; scene; all (default)")
    parser.add_argument("--dataset", default="sim-av2")
    parser.add_argument("--methods", default=None, help="comma-separated (default: every method with records)")
    parser.add_argument("--out", default="plots", help="output folder (default plots)")
    parser.add_argument("--obs-len", type=positive_int, default=None,
                        help="observed steps in the scene figure (default: the shortest length)")
    parser.add_argument("--scenes", type=positive_int, default=4,
                        help="validation scenes in the scene figure (default 4)")
    parser.add_argument("--data-root", default=None, help="root of a real dataset")
    parser.add_argument("--cache-dir", default=None, help="feature cache folder")
    add_setup_filters(parser)
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.registry import DATASETS, load_plugins
    from lengthbench.engine.records import ResultStore
    from lengthbench.reporting.plots import write_plots

    load_plugins()
    DATASETS.get(args.dataset)  # an unknown name is the registry's error, naming the known ones
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    write_plots(ResultStore(args.runs_dir), args.dataset, methods, Path(args.out),
                None if args.kind == "all" else (args.kind,), args.obs_len, args.scenes, args.data_root, args.cache_dir,
                preset=args.preset, budget=args.budget)
    return 0
