"""The ``lengthbench`` command line: one module per subcommand, assembled here.

Subcommands: ``run``, ``eval``, ``predict``, ``compare``, ``efficiency``, ``tables``, ``claims``,
``doubling``, ``plot``, ``runs``, ``data``, ``list``. Each module has ``add_parser(subparsers)`` and a
command that turns the parsed strings into typed values once (``cli.options.run_config``) and calls the engine or
reporting. User errors (unknown names, impossible lengths, missing data, a path that cannot be
written or read: an ``OSError`` naming a file) print one line ``error: ...`` and exit with status 2,
never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence

from lengthbench import __version__
from lengthbench.cli import (
    claims,
    compare,
    data,
    doubling,
    efficiency,
    evaluate,
    listing,
    plot,
    predict,
    run,
    runs,
    tables,
)
from lengthbench.core.errors import UserError
from lengthbench.core.registry import UnknownNameError
from lengthbench.engine.allocator import retain_freed_memory

__all__ = ["main", "build_parser"]

SUBCOMMANDS = (run, evaluate, predict, compare, efficiency, tables, claims, doubling, plot, runs, data, listing)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lengthbench",
        description="Benchmark harness for observation-length-robust motion forecasting.",
    )
    parser.add_argument("--version", action="version", version=f"lengthbench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    retain_freed_memory()  # every subcommand that trains or scores gains (engine/allocator.py)
    try:
        return int(args.func(args) or 0)
    except (UserError, UnknownNameError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`lengthbench list | head`): not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as error:
        if error.filename is None:  # not about a path the user named: a real failure, keep its traceback
            raise
        # a path that cannot be written or read as asked (a file where a folder is needed, no permission, …)
        print(f"error: {error.filename}: {error.strerror or error}; check the path (a folder where a file is "
              "expected or the reverse, permissions, free space) and rerun", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; rerun the same command to continue from the last checkpoint "
              "(--restart starts over)", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
