"""The ``lengthbench`` command line.

Subcommands: ``run``, ``eval``, ``compare``, ``efficiency``, ``tables``, ``plot``, ``data``,
``list``. User errors (unknown names, impossible lengths, missing data) print one line
``error: ...`` and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Optional, Sequence

from lengthbench import __version__
from lengthbench.core.errors import UserError
from lengthbench.core.registry import UnknownNameError

__all__ = ["main", "build_parser"]


def _add_common_run_args(parser: argparse.ArgumentParser, many_methods: bool = False) -> None:
    if many_methods:
        parser.add_argument("--methods", required=True, help="comma-separated method names, e.g. ori,it,fln,tapd")
        parser.add_argument("--dataset", default="sim-av2", help="dataset name(s), comma-separated (default sim-av2)")
        parser.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    else:
        parser.add_argument("--method", required=True, help="method name (see `lengthbench list`)")
        parser.add_argument("--dataset", required=True, help="dataset name (see `lengthbench list`)")
        parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--preset", default=None, help="smoke | quick | paper (default: quick on built-in data, paper on real data)")
    parser.add_argument("--backbone", default="demo", help="backbone name (default demo)")
    parser.add_argument("--data-root", default=None, help="root of a real dataset (or LENGTHBENCH_AV2_ROOT / LENGTHBENCH_AV1_ROOT)")
    parser.add_argument("--cache-dir", default=None, help="feature cache folder (or LENGTHBENCH_CACHE)")
    parser.add_argument("--runs-dir", default=None, help="where run records go (or LENGTHBENCH_RUNS; default ./runs)")
    parser.add_argument("--lengths", default=None, help="observation lengths to evaluate, e.g. 10,20,30 or 1-50 (default: the protocol's)")
    parser.add_argument("--train-lengths", default=None, help="observation lengths to train on (default: the protocol's)")
    parser.add_argument("--windows", choices=("end", "all-ends"), default="end",
                        help="training windows: 'end' (the standard current time, default) or 'all-ends' (TaPD code's earlier ends too)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a method or preset option (repeatable)")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    parser.add_argument("--workers", type=int, default=None, help="data-preparation processes")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint of this config")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lengthbench",
        description="Benchmark harness for observation-length-robust motion forecasting.",
    )
    parser.add_argument("--version", action="version", version=f"lengthbench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    run = sub.add_parser("run", help="train (if needed) and evaluate one method at every length",
                         description="Prepare data, train, evaluate at every observation length, write a run record.")
    _add_common_run_args(run)
    run.set_defaults(func=_cmd_run)

    ev = sub.add_parser("eval", help="evaluate a saved run record or checkpoint at any lengths",
                        description="Evaluate a trained method from its run record (or checkpoint) without training.")
    ev.add_argument("--record", default=None, help="path to a record.json")
    ev.add_argument("--checkpoint", default=None, help="path to a checkpoint file (its folder must hold the run's record.json)")
    ev.add_argument("--lengths", default=None, help="e.g. 10,20,30 or 1-50 (default: the protocol's)")
    ev.add_argument("--data-root", default=None)
    ev.add_argument("--cache-dir", default=None)
    ev.add_argument("--device", default=None)
    ev.add_argument("--split", default="val")
    ev.set_defaults(func=_cmd_eval)

    cmp_ = sub.add_parser("compare", help="train or reuse several methods × seeds and write the comparison table",
                          description="Train every method × seed that has no record yet (reusing by config hash), then write the table.")
    _add_common_run_args(cmp_, many_methods=True)
    cmp_.add_argument("--format", choices=("md", "tex", "csv"), default="md")
    cmp_.add_argument("--metric", default=None,
                      help="cell metric(s), e.g. MR_6 or minADE_6,minFDE_6 (default minADE_6/minFDE_6)")
    cmp_.add_argument("--out", default=None, help="write compare.<format> into this folder instead of printing")
    cmp_.set_defaults(func=_cmd_compare)

    eff = sub.add_parser("efficiency", help="parameters, FLOPs and latency per method and length",
                         description="Count parameters and FLOPs and time inference for each method and length, on a "
                                     "fixed set of val scenes; writes <runs>/<dataset>/efficiency/*.json "
                                     "(the `tables --kind efficiency` table).")
    eff.add_argument("--methods", default="it,tapd", help="comma-separated method names (default it,tapd)")
    eff.add_argument("--lengths", default=None, help="e.g. 10,20,30,40 (default: the protocol's)")
    eff.add_argument("--dataset", default="sim-av2", help="dataset name (default sim-av2)")
    eff.add_argument("--preset", default=None, help="sizes the backbone as in training (default: quick on built-in "
                                                    "data, paper on real data)")
    eff.add_argument("--backbone", default="demo", help="backbone name (default demo)")
    eff.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="where to time (FLOPs are counted on the CPU)")
    eff.add_argument("--batch-size", type=int, default=1, help="scenes per forward pass (default 1)")
    eff.add_argument("--scenes", type=int, default=8, help="how many of the fixed val scenes (default 8)")
    eff.add_argument("--repeats", type=int, default=20, help="timed forward passes per scene batch (default 20)")
    eff.add_argument("--warmup", type=int, default=3, help="untimed forward passes first (default 3)")
    eff.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's, e.g. OMP_NUM_THREADS)")
    eff.add_argument("--seed", type=int, default=0, help="which run record's weights to use, if trained (default 0)")
    eff.add_argument("--train-lengths", default=None, help="as given to `run` (to find its record)")
    eff.add_argument("--windows", choices=("end", "all-ends"), default="end", help="as given to `run` (to find its record)")
    eff.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="as given to `run` (repeatable)")
    eff.add_argument("--data-root", default=None, help="root of a real dataset")
    eff.add_argument("--runs-dir", default=None)
    eff.add_argument("--cache-dir", default=None)
    eff.set_defaults(func=_cmd_efficiency)

    tab = sub.add_parser("tables", help="write the paper's tables from run records (never trains)",
                         description="Render tables from run records only.")
    tab.add_argument("--dataset", default=None)
    tab.add_argument("--kind", default="compare",
                     choices=("compare", "ablation", "combination", "backfill", "efficiency", "fixed-length", "plugplay", "all"))
    tab.add_argument("--format", choices=("md", "tex", "csv"), default="md")
    tab.add_argument("--metric", default="minADE_6,minFDE_6")
    tab.add_argument("--out", default=None, help="folder to write tables into (default: print)")
    tab.add_argument("--runs-dir", default=None)
    tab.set_defaults(func=_cmd_tables)

    plot = sub.add_parser("plot", help="error-versus-length plots and qualitative figures",
                          description="Plot minADE/minFDE versus observation length, gaps, and scenes.")
    plot.add_argument("--kind", choices=("length", "gap", "scene", "all"), default="all")
    plot.add_argument("--dataset", default="sim-av2")
    plot.add_argument("--methods", default=None)
    plot.add_argument("--out", default="plots")
    plot.add_argument("--runs-dir", default=None)
    plot.add_argument("--obs-len", type=int, default=None, help="observed steps in the scene figure (default: the shortest length)")
    plot.add_argument("--scenes", type=int, default=4, help="validation scenes in the scene figure (default 4)")
    plot.add_argument("--data-root", default=None, help="root of a real dataset")
    plot.add_argument("--cache-dir", default=None, help="feature cache folder")
    plot.set_defaults(func=_cmd_plot)

    data = sub.add_parser("data", help="generate, prepare and describe datasets",
                          description="Generate procedural scenes, prepare feature caches, print dataset statistics.")
    data_sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    data_sub.required = True
    _add_data_commands(data_sub)

    lst = sub.add_parser("list", help="list registered methods, backbones and datasets",
                         description="Print every registered method, backbone and dataset.")
    lst.set_defaults(func=_cmd_list)
    return parser


def _add_data_commands(data_sub) -> None:
    try:
        from lengthbench.cli.data import add_data_commands
    except ModuleNotFoundError as error:
        if error.name != "lengthbench.cli.data":
            raise
        return
    add_data_commands(data_sub)


def _cmd_list(args: argparse.Namespace) -> int:
    from lengthbench.core.registry import BACKBONES, DATASETS, METHODS

    for title, registry in (("methods", METHODS), ("backbones", BACKBONES), ("datasets", DATASETS)):
        print(f"{title}: {', '.join(registry.names()) or '(none)'}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from lengthbench.engine.runner import run_from_args

    run_from_args(args)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from lengthbench.engine.runner import eval_from_args

    eval_from_args(args)
    return 0


def _not_yet(name: str, issue: int) -> Callable[[argparse.Namespace], int]:
    def command(args: argparse.Namespace) -> int:
        raise UserError(f"`lengthbench {name}` is not available in this version yet (tracked in issue {issue})")

    return command


def _dispatch(module: str, function: str, name: str, issue: int) -> Callable[[argparse.Namespace], int]:
    """Call ``module.function(args)`` when that module exists, else say it is not available yet."""

    def command(args: argparse.Namespace) -> int:
        import importlib

        try:
            target = getattr(importlib.import_module(module), function)
        except ModuleNotFoundError as error:
            if error.name != module:
                raise
            return _not_yet(name, issue)(args)
        return int(target(args) or 0)

    return command


_cmd_compare = _dispatch("lengthbench.engine.compare", "compare_from_args", "compare", 7)
_cmd_tables = _dispatch("lengthbench.reporting.tables.kinds", "tables_from_args", "tables", 7)
_cmd_plot = _dispatch("lengthbench.reporting.plots", "plot_from_args", "plot", 7)
_cmd_efficiency = _dispatch("lengthbench.reporting.efficiency", "efficiency_from_args", "efficiency", 8)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UserError, UnknownNameError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; rerun with --resume to continue from the last checkpoint", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
