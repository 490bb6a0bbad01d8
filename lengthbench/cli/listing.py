"""``lengthbench list``: the registered methods, backbones and datasets (imports none of them)."""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("list", help="list registered methods, backbones and datasets",
                            description="Print every registered method, backbone and dataset.")
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.registry import BACKBONES, DATASETS, METHODS

    for title, registry in (("methods", METHODS), ("backbones", BACKBONES), ("datasets", DATASETS)):
        print(f"{title}: {', '.join(registry.names()) or '(none)'}")
    return 0
