"""``lengthbench compare``: train or reuse every dataset × method × seed, then the comparison table.

Each run goes through ``lengthbench.engine.runner.run_method``, which reuses a complete record with
the same config hash and seed, so re-running ``compare`` trains nothing it already has. The table
is built from exactly the records this call produced or reused (every length they were evaluated
at), never from other records in the store. Progress lines go to stderr, the table to stdout.
"""

from __future__ import annotations

import argparse
import sys
from typing import Mapping, Optional, Sequence

from lengthbench.cli.options import add_run_options, non_negative_int, positive_int, run_config
from lengthbench.core.config import RunConfig
from lengthbench.core.errors import UserError
from lengthbench.core.registry import DATASETS, METHODS

__all__ = ["add_parser", "command", "parse_names", "parse_seeds", "compare_configs", "requested_lengths",
           "compare_table"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("compare", help="train or reuse several methods × seeds and write the comparison table",
                            description="Train every method × seed that has no record yet (reusing by config hash), "
                                        "then write the table.")
    add_run_options(parser, many_methods=True)
    parser.add_argument("--format", choices=("md", "tex", "csv"), default="md")
    parser.add_argument("--metric", default=None,
                        help="cell metric(s), e.g. MR_6 or minADE_6,minFDE_6 (default minADE_6/minFDE_6)")
    parser.add_argument("--out", default=None, help="write compare.<format> into this folder instead of printing")
    parser.add_argument("--jobs", type=positive_int, default=1,
                        help="runs at once on this machine, each in its own process with cores/N torch threads "
                             "(default 1)")
    launch = parser.add_argument_group("cluster", "compare --launcher slurm: one Slurm job per run (submitit)")
    launch.add_argument("--launcher", choices=("process", "slurm", "local"), default="process",
                        help="process: this machine (--jobs); slurm: each run a Slurm job through submitit; "
                             "local: submitit's local executor (subprocesses; for trying it out)")
    launch.add_argument("--partition", default=None, help="Slurm partition (default: the cluster's)")
    launch.add_argument("--time-min", type=positive_int, default=240,
                        help="each job's time limit in minutes; longer runs are requeued and resume (default 240)")
    launch.add_argument("--gpus-per-job", type=non_negative_int, default=0,
                        help="GPUs per job; > 1 runs each run on that many processes, as torchrun (default 0)")
    launch.add_argument("--cpus-per-job", type=positive_int, default=8, help="CPU cores per job (default 8)")
    launch.add_argument("--mem-gb", type=positive_int, default=None, help="memory per job (default: partition's)")
    launch.add_argument("--max-requeue", type=non_negative_int, default=3,
                        help="requeues after a time-out or preemption (default 3)")
    launch.add_argument("--slurm-arg", action="append", default=[], metavar="KEY=VALUE",
                        help="further #SBATCH settings, e.g. account=myproj (repeatable)")
    launch.add_argument("--slurm-folder", default=None,
                        help="submitit's folder for job scripts and logs (default <runs dir>/slurm)")
    launch.add_argument("--no-wait", action="store_true",
                        help="submit and return; rerun the same command later to collect records and the table")
    parser.set_defaults(func=command)


BUILTIN_SEEDS = (0, 1, 2)


def parse_names(text: str, flag: str) -> list[str]:
    """``"ori, it,tapd"`` → ``["ori", "it", "tapd"]`` (order kept, duplicates dropped)."""
    names = list(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    if not names:
        raise UserError(f"{flag}: name at least one, comma-separated")
    return names


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` → ``[0, 1, 2]``."""
    try:
        seeds = [int(x) for x in parse_names(text, "--seeds")]
    except ValueError:
        raise UserError(f"--seeds {text}: write whole numbers separated by commas, e.g. 0,1,2") from None
    if any(seed < 0 for seed in seeds):
        raise UserError(f"--seeds {text}: seeds are whole numbers >= 0")
    return seeds


def compare_configs(args: argparse.Namespace) -> list[RunConfig]:
    """One RunConfig per dataset × method × seed (every name checked first, so a typo trains nothing)."""
    methods = parse_names(args.methods, "--methods")
    datasets = parse_names(args.dataset, "--dataset")
    for name in methods:
        METHODS.get(name)  # an unknown name raises the registry's "did you mean" error
    for name in datasets:
        DATASETS.get(name)
    return [run_config(args, method=method, dataset=dataset, seed=seed)
            for dataset in datasets for method in methods for seed in default_seeds(args.seeds, dataset)]


def default_seeds(text: Optional[str], dataset: str) -> list[int]:
    """``--seeds``, or the default: 3 seeds on built-in data (a comparison needs seeds as its unit), 1 on real."""
    if text is not None:
        return parse_seeds(text)
    return list(BUILTIN_SEEDS) if DATASETS.get(dataset).kind == "sim" else [0]


def requested_lengths(configs: Sequence[RunConfig]) -> dict[str, tuple[int, ...]]:
    """``{dataset: the lengths --lengths names (default: the protocol's)}``."""
    return {c.dataset: tuple(c.lengths or DATASETS.get(c.dataset).protocol.lengths) for c in configs}


def compare_table(records, runs_dir: Optional[str] = None, metrics: Optional[tuple[str, ...]] = None,
                  lengths: Optional[Mapping[str, Sequence[int]]] = None):
    """The compare table of exactly ``records`` (every length they hold, or those of ``lengths[dataset]``)."""
    from lengthbench.engine.records import ResultStore
    from lengthbench.reporting.tables.compare import build_compare
    from lengthbench.reporting.tables.groups import group_records
    from lengthbench.reporting.tables.rows import DEFAULT_METRICS

    groups = group_records(records, ResultStore(runs_dir))
    return build_compare(groups, metrics or DEFAULT_METRICS, all_lengths=True, select_default=False, lengths=lengths)


def slurm_settings(args: argparse.Namespace):
    """The ``SlurmSettings`` of ``--launcher slurm|local`` and its options."""
    from pathlib import Path

    from lengthbench.engine.slurm import SlurmSettings

    extra = {}
    for item in args.slurm_arg:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--slurm-arg {item!r}: write KEY=VALUE, e.g. account=myproj")
        extra[key.strip().replace("-", "_")] = value.strip()
    folder = Path(args.slurm_folder) if args.slurm_folder else Path(args.runs_dir or "runs") / "slurm"
    return SlurmSettings(folder=folder, cluster="slurm" if args.launcher == "slurm" else "local",
                         partition=args.partition, time_min=args.time_min, gpus_per_job=args.gpus_per_job,
                         cpus_per_job=args.cpus_per_job, mem_gb=args.mem_gb, max_requeue=args.max_requeue,
                         extra=extra)


def _log(text: str) -> None:
    print(text, file=sys.stderr)


def command(args: argparse.Namespace) -> int:
    from lengthbench.engine.sweep import run_many
    from lengthbench.reporting.tables.output import write_tables
    from lengthbench.reporting.tables.rows import DEFAULT_METRICS, parse_metrics

    if args.launcher != "process" and getattr(args, "restart", False):
        raise UserError(f"--restart with --launcher {args.launcher}: a requeued job must continue its run, so jobs "
                        "always resume; run `lengthbench compare --restart` here (or delete the run folders) first")
    configs = compare_configs(args)
    metrics = parse_metrics(args.metric) if args.metric else DEFAULT_METRICS
    if args.launcher == "process":
        records = run_many(configs, log=_log, jobs=args.jobs)
    else:
        from lengthbench.engine.slurm import submit_runs

        records = submit_runs(configs, slurm_settings(args), log=_log, wait=not args.no_wait)
        if records is None:
            return 0
    table = compare_table(records, args.runs_dir, metrics=metrics, lengths=requested_lengths(configs))
    for path in write_tables([table], args.format, args.out):
        _log(f"wrote {path}")
    return 0
