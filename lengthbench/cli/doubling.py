"""``lengthbench doubling``: is a budget converged? Each seed's run against its run with twice the updates
(never trains; reads records and their per-sample files)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("doubling", help="the doubling check: change from U to 2U updates, paired by scene",
                            description="Compare each seed's run at a budget (--base, a config hash) with its run "
                                        "at twice the updates (--doubled), scene by scene on the split both were "
                                        "scored on, and say whether doubling improved the mean over seeds by less "
                                        "than --threshold at --decide-at steps. Score both budgets on the same "
                                        "scenes first, e.g. lengthbench eval --runs-dir SRC --split val --size "
                                        "5000 --into ROOT.")
    parser.add_argument("--dataset", required=True, help="dataset of the runs, e.g. sim-av2")
    parser.add_argument("--method", default="ori", help="method of the runs (default ori)")
    parser.add_argument("--base", required=True, metavar="HASH", help="config hash of the budget U")
    parser.add_argument("--doubled", required=True, metavar="HASH", help="config hash of the budget 2U")
    parser.add_argument("--runs-dir", default=None, help="where both budgets' records are (default ./runs)")
    parser.add_argument("--doubled-runs-dir", default=None,
                        help="where the 2U records are, when not in --runs-dir")
    parser.add_argument("--lengths", default=None,
                        help="observation lengths, e.g. 5,20 (default: those every run was scored at)")
    parser.add_argument("--decide-at", type=int, default=None, help="the length of the verdict (default: the longest)")
    parser.add_argument("--metric", default="minFDE_6", help="metric (default minFDE_6)")
    parser.add_argument("--threshold", type=float, default=3.0, help="converged below this improvement, %% (default 3)")
    parser.add_argument("--out", default=None, help="file to write the markdown into (default: print)")
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.errors import UserError
    from lengthbench.core.io import atomic_write_text
    from lengthbench.core.protocol import get_protocol, parse_lengths
    from lengthbench.engine.records import ResultStore, is_config_hash
    from lengthbench.reporting.doubling import doubling_check, render_doubling
    from lengthbench.reporting.statistics import load_per_sample
    from lengthbench.reporting.tables.rows import parse_metric

    def runs(root, hash_: str) -> list:
        store = ResultStore(root)
        found = []
        for record in store.find(method=args.method, dataset=args.dataset, hash_=hash_):
            values = load_per_sample(record.location.parent)
            if values is None:
                raise UserError(f"{record.location.parent}: no per-sample file; score the run with lengthbench eval "
                                "(it writes per_sample.npz beside the record)")
            found.append((record, values))
        if not found:
            raise UserError(f"no complete {args.dataset}/{args.method} record with config hash {hash_} under "
                            f"{store.root}")
        return found

    metric = parse_metric(args.metric, "the doubling check")
    for flag, value in (("--base", args.base), ("--doubled", args.doubled)):
        if not is_config_hash(value):
            raise UserError(f"{flag} {value!r}: not a config hash (12 hex digits, the folder name before -s<seed>)")
    if not args.threshold > 0:
        raise UserError(f"--threshold {args.threshold}: give a positive improvement in %, e.g. 3")
    base = runs(args.runs_dir, args.base)
    doubled = runs(args.doubled_runs_dir or args.runs_dir, args.doubled)
    if args.lengths:
        try:
            lengths = parse_lengths(args.lengths, get_protocol(args.dataset))
        except ValueError as error:
            raise UserError(str(error)) from None
    else:
        lengths = sorted(set.intersection(*(set(r.metrics) for r, _ in (*base, *doubled))))
        if not lengths:
            raise UserError("the runs share no scored length; give --lengths")
    check = doubling_check(base, doubled, lengths, metric=metric, threshold=args.threshold / 100.0,
                           decide_at=args.decide_at)
    text = render_doubling(check)
    if args.out:
        atomic_write_text(Path(args.out), text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0
