"""Command-line interface: the only module that parses arguments or prints.

Every command is a thin call into the library. Errors the user can fix
(:class:`reflectdepth.errors.UserError`, missing files, bad values) become one line on
stderr and exit status 1; set ``REFLECTDEPTH_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

from reflectdepth import __version__
from reflectdepth.errors import UserError

Handler = Callable[[argparse.Namespace], int]


def _not_implemented(name: str) -> Handler:
    def run(args: argparse.Namespace) -> int:
        print(f"reflectdepth {name}: not implemented yet", file=sys.stderr)
        return 2

    return run


def _size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` into ``(width, height)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH (e.g. 512x256), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="generate synthetic water-reflection scenes with GT")
    p.add_argument("out", help="output dataset folder (DESIGN.md §4 layout)")
    p.add_argument("--num", type=int, required=True, help="number of scenes")
    p.add_argument("--size", type=_size, default=(512, 256), help="image size WxH")
    p.add_argument("--seed", type=int, default=0, help="random seed (deterministic)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument(
        "--test-fraction", type=float, default=0.2, help="fraction of scenes in splits/test.txt"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from reflectdepth.data.synth import write_dataset

    if args.num <= 0:
        raise UserError(f"--num must be positive, got {args.num}")
    if not 0.0 <= args.test_fraction < 1.0:
        raise UserError(f"--test-fraction must be in [0, 1), got {args.test_fraction}")
    out = write_dataset(
        args.out,
        args.num,
        size=args.size,
        seed=args.seed,
        workers=args.workers,
        progress=not args.no_progress,
        test_fraction=args.test_fraction,
    )
    print(f"wrote {args.num} scenes to {out}")
    return 0


def _add_stubs(sub: argparse._SubParsersAction) -> None:
    stubs = {
        "train-seg": "train the water-segmentation U-Net (Dice loss)",
        "train-depth": "train depth + pose self-supervised on the reflection",
        "predict": "depth, water mask, plane and point cloud for images",
        "evaluate": "the paper's metric tables on a dataset with GT",
        "bench": "parameters, FLOPs and latency per stage",
        "demo": "run the shipped default model on generated scenes",
        "export": "export the networks to ONNX",
    }
    for name, text in stubs.items():
        p = sub.add_parser(name, help=f"{text} (not implemented yet)")
        p.set_defaults(func=_not_implemented(name))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reflectdepth",
        description="Self-supervised monocular depth on water scenes via specular reflection.",
    )
    parser.add_argument("--version", action="version", version=f"reflectdepth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_synth(sub)
    _add_stubs(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("reflectdepth: interrupted", file=sys.stderr)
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


if __name__ == "__main__":
    sys.exit(main())
