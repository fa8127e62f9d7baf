"""What several commands share: sizes, positive numbers, the model and intrinsics flags."""

from __future__ import annotations

import argparse
import math
import sys
from typing import TYPE_CHECKING

from reflectdepth.errors import UserError

if TYPE_CHECKING:  # the CLI imports the library lazily (start-up time)
    from reflectdepth.intrinsics import IntrinsicsSpec


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` into ``(width, height)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH (e.g. 512x256), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def check_positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{name} must be a positive number, got {value}")


def add_model_args(p: argparse.ArgumentParser, precision: str = "fp32") -> None:
    p.add_argument(
        "--weights",
        action="append",
        metavar="PATH",
        help="exported model (NAME.safetensors + NAME.json); repeat to merge a segmentation "
        "and a depth export (default: the shipped model)",
    )
    p.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda, cuda:1")
    p.add_argument(
        "--size", type=parse_size, default=None, metavar="WxH",
        help="network input size (default: the size the model was trained at)",
    )  # fmt: skip
    p.add_argument(
        "--precision", choices=["auto", "fp32", "bf16", "fp16"], default=precision,
        help=f"network arithmetic (default: {precision}): fp32; bf16 autocast with "
        "channels-last (CPUs with native bf16: about 2x faster, AbsRel within 0.2 %%, "
        "BENCHMARKS.md); fp16 on CUDA; auto = bf16 where the CPU or GPU has native bf16, "
        "else fp32",
    )  # fmt: skip
    p.add_argument(
        "--plane", choices=["network", "reflection"], default=None,
        help="the water plane's normal: from the pose network (the paper) or from the "
        "photo's reflection (SIFT matches and their epipole; no network, ~35 ms; the "
        "network's where too few matches agree); default: what the model was trained with",
    )  # fmt: skip
    p.add_argument(
        "--level", choices=["network", "photometric", "stereo"], default=None,
        help="the dry depth's overall level: the network's own, each photo's photometric "
        "level (a plane sweep of its reflection through the water plane; ~55 ms), or the "
        "median of its reflection stereo depth (OpenCV SGBM through the reflection's plane; "
        "the photometric level where the plane is the network's or too little matches); "
        "default: what the model was trained with (adapt's bundles: stereo)",
    )  # fmt: skip
    p.add_argument(
        "--fuse", choices=["none", "stereo"], default=None,
        help="stereo: correct the dry depth towards the reflection's stereo depth where it "
        "has matches (a smooth factor; photos with the network's plane are left alone; "
        "~5 ms on top of the stereo level); default: the model's (the shipped model: stereo)",
    )  # fmt: skip
    p.add_argument(
        "--depth-slope", type=float, default=None, metavar="B",
        help="the dry depth's range: the network's log depth scaled by B about its median "
        "(B < 1 brings near and far closer together; adapt measures B on your photos' "
        "reflections, folder_slope in its summary.json, and trains with it); default: the "
        "model's (the shipped model: 1)",
    )  # fmt: skip
    p.add_argument(
        "--tta", choices=["none", "flip"], default=None,
        help="test-time augmentation of the depth net: flip averages its depth with that of "
        "the left-right flipped photo (one more depth forward, ~8 %% of a photo's time; "
        "dry AbsRel about 2 %% lower on our scenes); none runs it once (the paper); "
        "default: the model's (flip unless its bundle says otherwise)",
    )  # fmt: skip
    p.add_argument(
        "--shoreline", choices=["on", "off"], default=None,
        help="on: where the land meets the water (the dry pixels just above the water "
        "mask's upper edges) its depth is the plane's; --level stereo takes the dry depth's "
        "level from those pixels first (then from the stereo depth, then the photometric "
        "sweep) and --fuse stereo corrects towards them too (under 1 ms; water AbsRel about "
        "25 %% lower on our scenes, findings §23); off: the stereo depth alone; default: the "
        "model's (on unless its bundle says otherwise)",
    )  # fmt: skip
    p.add_argument(
        "--mask-fill", choices=["off", "reflection"], default=None,
        help="reflection: land below the horizon that the reflection shows to be a "
        "reflection (a dry SIFT keypoint matched there on its epipolar line) becomes water, "
        "with its connected region of water probability >= 0.2 (for calm water mirroring "
        "its shore so clearly that the segmentation takes it for land; no extra SIFT, one "
        "more descriptor match); off: the segmentation's mask; default: the model's "
        "(reflection unless its bundle says otherwise)",
    )  # fmt: skip


#: The prediction options the shared arguments above give (None = the model's default).
PREDICT_CHOICES = ("plane", "level", "fuse", "depth_slope", "tta", "shoreline", "mask_fill")


def model_kwargs(args: argparse.Namespace) -> dict:
    """Predictor options from ``--precision`` (bf16/fp16 run channels-last, the measured pair;
    ``auto`` resolved for ``--device`` and ``--runtime`` first)."""
    from reflectdepth.predict_options import resolve_precision

    precision = resolve_precision(args.precision, args.device, getattr(args, "runtime", "torch"))
    options = {"precision": precision, "channels_last": precision != "fp32"}
    choices = {key: getattr(args, key, None) for key in PREDICT_CHOICES}
    return {**options, **choices}


def add_intrinsics_args(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument("--fov", type=float, metavar="DEG", help="horizontal field of view")
    group.add_argument(
        "--intrinsics", metavar="JSON",
        help='K as [[fx,0,cx],[0,fy,cy],[0,0,1]], {"K": ...} or {"fx","fy","cx","cy"}, '
        'optionally with "width"/"height" of the image it is for',
    )  # fmt: skip


def intrinsics_spec(args: argparse.Namespace) -> IntrinsicsSpec | None:
    """Validate ``--fov`` and read ``--intrinsics`` (an IntrinsicsSpec, or ``None``) before
    any work starts."""
    from reflectdepth.intrinsics import intrinsics_from_fov, load_intrinsics

    if args.fov is not None:
        intrinsics_from_fov(64, 64, args.fov)  # validates the value
    return load_intrinsics(args.intrinsics) if args.intrinsics else None


def add_refine_args(p: argparse.ArgumentParser, text: str) -> None:
    """``--refine STEPS`` (help ``text``) and ``--refine-lr``."""
    from reflectdepth.predict_options import REFINE_LR, REFINE_STEREO_LR

    default = f"{REFINE_LR:g}"
    if REFINE_STEREO_LR != REFINE_LR:
        default += f" for the photometric objective, {REFINE_STEREO_LR:g} for the stereo one"
    p.add_argument("--refine", type=int, default=0, metavar="STEPS", help=text)
    p.add_argument(
        "--refine-lr", type=float, default=None,
        help=f"refinement Adam learning rate (default: {default})",
    )  # fmt: skip


def check_refine_args(args: argparse.Namespace) -> None:
    """``--refine`` >= 0 and ``--refine-lr`` positive, before any work starts."""
    if args.refine < 0:
        raise UserError(f"--refine must be >= 0, got {args.refine}")
    check_positive("--refine-lr", args.refine_lr)


def command_line() -> str:
    return " ".join(["reflectdepth", *sys.argv[1:]]) if sys.argv else "reflectdepth"
