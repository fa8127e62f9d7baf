"""``predict`` (photos, folders, videos) and ``serve`` (the local web page)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from reflectdepth.cli.common import (
    PREDICT_CHOICES,
    add_intrinsics_args,
    add_model_args,
    add_refine_args,
    check_positive,
    check_refine_args,
    intrinsics_spec,
    model_kwargs,
)
from reflectdepth.errors import UserError

if TYPE_CHECKING:
    from reflectdepth.intrinsics import IntrinsicsSpec

# Mirror reflectdepth.temporal (not imported: it imports torch); a test checks they agree.
TEMPORAL_FILTERS = ("none", "plane", "plane+level")
DEFAULT_TEMPORAL_FILTER = "plane+level"
DEFAULT_FILTER_TIME = 0.25


def add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict",
        help="depth, water mask, plane and point cloud for images",
        description="Predict depth for an image, the images of a folder, a list of files, or "
        "videos. Writes NAME_depth.npy (float32, input HxW; metres with --camera-height, else "
        "relative units), NAME_depth.png (colour, with colour bar), NAME_mask.png, NAME.ply "
        "(coloured point cloud), NAME.json (plane, K, scale, unit) and NAME_figure.png "
        "(image | mask | depth) per image. A video (.mp4, .mov, .avi, .mkv, .m4v; given as a "
        "file, not in a folder) writes NAME_depth.mp4 (colour depth at the input's size, its "
        "fps / --every, one frame per processed frame, a steady colour range) and NAME.jsonl "
        "(one line per frame: frame, time, plane, K, scale, unit, sources, checks, colour "
        "range, filter state); with --outputs also NAME_mask.mp4 (mask), NAME_figure.mp4 "
        "(figure), NAME_frames/FFFFFF_depth.npy (depth) and NAME_frames/FFFFFF.ply (ply). "
        "A single bad input is an error and writes nothing; with several inputs a bad one is "
        "skipped with a warning and the exit status is 1.",
    )
    p.add_argument(
        "inputs", nargs="+", metavar="IMAGE|DIR|VIDEO",
        help="image files and/or folders of images, or video files",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    add_model_args(p, precision="auto")
    p.add_argument(
        "--mask", help="water mask overriding the segmentation (a file used for every image "
        "and every frame of a video, or a folder holding NAME.png per image); water = nonzero",
    )  # fmt: skip
    p.add_argument(
        "--camera-height", type=float, metavar="M",
        help="camera height above the water in metres: metric depth (scale = h / d)",
    )  # fmt: skip
    add_intrinsics_args(p)
    p.add_argument(
        "--no-exif", action="store_true",
        help="ignore the EXIF 35 mm focal length (used when neither --fov nor --intrinsics)",
    )  # fmt: skip
    add_refine_args(p, "test-time refinement steps on each image (self-supervised; e.g. 200)")
    p.add_argument("--ply-stride", type=int, default=1, help="keep every N-th row/column in PLY")
    p.add_argument(
        "--outputs", default=None, metavar="LIST",
        help="comma-separated outputs to write per photo: depth (NAME_depth.npy), png "
        "(NAME_depth.png, colour with a colour bar), mask (NAME_mask.png), ply (NAME.ply), "
        "json (NAME.json), figure (NAME_figure.png), or all; default: all. Per video: png = "
        "NAME_depth.mp4, json = NAME.jsonl, mask = NAME_mask.mp4, figure = NAME_figure.mp4, "
        "depth and ply = one file per frame in NAME_frames/; default: png,json",
    )  # fmt: skip
    video = p.add_argument_group("videos")
    video.add_argument(
        "--every", type=int, default=None, metavar="N",
        help="process every N-th frame of a video (default 1; the output fps is the input's / N)",
    )  # fmt: skip
    video.add_argument(
        "--max-frames", type=int, default=None, metavar="M",
        help="process at most M frames of a video",
    )  # fmt: skip
    video.add_argument(
        "--temporal-filter", choices=TEMPORAL_FILTERS, default=None,
        help="smooth the water plane across a video's frames (an alpha-beta filter of the "
        "normal on the sphere with outlier rejection, and of log distance; the water re-"
        "completed with the filtered plane), plane+level also the dry depth's level; "
        f"default: {DEFAULT_TEMPORAL_FILTER} (BENCHMARKS.md, 'Video')",
    )  # fmt: skip
    video.add_argument(
        "--filter-time", type=float, default=None, metavar="S",
        help=f"the filter's time constant in seconds (default {DEFAULT_FILTER_TIME:g})",
    )  # fmt: skip
    p.add_argument(
        "--runtime", choices=["auto", "torch", "onnx"], default="auto",
        help="onnx: the whole pipeline on onnxruntime without torch (start-up ~1.5 s instead "
        "of ~5 s; the graphs are exported once, with torch, into ~/.cache/reflectdepth or "
        "$REFLECTDEPTH_CACHE; results equal torch's to ~2e-5); torch: PyTorch (bit-identical "
        "to the Python API's Predictor); auto (default): onnx on the CPU without --refine "
        "unless bf16 is asked for or native (--precision auto on a bf16 CPU), else torch",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_predict)


def make_predictor(args: argparse.Namespace) -> Any:
    """``predict``'s predictor: the torch-free :class:`~reflectdepth.lean.LeanPredictor` for
    ``--runtime onnx`` on the CPU without ``--refine`` (and for ``auto`` where the precision
    is fp32 or auto too), else the torch :class:`~reflectdepth.predictor.Predictor`."""
    plain = args.refine == 0 and str(args.device) == "cpu"
    if args.runtime == "auto":
        from reflectdepth.runtime import NATIVE_BF16_FLAGS, cpu_flags

        bf16 = args.precision == "bf16" or (
            args.precision == "auto" and bool(cpu_flags() & NATIVE_BF16_FLAGS)
        )  # where bf16 is asked for or native, the torch runtime runs it (2x faster networks)
        args.runtime = "onnx" if plain and not bf16 and args.precision != "fp16" else "torch"
    if args.runtime == "onnx" and plain:
        from reflectdepth.lean import LeanPredictor

        choices = {key: getattr(args, key, None) for key in PREDICT_CHOICES}

        def log(line: str) -> None:
            print(f"reflectdepth: {line}", file=sys.stderr)

        return LeanPredictor.from_weights(args.weights, args.size, log=log, **choices)
    from reflectdepth.predictor import Predictor

    return Predictor.from_weights(
        args.weights, args.device, args.size, runtime=args.runtime, **model_kwargs(args)
    )


def _run_predict(args: argparse.Namespace) -> int:
    from reflectdepth.outputs import find_images, parse_outputs, predict_files
    from reflectdepth.video_io import is_video

    videos = [Path(p) for p in args.inputs if is_video(p) and not Path(p).is_dir()]
    if videos and len(videos) != len(args.inputs):
        raise UserError("give videos and photos (or folders) to separate predict commands")
    for flag in ("every", "max_frames", "temporal_filter", "filter_time"):
        if getattr(args, flag) is not None and not videos:
            raise UserError(f"--{flag.replace('_', '-')} is for videos")
    check_positive("--camera-height", args.camera_height)
    check_refine_args(args)
    if args.ply_stride < 1:
        raise UserError(f"--ply-stride must be >= 1, got {args.ply_stride}")
    spec = intrinsics_spec(args)
    if videos:
        return _run_predict_videos(args, videos, spec)
    outputs = parse_outputs(args.outputs)
    if args.mask is not None and not Path(args.mask).exists():
        raise UserError(f"--mask {args.mask}: file not found")
    if args.mask is not None and Path(args.mask).is_file():
        from reflectdepth.io import read_mask

        read_mask(args.mask)  # an unreadable mask fails before anything is written
    files = find_images(args.inputs)
    predictor = make_predictor(args)
    single = len(files) == 1

    def warn(path: Path, message: str) -> None:
        print(f"reflectdepth predict: warning: skipped {path}: {message}", file=sys.stderr)

    written, failures = predict_files(
        predictor, files, args.out, mask=args.mask, camera_height=args.camera_height,
        fov=args.fov, intrinsics=spec, use_exif=not args.no_exif, refine_steps=args.refine,
        refine_lr=args.refine_lr, ply_stride=args.ply_stride,
        progress=not args.no_progress and not single,
        refine_progress=not args.no_progress and args.refine > 0, skip_bad=not single,
        on_skip=warn, meta={"weights": predictor.source or None}, outputs=outputs,
    )  # fmt: skip
    print(f"wrote outputs for {len(written)} image(s) to {args.out}")
    if failures:
        print(
            f"reflectdepth predict: error: {len(failures)} of {len(files)} images failed "
            "(see the warnings above)",
            file=sys.stderr,
        )
        return 1
    return 0


def add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="a local web page: a photo in, its depth, water, plane and point cloud out",
        description="Serve a web page (Gradio; pip install 'reflectdepth[web]') that predicts "
        "an uploaded photo: the water mask over it, the colour depth, the water plane, a 3D "
        "view of the point cloud, the depth .npy, PLY and JSON to download, and the time of "
        "each stage. One model is loaded per server (the one predict builds for the same "
        "flags); requests run one at a time. Ctrl-C or SIGTERM stops it.",
    )
    p.add_argument(
        "--host", default="127.0.0.1",
        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 opens it "
        "to the network)",
    )  # fmt: skip
    p.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    add_model_args(p, precision="auto")
    p.add_argument(
        "--runtime", choices=["auto", "torch", "onnx"], default="auto",
        help="as predict's: auto (default) runs onnxruntime on the CPU, torch elsewhere; "
        "refinement steps on the page always run torch (loaded on first use)",
    )  # fmt: skip
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from reflectdepth import serve

    if not 0 < args.port < 65536:
        raise UserError(f"--port must be in 1..65535, got {args.port}")
    if not serve.gradio_available():
        raise UserError(serve.INSTALL_HINT)
    for path in args.weights or ():
        if not Path(path).is_file():
            raise UserError(f"--weights {path}: file not found")
    args.refine = 0
    refine_args = argparse.Namespace(**{**vars(args), "runtime": "torch", "refine": 1})

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    return serve.serve(
        lambda: make_predictor(args), lambda: make_predictor(refine_args), args.host, args.port, log
    )


def _run_predict_videos(
    args: argparse.Namespace, videos: list[Path], spec: IntrinsicsSpec | None
) -> int:
    """``predict`` on video files, one after the other with one predictor."""
    from reflectdepth.outputs import parse_outputs
    from reflectdepth.video import DEFAULT_VIDEO_OUTPUTS, predict_video

    every = 1 if args.every is None else args.every
    if every < 1:
        raise UserError(f"--every must be >= 1, got {every}")
    if args.max_frames is not None and args.max_frames < 1:
        raise UserError(f"--max-frames must be >= 1, got {args.max_frames}")
    filter_time = DEFAULT_FILTER_TIME if args.filter_time is None else args.filter_time
    check_positive("--filter-time", filter_time)
    outputs = parse_outputs(DEFAULT_VIDEO_OUTPUTS if args.outputs is None else args.outputs)
    if args.mask is not None and not Path(args.mask).is_file():
        what = "is a folder; for a video give one mask file" if Path(args.mask).is_dir() else (
            "file not found")  # fmt: skip
        raise UserError(f"--mask {args.mask}: {what}")
    stems = [v.stem for v in videos]
    if len(set(stems)) != len(stems):
        raise UserError("two videos of the same name would write the same outputs")
    predictor = make_predictor(args)
    failures = 0
    for path in videos:
        try:
            result = predict_video(
                predictor, path, args.out, outputs=outputs, every=every,
                max_frames=args.max_frames, fov=args.fov, intrinsics=spec, mask=args.mask,
                camera_height=args.camera_height, refine_steps=args.refine,
                refine_lr=args.refine_lr,
                temporal_filter=args.temporal_filter or DEFAULT_TEMPORAL_FILTER,
                filter_time=filter_time, ply_stride=args.ply_stride,
                progress=not args.no_progress, meta={"weights": predictor.source or None},
            )  # fmt: skip
        except UserError as exc:
            if len(videos) == 1:
                raise
            failures += 1
            print(f"reflectdepth predict: warning: skipped {path}: {exc}", file=sys.stderr)
            continue
        resized = f", {result.resized} resized to the first frame's size" if result.resized else ""
        print(f"wrote {result.frames} frames of {path.name} ({result.fps:g} fps{resized}) to "
              f"{args.out}")  # fmt: skip
    if failures:
        print(
            f"reflectdepth predict: error: {failures} of {len(videos)} videos failed "
            "(see the warnings above)",
            file=sys.stderr,
        )
        return 1
    return 0
