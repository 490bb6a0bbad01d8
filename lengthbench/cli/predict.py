"""``lengthbench predict``: a trained run's forecasts (city coordinates) for a split or a folder of
AV2 scenario folders, as a parquet table or an Argoverse 2 challenge submission."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lengthbench.cli.options import positive_int
from lengthbench.core.errors import UserError

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "predict", help="write a trained run's forecasts for a split or AV2 scenario folders",
        description="Forecast with a trained run (its record.json) on a split (the test split too: history "
                    "only) or on a folder of AV2 scenario folders, at any observation length; write the K most "
                    "probable trajectories per scenario in city coordinates with their probabilities.")
    parser.add_argument("--record", required=True, help="path to a run's record.json")
    parser.add_argument("--dataset", default=None, help="dataset of --split (default: the record's)")
    parser.add_argument("--split", default=None, help="split to forecast: train | val | test")
    parser.add_argument("--scenarios", default=None,
                        help="a folder of AV2 scenario folders (<id>/scenario_<id>.parquet + map JSON) instead of "
                             "--split")
    parser.add_argument("--size", type=positive_int, default=None,
                        help="forecast the first N scenarios of --split only (default: all)")
    parser.add_argument("--obs-len", default=None,
                        help="observed steps the method sees, the newest ones (default: the full history)")
    parser.add_argument("--k", type=positive_int, default=6, help="modes per scenario (default 6)")
    parser.add_argument("--out", required=True, help="output file, e.g. forecasts.parquet")
    parser.add_argument("--format", choices=("parquet", "av2-submission"), default="parquet",
                        help="parquet: the long table of docs/results.md (default); av2-submission: the "
                             "Argoverse 2 challenge file, written and checked by av2's ChallengeSubmission")
    parser.add_argument("--checkpoint", default=None, help="the run's checkpoint (default: the record's model.pt)")
    parser.add_argument("--data-root", default=None, help="root of a real dataset")
    parser.add_argument("--cache-dir", default=None, help="feature cache folder")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    parser.add_argument("--workers", type=positive_int, default=1, help="processes reading scenarios (default 1)")
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.engine.predict import predict_record
    from lengthbench.engine.records import ResultStore

    record_path = Path(args.record)
    if not record_path.is_file():
        raise UserError(f"--record {record_path}: no such file; give a run's record.json "
                        "(runs/<dataset>/<method>/<hash>-s<seed>/record.json, see `lengthbench runs`)")
    if args.split is not None and args.scenarios is not None:
        raise UserError("predict: give --split or --scenarios, not both")
    if args.scenarios is not None and (args.dataset is not None or args.size is not None):
        raise UserError("predict: --dataset and --size choose a split; --scenarios reads its folder as it is")
    record = ResultStore().load(record_path)
    path, forecasts = predict_record(
        record, args.out, dataset=args.dataset, split=args.split, scenarios=args.scenarios, data_root=args.data_root,
        cache_dir=args.cache_dir, size=args.size, obs_len=args.obs_len, k=args.k, fmt=args.format,
        device=args.device, workers=args.workers, checkpoint=args.checkpoint)
    modes = forecasts.prob.shape[1]
    print(f"wrote {path}: {len(forecasts)} scenarios × {modes} modes, {forecasts.obs_len} observed steps "
          f"({args.format})", file=sys.stderr)
    return 0
