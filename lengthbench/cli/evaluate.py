"""``lengthbench eval``: re-evaluate a trained run from its record (or a checkpoint beside one) at any lengths.

Every evaluation is also stored beside the record, ``<run folder>/eval/<split>-<lengths digest>.json``
(``lengthbench.results.save_eval_set``; ``plot --kind length`` draws its lengths); ``--out PATH``
writes the printed metrics as ``PATH.json`` and ``PATH.csv``. ``--runs-dir SRC --split test --into
DST`` scores every complete record of a runs root on a split and writes each as a record of
another root, which ``tables`` and ``claims`` read as they read any (``engine.split_records``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lengthbench.core.errors import UserError

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("eval", help="evaluate a saved run record or checkpoint at any lengths",
                            description="Evaluate a trained method from its run record (or checkpoint) "
                                        "without training.")
    parser.add_argument("--record", default=None, help="path to a record.json")
    parser.add_argument("--runs-dir", default=None,
                        help="evaluate every complete record of this runs root instead (with --into; "
                             "--dataset/--method/--config-hash/--preset filter)")
    parser.add_argument("--into", default=None,
                        help="with --runs-dir: the runs root that receives each record scored on --split "
                             "(already scored ones are skipped)")
    parser.add_argument("--dataset", default=None, help="with --runs-dir: only this dataset")
    parser.add_argument("--method", default=None, help="with --runs-dir: only this method")
    parser.add_argument("--config-hash", default=None, help="with --runs-dir: only the runs of this config hash")
    parser.add_argument("--preset", default=None,
                        help="with --runs-dir: only the runs trained under this preset (e.g. bench; runs that "
                             "train nothing, like cv, are kept)")
    parser.add_argument("--checkpoint", default=None,
                        help="path to a checkpoint file (its folder must hold the run's record.json)")
    parser.add_argument("--lengths", default=None, help="e.g. 10,20,30 or 1-50 (default: the protocol's)")
    parser.add_argument("--data-root", default=None, help="root of a real dataset")
    parser.add_argument("--cache-dir", default=None, help="feature cache folder")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    parser.add_argument("--split", default="val", help="split to evaluate on (default val)")
    parser.add_argument("--size", type=int, default=None,
                        help="score the split's first N scenes (default: the preset's val_size for val, the whole "
                             "split otherwise; built-in data generates any N). The eval set is then labelled "
                             "SPLIT-N")
    parser.add_argument("--out", default=None,
                        help="also write the metrics per length to PATH.json and PATH.csv (a .json/.csv suffix "
                             "is dropped first)")
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.records import ResultStore
    from lengthbench.engine.runner import evaluate_record, format_record

    if args.runs_dir or args.into:
        return _evaluate_root(args)
    if not args.record and not args.checkpoint:
        raise UserError("eval: give --record PATH, --checkpoint PATH, or --runs-dir SRC --into DST")
    record_path = Path(args.record) if args.record else Path(args.checkpoint).parent / "record.json"
    record = ResultStore().load(record_path)
    _warn_ignored_data_root(record.dataset, args.data_root)
    lengths = None
    if args.lengths is not None:  # parsed against the record's dataset, once
        lengths = RunConfig.parse(record.method, record.dataset, lengths=args.lengths).lengths
    shown = evaluate_record(record, lengths=lengths, split=args.split, checkpoint=args.checkpoint,
                            data_root=args.data_root, cache_dir=args.cache_dir, device=args.device,
                            size=_size(args))
    print(format_record(shown))
    _store(record, shown, args.split if args.size is None else f"{args.split}-{args.size}", args.out)
    return 0


def _evaluate_root(args: argparse.Namespace) -> int:
    """``--runs-dir SRC --into DST``: every complete record of SRC scored on ``--split`` into DST."""
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.split_records import evaluate_split_into

    if not (args.runs_dir and args.into) or args.record or args.checkpoint:
        raise UserError("eval: --runs-dir SRC and --into DST go together, without --record/--checkpoint")
    if args.split == "val" and args.size is None:
        raise UserError("eval --into: give --split test, or --size N for more val scenes (each record already "
                        "holds its val metrics)")
    lengths = None
    if args.lengths is not None:
        if not args.dataset:
            raise UserError("eval --runs-dir --lengths: give --dataset too (lengths are checked against its protocol)")
        lengths = RunConfig.parse("cv", args.dataset, lengths=args.lengths).lengths
    paths = evaluate_split_into(args.runs_dir, args.into, args.split, lengths=lengths, dataset=args.dataset,
                                method=args.method, config_hash=args.config_hash, preset=args.preset,
                                data_root=args.data_root,
                                cache_dir=args.cache_dir, device=args.device, size=_size(args))
    print(f"{len(paths)} record(s) scored on {args.split} under {args.into}", file=sys.stderr)
    return 0


def _size(args: argparse.Namespace):
    if args.size is not None and args.size < 1:
        raise UserError(f"--size {args.size}: give a positive number of scenes")
    return args.size


def _warn_ignored_data_root(dataset: str, data_root) -> None:
    """Built-in datasets are generated from fixed seeds: a --data-root would be silently unused."""
    from lengthbench.core.registry import DATASETS

    if data_root is not None and DATASETS.get(dataset).kind == "sim":
        print(f"warning: --data-root {data_root} is ignored: {dataset} is built in (generated from fixed seeds)",
              file=sys.stderr)


def _store(record, shown, split: str, out) -> None:
    """The eval set beside the record (a read-only run folder only warns) and ``--out``'s files."""
    from lengthbench.results import eval_document, save_eval_set, write_eval_outputs

    document = eval_document(record, shown, split)
    try:
        print(f"stored {save_eval_set(record, document)}", file=sys.stderr)
    except OSError as error:
        print(f"warning: the eval set was not stored beside {record.location} ({error.strerror})", file=sys.stderr)
    if out is not None:
        try:
            paths = write_eval_outputs(document, out)
        except OSError as error:
            raise UserError(f"--out {out}: cannot be written ({error.strerror})") from None
        print(f"wrote {paths[0]} and {paths[1]}", file=sys.stderr)
