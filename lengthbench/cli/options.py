"""Option groups shared by several subcommands, and their one conversion into typed config."""

from __future__ import annotations

import argparse
from typing import Optional

from lengthbench.core.config import RunConfig, WindowMode
from lengthbench.core.presets import PRESETS

_PRESET_NAMES = " | ".join(PRESETS)

__all__ = ["add_run_options", "add_run_identity_options", "add_setup_filters", "run_config", "positive_int",
           "non_negative_int"]


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} must be at least {minimum}")
        return value

    return parse


positive_int = _int_at_least(1)  # argparse type: a whole number >= 1
non_negative_int = _int_at_least(0)  # argparse type: a whole number >= 0


def add_run_identity_options(parser: argparse.ArgumentParser) -> None:
    """What identifies a trained run besides method, dataset and seed (also used to find a record)."""
    parser.add_argument("--preset", default=None,
                        help=f"{_PRESET_NAMES} (default: quick on built-in data, paper on real data)")
    parser.add_argument("--backbone", default="demo", help="backbone name (default demo)")
    parser.add_argument("--train-lengths", default=None,
                        help="observation lengths to train on (default: the protocol's)")
    parser.add_argument("--windows", choices=[m.value for m in WindowMode], default=WindowMode.END.value,
                        help="training windows: 'end' (the standard current time, default) or 'all-ends' "
                             "(TaPD code's earlier ends too)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a method option, or preset.KEY=VALUE for the preset (repeatable)")
    parser.add_argument("--data-root", default=None,
                        help="root of a real dataset (or LENGTHBENCH_AV2_ROOT / LENGTHBENCH_AV1_ROOT)")
    parser.add_argument("--cache-dir", default=None, help="feature cache folder (or LENGTHBENCH_CACHE)")
    parser.add_argument("--runs-dir", default=None, help="where run records go (or LENGTHBENCH_RUNS; default ./runs)")


def add_setup_filters(parser: argparse.ArgumentParser) -> None:
    """``--runs-dir``, ``--preset`` and ``--budget``: the records to read and only the runs of one
    training setup (tables, claims and plots)."""
    parser.add_argument("--runs-dir", default=None, help="where run records are (or LENGTHBENCH_RUNS; default ./runs)")
    parser.add_argument("--preset", default=None,
                        help=f"only runs of this preset ({_PRESET_NAMES}; default: every preset, each in its "
                             "own section)")
    parser.add_argument("--budget", choices=("updates", "paper"), default=None,
                        help="only runs of this budget protocol: updates (update-matched) or paper (the papers' "
                             "schedules); default both, each in its own section")


def add_run_options(parser: argparse.ArgumentParser, many_methods: bool = False) -> None:
    """The options of ``run`` (one method, dataset, seed) or ``compare`` (lists of each)."""
    if many_methods:
        parser.add_argument("--methods", required=True, help="comma-separated method names, e.g. ori,it,fln,tapd")
        parser.add_argument("--dataset", default="sim-av2", help="dataset name(s), comma-separated (default sim-av2)")
        parser.add_argument("--seeds", default=None,
                            help="comma-separated seeds (default: 0,1,2 on built-in data, 0 on real data)")
    else:
        parser.add_argument("--method", required=True, help="method name (see `lengthbench list`)")
        parser.add_argument("--dataset", required=True, help="dataset name (see `lengthbench list`)")
        parser.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    add_run_identity_options(parser)
    parser.add_argument("--lengths", default=None,
                        help="observation lengths to evaluate, e.g. 10,20,30 or 1-50 (default: the protocol's)")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    parser.add_argument("--workers", type=positive_int, default=None, help="data-preparation processes")
    again = parser.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="the default, kept for old scripts: a rerun of a stopped run (same config and seed, "
                            "checkpoints but no complete record) continues from its last checkpoint, finished "
                            "stages kept")
    again.add_argument("--restart", action="store_true",
                       help="delete a stopped run's checkpoints and logs and train it from scratch "
                            "(a complete record is still reused)")


def run_config(args: argparse.Namespace, method: Optional[str] = None, dataset: Optional[str] = None,
               seed: Optional[int] = None) -> RunConfig:
    """The typed config of parsed run options (``method``/``dataset``/``seed`` override ``args``)."""
    return RunConfig.parse(
        method or args.method, dataset or args.dataset, lengths=getattr(args, "lengths", None),
        train_lengths=args.train_lengths, set_options=list(args.set or []), windows=args.windows,
        seed=args.seed if seed is None else seed, preset=args.preset, backbone=args.backbone,
        data_root=args.data_root, cache_dir=args.cache_dir, runs_dir=args.runs_dir,
        device=getattr(args, "device", None), workers=getattr(args, "workers", None),
        resume=not getattr(args, "restart", False))
