"""``omgs``: the engine's command line (offline runs, evaluation, synthetic data, weights, benchmarks).

One module per sub-command: its arguments (``add_parser``) and its entry point (``cmd_*``), which imports the library
code it calls lazily, so ``omgs --help`` stays fast. The work itself lives in the library modules, never here.
"""

from __future__ import annotations

import argparse
import sys

from . import bench_device, bench_mapping, bench_render, bench_semantics, bench_track, config, eval, run, synth, weights
from .bench_semantics import BENCH_SEGMENTERS

__all__ = ["BENCH_SEGMENTERS", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="omgs", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (run, eval, synth, weights, config):
        command.add_parser(sub)
    bench = sub.add_parser("bench", help="benchmarks (print numbers, assert nothing)")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    for command in (bench_render, bench_track, bench_semantics, bench_device, bench_mapping):
        command.add_parser(bsub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["bench", "mapping"]:  # its own parser (python -m omgs_engine.bench.mapping), all arguments to it
        return bench_mapping.main(argv[2:])
    args = build_parser().parse_args(argv)
    from ..allocator import tune_allocator

    tune_allocator()
    try:
        return int(args._handler(args) or 0)
    except (FileNotFoundError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"omgs {args.command}: error: {_user_message(exc)}", file=sys.stderr)
        return 2


def _user_message(exc: Exception) -> str:
    """The error as a user reads it: a config's validation error as ``key: problem`` (see validation_problems)."""
    from ..config import validation_problems

    problems = validation_problems(exc)
    return str(exc) if problems is None else f"invalid configuration: {problems}"


if __name__ == "__main__":
    sys.exit(main())
