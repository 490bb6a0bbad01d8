"""``lengthbench run``: prepare data, train (unless a record exists), evaluate at every length, write the record."""

from __future__ import annotations

import argparse

from lengthbench.cli.options import add_run_options, run_config

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("run", help="train (if needed) and evaluate one method at every length",
                            description="Prepare data, train, evaluate at every observation length, "
                                        "write a run record.")
    add_run_options(parser)
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.engine.distributed import dist_info, shutdown
    from lengthbench.engine.runner import format_record, run_method
    from lengthbench.reporting.published import format_beside_published

    record = run_method(run_config(args))
    if dist_info()[0] == 0:
        print(format_record(record))
        try:  # a damaged leaderboard file must not fail the run (nor leave other ranks at the barrier)
            print(format_beside_published(record))
        except Exception as error:  # noqa: BLE001
            print(f"published leaderboard: not compared ({type(error).__name__}: {error})")
    shutdown()  # on success only: after an error a barrier could wait for a rank that is gone
    return 0
