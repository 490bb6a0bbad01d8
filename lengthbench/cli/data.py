"""``lengthbench data sim | prepare | stats | probe | shares``: the data subcommands of the CLI.

``add_parser`` adds the ``data`` command; ``add_data_commands(subparsers)`` adds them to the
``data`` command's subparsers; each sets
``func`` to a ``(args) -> int`` function. User mistakes raise ``UserError`` (the CLI prints
``error: ...`` and exits 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lengthbench.cli.options import non_negative_int, positive_int

__all__ = ["add_parser", "add_data_commands", "cmd_sim", "cmd_prepare", "cmd_stats", "cmd_probe", "cmd_shares"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="generate, prepare and describe datasets",
                          description="Generate procedural scenes, prepare feature caches, print dataset statistics, "
                                      "probe how much history matters.")
    data_sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    data_sub.required = True
    add_data_commands(data_sub)


def add_data_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sim``, ``prepare``, ``stats``, ``probe`` and ``shares`` to the ``data`` command's subparsers."""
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

    probe = subparsers.add_parser("probe", help="how much does history matter? FDE of simple probes per length",
                                  description="Fit ridge regression and a small MLP on the focal agent's own history "
                                              "truncated to each observation length (train split), score FDE/ADE "
                                              "on val, print the table and the gap between the shortest and the "
                                              "full length, and write a JSON record (docs/probe.md).")
    probe.add_argument("--dataset", required=True, help="dataset name (see `lengthbench list`)")
    probe.add_argument("--data-root", default=None, help="root of a real dataset (or LENGTHBENCH_AV2_ROOT / _AV1_ROOT)")
    probe.add_argument("--cache-dir", default=None,
                       help="cache root (or LENGTHBENCH_CACHE; default ~/.cache/lengthbench)")
    probe.add_argument("--train-size", type=positive_int, default=None,
                       help="first N train scenes (default: the dataset's split size; real data: all)")
    probe.add_argument("--val-size", type=positive_int, default=None,
                       help="first N val scenes (default: the dataset's split size; real data: all)")
    probe.add_argument("--lengths", default=None,
                       help="observation lengths, e.g. 10,20,30 or 1-50 (default: the protocol's; the full one is "
                            "always added)")
    probe.add_argument("--seeds", default="0", help="MLP seeds, comma-separated; results are averaged (default 0)")
    probe.add_argument("--epochs", type=positive_int, default=None,
                       help="MLP epoch cap (default 300; early stopping on a held-out fifth of train)")
    probe.add_argument("--sim-off", default=None, metavar="MECH[,MECH...]",
                       help="built-in datasets: generate the scenes with these generator mechanisms off ('all' for "
                            "every one); the cache is not used")
    probe.add_argument("--workers", type=positive_int, default=1,
                       help="processes to prepare or generate scenes (default 1)")
    probe.add_argument("--threads", type=positive_int, default=1,
                       help="torch CPU threads (default 1: the probes are small; more threads rarely help)")
    probe.add_argument("--out", default=None,
                       help="record path (default <runs>/probe/<dataset>-<settings hash>.json; runs: "
                            "LENGTHBENCH_RUNS or ./runs)")
    probe.set_defaults(func=cmd_probe)

    shares = subparsers.add_parser("shares", help="each generator mechanism's share of a probe's length gap",
                                   description="From probe records: the gap of the data as generated (BASE) and, "
                                               "for each record of the same probe with mechanisms off (--sim-off), "
                                               "the gap and the share of BASE's gap that goes with them, with 95 % "
                                               "bootstrap intervals over the probe's seeds (docs/probe.md).")
    shares.add_argument("base", type=Path, help="probe record of the data as generated")
    shares.add_argument("ablations", type=Path, nargs="+", help="probe records with mechanisms off")
    shares.add_argument("--probe", default="mlp", help="probe row (default mlp; also ridge)")
    shares.add_argument("--threshold", type=float, default=1 / 3,
                        help="share the verdict compares each interval with (default 1/3)")
    shares.set_defaults(func=cmd_shares)


def cmd_sim(args: argparse.Namespace) -> int:
    from lengthbench.core.errors import UserError
    from lengthbench.data.sim import write_sim_dataset

    if not args.split or Path(args.split).name != args.split or args.split in (".", ".."):
        raise UserError(f"--split {args.split!r}: a split is one folder name under --out (e.g. train, val), "
                        "not a path")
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


def cmd_probe(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from lengthbench.data.cache.prepare import stderr_log
    from lengthbench.data.probe import MLPConfig, ProbeSettings, parse_seeds, run_probe, summary_lines

    mlp = MLPConfig() if args.epochs is None else replace(MLPConfig(), max_epochs=args.epochs)
    settings = ProbeSettings(dataset=args.dataset, train_size=args.train_size, val_size=args.val_size,
                             lengths=args.lengths, seeds=parse_seeds(args.seeds), sim_off=args.sim_off,
                             data_root=args.data_root, cache_dir=args.cache_dir, workers=args.workers,
                             threads=args.threads, mlp=mlp, out=args.out)
    record, path = run_probe(settings, log=stderr_log)
    print("\n".join(summary_lines(record, path)))
    return 0


def cmd_shares(args: argparse.Namespace) -> int:
    from lengthbench.data.probe.shares import format_shares, load_probe_record, mechanism_shares

    paths = [args.base, *args.ablations]
    records = [load_probe_record(path) for path in paths]
    rows = mechanism_shares(records[0], records[1:], probe=args.probe, threshold=args.threshold,
                            sources=[str(path) for path in paths])
    print(f"probe {args.probe} on {records[0]['settings']['dataset']}: gap "
          f"{records[0]['shortest_length']}→{records[0]['full_length']} steps; share = 1 − gap(off) / gap(base)")
    print(format_shares(rows, args.threshold))
    print("intervals: 95 % bootstrap over each record's seeds (seed noise only, not the sampling of the val scenes)")
    return 0
