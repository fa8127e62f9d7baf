"""Command-line interface: the only package that parses arguments or prints.

Every command is a thin call into the library, one module per kind of job
(:mod:`~reflectdepth.cli.predict`: predict and serve; :mod:`~reflectdepth.cli.train`:
synth, train-seg / train-depth, adapt and demo; :mod:`~reflectdepth.cli.tools`: evaluate,
bench and export; :mod:`~reflectdepth.cli.common`: the flags they share). Errors the user
can fix (:class:`reflectdepth.errors.UserError`, missing files, bad values) become one line
on stderr and exit status 1; set ``REFLECTDEPTH_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from reflectdepth import __version__
from reflectdepth.cli.predict import (
    DEFAULT_FILTER_TIME,
    DEFAULT_TEMPORAL_FILTER,
    TEMPORAL_FILTERS,
    add_predict,
    add_serve,
)
from reflectdepth.cli.tools import (
    BENCH_EXTRA_LEVERS,
    BENCH_LEVERS,
    BENCH_STAGES,
    add_bench,
    add_evaluate,
    add_export,
)
from reflectdepth.cli.train import add_adapt, add_demo, add_synth, add_training
from reflectdepth.errors import UserError

__all__ = [
    "BENCH_EXTRA_LEVERS",
    "BENCH_LEVERS",
    "BENCH_STAGES",
    "DEFAULT_FILTER_TIME",
    "DEFAULT_TEMPORAL_FILTER",
    "TEMPORAL_FILTERS",
    "build_parser",
    "main",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reflectdepth",
        description="Self-supervised monocular depth on water scenes via specular reflection.",
    )
    parser.add_argument("--version", action="version", version=f"reflectdepth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_synth(sub)
    add_training(sub)
    add_predict(sub)
    add_evaluate(sub)
    add_adapt(sub)
    add_demo(sub)
    add_serve(sub)
    add_bench(sub)
    add_export(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None:  # a real command line: set up the allocator and BLAS (reflectdepth.runtime)
        from reflectdepth.runtime import maybe_reexec, single_threaded_numpy_blas

        single_threaded_numpy_blas()
        try:
            maybe_reexec()
        except UserError as exc:
            print(f"reflectdepth: error: {exc}", file=sys.stderr)
            return 1
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra and getattr(args, "command", None) == "adapt":
        # adapt PHOTOS --out RUN key=value: argparse gives positionals after options back
        if all("=" in item and not item.startswith("-") for item in extra):
            args.overrides = [*args.overrides, *extra]
            extra = []
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        resumable = args.command in ("adapt", "train-seg", "train-depth")
        hint = f"; --resume continues {args.out}/last.ckpt" if resumable else ""
        print(f"reflectdepth: interrupted{hint}", file=sys.stderr)
        return 130
    except (UserError, FileNotFoundError, NotADirectoryError, PermissionError, ValueError) as exc:
        if os.environ.get("REFLECTDEPTH_DEBUG"):
            raise
        print(f"reflectdepth {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - the contract is one line, never a traceback
        if os.environ.get("REFLECTDEPTH_DEBUG"):
            raise
        print(
            f"reflectdepth {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(set REFLECTDEPTH_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1
