"""``lengthbench efficiency``: parameters, FLOPs and latency per method and observation length."""

from __future__ import annotations

import argparse

from lengthbench.cli.options import add_run_identity_options, non_negative_int, positive_int

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("efficiency", help="parameters, FLOPs and latency per method and length",
                            description="Count parameters and FLOPs and time inference for each method and length, on "
                                        "a fixed set of val scenes; writes <runs>/<dataset>/efficiency/*.json (the "
                                        "`tables --kind efficiency` table). A method with a trained run record of "
                                        "the same options is timed with its weights.")
    parser.add_argument("--methods", default="it,tapd", help="comma-separated method names (default it,tapd)")
    parser.add_argument("--lengths", default=None, help="e.g. 10,20,30,40 (default: the protocol's)")
    parser.add_argument("--dataset", default="sim-av2", help="dataset name (default sim-av2)")
    parser.add_argument("--seed", type=non_negative_int, default=0,
                        help="which run record's weights to use, if trained (default 0)")
    add_run_identity_options(parser)  # the options that find each method's run record
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                        help="where to time (FLOPs are counted on the CPU)")
    parser.add_argument("--batch-size", type=positive_int, default=1, help="scenes per forward pass (default 1)")
    parser.add_argument("--scenes", type=positive_int, default=8, help="how many of the fixed val scenes (default 8)")
    parser.add_argument("--repeats", type=int, default=20, help="timed forward passes per scene batch (default 20)")
    parser.add_argument("--warmup", type=non_negative_int, default=3, help="untimed forward passes first (default 3)")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch CPU threads (default: torch's, e.g. OMP_NUM_THREADS)")
    parser.add_argument("--ratio-to", default="it",
                        help="print each method's ratios to this one (default it; '' for none)")
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.cli.compare import parse_names
    from lengthbench.cli.options import run_config
    from lengthbench.reporting.efficiency import run_efficiency

    configs = [run_config(args, method=name) for name in parse_names(args.methods, "--methods")]
    lengths = configs[0].lengths  # parsed once, against the dataset's protocol
    run_efficiency(configs, lengths, args.device, args.batch_size, args.scenes, args.repeats, args.warmup,
                   args.threads, args.ratio_to or None)
    return 0
