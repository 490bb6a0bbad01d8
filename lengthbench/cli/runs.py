"""``lengthbench runs``: every run folder with its state (done, partial, running, invalid), stages,
seed, preset, config hash, training time (all processes) and the last process's wall time
(``lengthbench.run_folders.list_runs``); ``--drop-training-state``
removes what done runs no longer need (``lengthbench.run_folders.drop_training_state``),
``--drop-partial-logs`` the step logs partial runs do not resume from (``drop_partial_logs``)."""

from __future__ import annotations

import argparse
import sys

from lengthbench.core.progress import duration_words

__all__ = ["add_parser", "command", "format_runs"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("runs", help="list run folders and their state",
                            description="List every run folder under the runs root: done (a complete record), "
                                        "partial (checkpoints but no record: rerunning its `run` command "
                                        "continues it), "
                                        "running (its lock is held by a live process here) or invalid, with "
                                        "the stages (models) finished.")
    parser.add_argument("--runs-dir", default=None, help="runs root (or LENGTHBENCH_RUNS; default ./runs)")
    parser.add_argument("--dataset", default=None, help="only this dataset")
    parser.add_argument("--method", default=None, help="only this method")
    parser.add_argument("--drop-training-state", action="store_true",
                        help="delete checkpoints/, logs/ and tensorboard/ of every done run listed whose model.pt "
                             "verifies (record, model.pt, per-sample file and eval sets stay); partial runs keep "
                             "theirs to resume from")
    parser.add_argument("--drop-partial-logs", action="store_true",
                        help="delete the step logs/ and tensorboard/ of every partial run listed whose method resumes "
                             "from its checkpoints alone (all but LaKD): before committing an unfinished sweep")
    parser.set_defaults(func=command)


def format_runs(statuses) -> str:
    """A table of ``RunStatus``es: one row per run folder."""
    from tabulate import tabulate

    rows = []
    for status in statuses:
        stages = ", ".join(stage.describe() for stage in status.stages) or "-"
        if status.problem:
            stages = f"{stages}; {status.problem}"
        rows.append([status.state, status.dataset, status.method, status.config_hash, status.seed,
                     status.preset or "-", stages, duration_words(status.train_s), duration_words(status.wall_s),
                     len(status.lengths) or "-",
                     status.eval_sets or "-", status.updated or "-"])
    headers = ["state", "dataset", "method", "hash", "seed", "preset", "stages", "training", "last process",
               "lengths", "evals", "updated"]
    return tabulate(rows, headers=headers)


def command(args: argparse.Namespace) -> int:
    from lengthbench.engine.records import runs_root
    from lengthbench.run_folders import list_runs

    statuses = list_runs(args.runs_dir, dataset=args.dataset, method=args.method)
    if not statuses:  # not an error: a new user has no runs yet
        root = runs_root(args.runs_dir)
        print(f"no run folders under {root}" + ("" if root.is_dir() else " (no such folder)")
              + (f" for {args.dataset or '*'}/{args.method or '*'}" if args.dataset or args.method else ""),
              file=sys.stderr)
        return 0
    print(format_runs(statuses))
    if args.drop_training_state:
        from lengthbench.run_folders import drop_training_state

        removed, skipped = drop_training_state(statuses)
        _report_freed("the training state", "done", removed)
        for folder, why in skipped:
            print(f"kept the training state of {folder}: its model does not verify ({why})", file=sys.stderr)
    if args.drop_partial_logs:
        from lengthbench.run_folders import drop_partial_logs

        _report_freed("the step logs", "partial", drop_partial_logs(statuses))
    return 0


def _report_freed(what: str, state: str, removed) -> None:
    """``dropped <what> of N <state> run(s): x MiB freed`` for the (folder, bytes) ``removed``."""
    runs = len({folder.parent for folder, _ in removed})
    total = sum(size for _, size in removed)
    print(f"dropped {what} of {runs} {state} run(s): {total / 2**20:.1f} MiB freed", file=sys.stderr)
