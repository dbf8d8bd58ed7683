"""The ``cell`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def _cmd_demo(_args: argparse.Namespace) -> int:
    print(
        "cell demo: not available yet. The demo needs the simulated cell (issue #3), the\n"
        "tracker (#4), the controller (#5), the runtime (#6) and the API (#7); only the\n"
        "GA(2) core (cell/lie.py) exists so far. Try `cell bench lie` meanwhile.",
        file=sys.stderr,
    )
    return 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from cell import bench

    return bench.run(args.name)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser for every ``cell`` sub-command."""
    from cell.bench import BENCHMARKS

    parser = argparse.ArgumentParser(
        prog="cell", description="Cell controller for uncalibrated 6-DOF visual servoing."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the main job on the simulated cell")
    demo.set_defaults(func=_cmd_demo)

    from cell import local

    local.add_commands(sub)

    bench = sub.add_parser("bench", help="run a benchmark and print its figures")
    bench.add_argument("name", choices=[*BENCHMARKS, "all"], help="which benchmark")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cell`` console script; returns the process exit code."""
    args = build_parser().parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
