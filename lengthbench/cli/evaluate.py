"""``lengthbench eval``: re-evaluate a trained run from its record (or a checkpoint beside one) at any lengths."""

from __future__ import annotations

import argparse
from pathlib import Path

from lengthbench.core.errors import UserError

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("eval", help="evaluate a saved run record or checkpoint at any lengths",
                            description="Evaluate a trained method from its run record (or checkpoint) "
                                        "without training.")
    parser.add_argument("--record", default=None, help="path to a record.json")
    parser.add_argument("--checkpoint", default=None,
                        help="path to a checkpoint file (its folder must hold the run's record.json)")
    parser.add_argument("--lengths", default=None, help="e.g. 10,20,30 or 1-50 (default: the protocol's)")
    parser.add_argument("--data-root", default=None, help="root of a real dataset")
    parser.add_argument("--cache-dir", default=None, help="feature cache folder")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    parser.add_argument("--split", default="val", help="split to evaluate on (default val)")
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.records import ResultStore
    from lengthbench.engine.runner import evaluate_record, format_record

    if not args.record and not args.checkpoint:
        raise UserError("eval: give --record PATH or --checkpoint PATH")
    record_path = Path(args.record) if args.record else Path(args.checkpoint).parent / "record.json"
    record = ResultStore().load(record_path)
    lengths = None
    if args.lengths is not None:  # parsed against the record's dataset, once
        lengths = RunConfig.parse(record.method, record.dataset, lengths=args.lengths).lengths
    shown = evaluate_record(record, lengths=lengths, split=args.split, checkpoint=args.checkpoint,
                            data_root=args.data_root, cache_dir=args.cache_dir, device=args.device)
    print(format_record(shown))
    return 0
