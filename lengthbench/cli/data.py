"""``lengthbench data sim | prepare | stats``: the data subcommands of the CLI.

``add_parser`` adds the ``data`` command; ``add_data_commands(subparsers)`` adds them to the
``data`` command's subparsers; each sets
``func`` to a ``(args) -> int`` function. User mistakes raise ``UserError`` (the CLI prints
``error: ...`` and exits 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lengthbench.cli.options import non_negative_int, positive_int

__all__ = ["add_parser", "add_data_commands", "cmd_sim", "cmd_prepare", "cmd_stats"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="generate, prepare and describe datasets",
                          description="Generate procedural scenes, prepare feature caches, print dataset statistics.")
    data_sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    data_sub.required = True
    add_data_commands(data_sub)


def add_data_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sim``, ``prepare`` and ``stats`` to the ``data`` command's subparsers."""
    sim = subparsers.add_parser("sim", help="write procedural scenes in the AV2 or AV1 file format",
                                description="Generate procedural scenes and write them as AV2 or AV1 files.")
    sim.add_argument("--out", required=True, type=Path, help="output folder (the dataset root)")
    sim.add_argument("--format", choices=("av2", "av1"), default="av2", help="file format (default av2)")
    sim.add_argument("--count", type=positive_int, required=True, help="number of scenes")
    sim.add_argument("--seed", type=non_negative_int, default=0, help="generator seed (default 0)")
    sim.add_argument("--split", default="train", help="split folder to write (default train)")
    sim.set_defaults(func=cmd_sim)

    prep = subparsers.add_parser("prepare", help="build the feature cache of a split",
                                 description="Extract Samples of a split into the canonical cache (full history).")
    prep.add_argument("--dataset", required=True, help="dataset name (see `lengthbench list`)")
    prep.add_argument("--split", required=True, help="split name (train, val, test)")
    prep.add_argument("--data-root", default=None, help="root of a real dataset (or LENGTHBENCH_AV2_ROOT / _AV1_ROOT)")
    prep.add_argument("--cache-dir", default=None,
                      help="cache root (or LENGTHBENCH_CACHE; default ~/.cache/lengthbench)")
    prep.add_argument("--workers", type=positive_int, default=1, help="processes (default 1)")
    prep.add_argument("--shard", default=None, metavar="i/N",
                      help="prepare only slice i of N (every N-th source from i)")
    prep.add_argument("--windows", choices=("end", "all-ends"), default="end",
                      help="end: one window ending at t_obs; all-ends: windows ending at each protocol length")
    prep.add_argument("--size", type=positive_int, default=None, help="first N scenes only (sim: default split size)")
    prep.set_defaults(func=cmd_prepare)

    stats = subparsers.add_parser("stats", help="print statistics of a split beside the real AV2 sample",
                                  description="Speeds, accelerations, track lengths, agents, lanes and types.")
    stats.add_argument("--dataset", required=True, help="dataset name")
    stats.add_argument("--split", default="val", help="split name (default val)")
    stats.add_argument("--data-root", default=None, help="root of a real dataset")
    stats.add_argument("--size", type=positive_int, default=None, help="scenes to read (default 200)")
    stats.set_defaults(func=cmd_stats)


def cmd_sim(args: argparse.Namespace) -> int:
    from lengthbench.data.sim import write_sim_dataset

    write_sim_dataset(args.out, args.format, args.count, args.seed, args.split)
    print(f"wrote {args.count} {args.format} scenes (split {args.split}, seed {args.seed}) under {args.out}")
    return 0


def cmd_prepare(args: argparse.Namespace) -> int:
    from lengthbench.data.cache import parse_shard, prepare_split

    shard = parse_shard(args.shard)  # a bad value fails before any work
    prepare_split(args.dataset, args.split, data_root=args.data_root, cache_dir=args.cache_dir,
                  workers=args.workers, shard=shard, windows=args.windows, size=args.size)
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from lengthbench.data.stats import dataset_stats

    print(dataset_stats(args.dataset, args.split, data_root=args.data_root, size=args.size))
    return 0
