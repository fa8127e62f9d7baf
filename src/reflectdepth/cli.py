"""Command-line interface: the only module that parses arguments or prints.

Every command is a thin call into the library. Errors the user can fix
(:class:`reflectdepth.errors.UserError`, missing files, bad values) become one line on
stderr and exit status 1; set ``REFLECTDEPTH_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from reflectdepth import DEMO_SEED, __version__
from reflectdepth.errors import UserError

if TYPE_CHECKING:  # the CLI imports the library lazily (start-up time)
    from reflectdepth.intrinsics import IntrinsicsSpec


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
    p.add_argument(
        "--generator",
        type=int,
        choices=(1, 2),
        default=1,
        help="generator version: 1 = the scenes of every figure up to December 2026 "
        "(default, bit-identical), 2 = more varied content (canals, taller towns, bridges, "
        "boats, more trees, mountains)",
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
        generator=args.generator,
    )
    print(f"wrote {args.num} scenes to {out}")
    return 0


def _positive_float(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{name} must be a positive number, got {value}")


def _add_model_args(p: argparse.ArgumentParser, precision: str = "fp32") -> None:
    p.add_argument(
        "--weights",
        action="append",
        metavar="PATH",
        help="exported model (NAME.safetensors + NAME.json); repeat to merge a segmentation "
        "and a depth export (default: the shipped model)",
    )
    p.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda, cuda:1")
    p.add_argument(
        "--size", type=_size, default=None, metavar="WxH",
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


#: The prediction options the shared arguments above give (None = the model's default).
PREDICT_CHOICES = ("plane", "level", "fuse", "depth_slope")


def _model_kwargs(args: argparse.Namespace) -> dict:
    """Predictor options from ``--precision`` (bf16/fp16 run channels-last, the measured pair;
    ``auto`` resolved for ``--device`` and ``--runtime`` first)."""
    from reflectdepth.predict_options import resolve_precision

    precision = resolve_precision(args.precision, args.device, getattr(args, "runtime", "torch"))
    options = {"precision": precision, "channels_last": precision != "fp32"}
    choices = {key: getattr(args, key, None) for key in PREDICT_CHOICES}
    return {**options, **choices}


def _add_intrinsics_args(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument("--fov", type=float, metavar="DEG", help="horizontal field of view")
    group.add_argument(
        "--intrinsics", metavar="JSON",
        help='K as [[fx,0,cx],[0,fy,cy],[0,0,1]], {"K": ...} or {"fx","fy","cx","cy"}, '
        'optionally with "width"/"height" of the image it is for',
    )  # fmt: skip


def _intrinsics_spec(args: argparse.Namespace) -> IntrinsicsSpec | None:
    """Validate ``--fov`` and read ``--intrinsics`` (an IntrinsicsSpec, or ``None``) before
    any work starts."""
    from reflectdepth.intrinsics import intrinsics_from_fov, load_intrinsics

    if args.fov is not None:
        intrinsics_from_fov(64, 64, args.fov)  # validates the value
    return load_intrinsics(args.intrinsics) if args.intrinsics else None


def _add_predict(sub: argparse._SubParsersAction) -> None:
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
    _add_model_args(p, precision="auto")
    p.add_argument(
        "--mask", help="water mask overriding the segmentation (a file used for every image "
        "and every frame of a video, or a folder holding NAME.png per image); water = nonzero",
    )  # fmt: skip
    p.add_argument(
        "--camera-height", type=float, metavar="M",
        help="camera height above the water in metres: metric depth (scale = h / d)",
    )  # fmt: skip
    _add_intrinsics_args(p)
    p.add_argument(
        "--no-exif", action="store_true",
        help="ignore the EXIF 35 mm focal length (used when neither --fov nor --intrinsics)",
    )  # fmt: skip
    p.add_argument(
        "--refine", type=int, default=0, metavar="STEPS",
        help="test-time refinement steps on each image (self-supervised; e.g. 200)",
    )  # fmt: skip
    p.add_argument(
        "--refine-lr",
        type=float,
        default=None,
        help="refinement Adam learning rate (default: 1e-5)",
    )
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


def _predictor(args: argparse.Namespace) -> Any:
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
        args.weights, args.device, args.size, runtime=args.runtime, **_model_kwargs(args)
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
    _positive_float("--camera-height", args.camera_height)
    if args.refine < 0:
        raise UserError(f"--refine must be >= 0, got {args.refine}")
    _positive_float("--refine-lr", args.refine_lr)
    if args.ply_stride < 1:
        raise UserError(f"--ply-stride must be >= 1, got {args.ply_stride}")
    spec = _intrinsics_spec(args)
    if videos:
        return _run_predict_videos(args, videos, spec)
    outputs = parse_outputs(args.outputs)
    if args.mask is not None and not Path(args.mask).exists():
        raise UserError(f"--mask {args.mask}: file not found")
    if args.mask is not None and Path(args.mask).is_file():
        from reflectdepth.io import read_mask

        read_mask(args.mask)  # an unreadable mask fails before anything is written
    files = find_images(args.inputs)
    predictor = _predictor(args)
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


def _add_serve(sub: argparse._SubParsersAction) -> None:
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
    _add_model_args(p, precision="auto")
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
        lambda: _predictor(args), lambda: _predictor(refine_args), args.host, args.port, log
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
    _positive_float("--filter-time", filter_time)
    outputs = parse_outputs(DEFAULT_VIDEO_OUTPUTS if args.outputs is None else args.outputs)
    if args.mask is not None and not Path(args.mask).is_file():
        what = "is a folder; for a video give one mask file" if Path(args.mask).is_dir() else (
            "file not found")  # fmt: skip
        raise UserError(f"--mask {args.mask}: {what}")
    stems = [v.stem for v in videos]
    if len(set(stems)) != len(stems):
        raise UserError("two videos of the same name would write the same outputs")
    predictor = _predictor(args)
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


def _add_adapt(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "adapt",
        help="adapt the model to your own unlabeled photos (self-supervised)",
        description="Self-supervised adaptation to a folder of unlabeled photos of water "
        "scenes (or a dataset's rgb/ with the K of its cameras.json; nothing else is read). "
        "Starts from the shipped model (or --init), takes the water from its segmentation, "
        "and fine-tunes the depth network on each photo's reflection: the stereo depth of the "
        "dry pixels the water mirrors, with the initial model's shape kept elsewhere. Writes "
        "RUN/model.safetensors + model.json (for predict/evaluate --weights), RUN/config.yaml, "
        "RUN/last.ckpt, RUN/summary.json and logs. Overrides are config keys as key=value "
        "(reflectdepth.training.config.AdaptConfig), e.g. lr=3e-5 prior_weight=0.5.",
    )
    p.add_argument("photos", metavar="PHOTOS", help="folder of photos (jpg/png...)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--init", metavar="PATH", help="model bundle to start from (default: shipped)")
    p.add_argument("--config", help="YAML of AdaptConfig keys")
    p.add_argument(
        "--max-minutes", type=float, metavar="M",
        help="wall-clock budget of the whole command (default 25)",
    )  # fmt: skip
    p.add_argument("--steps", type=int, metavar="N", help="optimisation steps (default 1500)")
    p.add_argument("--resume", action="store_true", help="continue RUN/last.ckpt")
    p.add_argument(
        "--statistics-only", action="store_true",
        help="only re-estimate the segmentation's BatchNorm statistics on the photos (seconds; "
        "no training): RUN/model.safetensors is the initial model with them",
    )  # fmt: skip
    _add_intrinsics_args(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    p.set_defaults(func=_run_adapt)


def _run_adapt(args: argparse.Namespace) -> int:
    from reflectdepth.training.adapt import adapt

    overrides = list(args.overrides)
    if args.max_minutes is not None:
        _positive_float("--max-minutes", args.max_minutes)
        overrides.append(f"max_minutes={args.max_minutes}")
    if args.steps is not None:
        if args.steps < 1:
            raise UserError(f"--steps must be >= 1, got {args.steps}")
        overrides.append(f"max_steps={args.steps}")
    spec = _intrinsics_spec(args)

    def warn(name: str, reason: str) -> None:
        print(f"reflectdepth adapt: warning: skipped {name}: {reason}", file=sys.stderr)

    summary = adapt(
        args.photos, args.out, init=args.init, config=args.config, overrides=overrides,
        resume=args.resume, fov=args.fov, intrinsics=spec, progress=not args.no_progress,
        on_skip=warn, statistics_only=args.statistics_only,
    )  # fmt: skip
    if summary.get("statistics_only"):
        print(
            f"segmentation BatchNorm statistics of {summary['seg_batchnorm_photos']} of "
            f"{summary['photos']} photos, {summary['minutes'] * 60:.0f} s; nothing trained\n"
            f"model for predict/evaluate: {Path(args.out) / 'model.safetensors'}"
        )
        return 0
    before, after = summary["loss_before"], summary["loss_after"]
    measured = summary.get("folder_slope")
    photos_range = "too few photos with stereo" if measured is None else f"{measured:.3f}"
    seg_photos = summary.get("seg_batchnorm_photos")
    seg = f"statistics of {seg_photos} photos"
    if seg_photos is None:
        seg = "initial statistics"
    elif seg_photos == 0:
        seg = "initial statistics (too few photos to take theirs)"
    print(
        f"adapted on {summary['used']} of {summary['photos']} photos "
        f"({summary['with_stereo_depth']} with reflection stereo depth, "
        f"{len(summary['skipped'])} skipped), {summary['steps']} steps "
        f"(stopped by {summary['stopped_by']}), {summary['minutes']:.1f} min\n"
        f"depth range: the photos' slope {photos_range}, the prior's kept with slope "
        f"{summary['prior_slope']:.3f}; segmentation BatchNorm: {seg}\n"
        f"loss {before['loss']:.4f} -> {after['loss']:.4f} (stereo {before['stereo']:.4f} -> "
        f"{after['stereo']:.4f}, prior {before['prior']:.4f} -> {after['prior']:.4f})\n"
        f"model for predict/evaluate: {Path(args.out) / 'model.safetensors'}"
    )
    return 0


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="the paper's metric tables on a dataset with GT",
        description="The paper's protocol (DESIGN.md §8): per-image median scaling, metrics "
        "averaged over images, for the entire image, the non-reflective region and the water "
        "region, segmentation scores, a metric-scale row when cameras.json gives camera "
        "heights, and oracle rows on request. The model sees only the image and K "
        "(cameras.json K when given, else the default).",
    )
    p.add_argument("--data", required=True, help="dataset folder (DESIGN.md §4 layout)")
    p.add_argument("--split", default="test", help="split name, or 'all' (default: test)")
    _add_model_args(p)
    p.add_argument("--gt-mask", action="store_true", help="add the oracle GT-mask rows")
    p.add_argument("--gt-plane", action="store_true", help="add the oracle GT-plane-normal rows")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument(
        "--per-image", metavar="FILE",
        help="write each image's metrics as CSV: one line per image and row (predicted, "
        "metric_scale, oracle_*), name first; the three regions' depth metrics, that photo's "
        "segmentation scores (predicted masks) and plane-normal error in degrees against the "
        "GT plane (predicted normals); an empty cell where a region has no pixel",
    )  # fmt: skip
    p.add_argument("--limit", type=int, default=None, help="evaluate the first N images only")
    p.add_argument(
        "--refine", type=int, default=0, metavar="STEPS",
        help="test-time refinement steps on every image (slow; compare with and without)",
    )  # fmt: skip
    p.add_argument(
        "--refine-lr",
        type=float,
        default=None,
        help="refinement Adam learning rate (default: 1e-5)",
    )
    p.add_argument(
        "--baseline", choices=["constant", "constant-plane", "photometric-level"], default=None,
        help="evaluate a baseline instead of a model: constant depth everywhere, or (with "
        "--gt-mask, in its oracle rows) constant dry depth + the level water plane (with "
        "--plane reflection: the plane from the reflection); photometric-level: the dry "
        "constant is each photo's own level from a plane sweep of its reflection (no learning)",
    )  # fmt: skip
    p.add_argument(
        "--baseline-depth", type=float, default=None, metavar="HEIGHTS",
        help="constant-plane: the dry depth in camera heights (default: the median of the "
        "training split's, from its first 200 images)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    from reflectdepth import evaluation

    if not Path(args.data).is_dir():
        raise UserError(f"--data {args.data}: dataset folder not found")
    if args.limit is not None and args.limit < 1:
        raise UserError(f"--limit must be >= 1, got {args.limit}")
    if args.refine < 0:
        raise UserError(f"--refine must be >= 0, got {args.refine}")
    if args.refine and args.baseline:
        raise UserError("--refine needs a model, not --baseline")
    _positive_float("--refine-lr", args.refine_lr)
    _positive_float("--baseline-depth", args.baseline_depth)
    if args.per_image and Path(args.per_image).is_dir():
        raise UserError(f"--per-image {args.per_image}: is a folder, expected a CSV file name")
    if args.baseline_depth is not None and args.baseline != "constant-plane":
        raise UserError("--baseline-depth is for --baseline constant-plane")
    if args.baseline == "constant":
        predictor: object = evaluation.ConstantDepthPredictor()
    elif args.baseline == "constant-plane":
        prior = args.baseline_depth
        if prior is None:
            prior = evaluation.dry_depth_prior(args.data, "train")
        plane = "reflection" if args.plane == "reflection" else "level"
        predictor = evaluation.ConstantDepthPredictor(prior, plane=plane)
    elif args.baseline == "photometric-level":
        plane = "reflection" if args.plane == "reflection" else "level"
        predictor = evaluation.ConstantDepthPredictor(plane=plane, photometric_level=True)
    else:
        from reflectdepth.predictor import Predictor

        predictor = Predictor.from_weights(
            args.weights, args.device, args.size, **_model_kwargs(args)
        )
    split = None if args.split == "all" else args.split
    result = evaluation.evaluate(
        predictor, args.data, split, gt_mask=args.gt_mask, gt_plane=args.gt_plane,
        limit=args.limit, refine_steps=args.refine, refine_lr=args.refine_lr,
        progress=not args.no_progress, per_image=bool(args.per_image),
        meta={"command": _command_line(), "weights": args.weights, "baseline": args.baseline},
    )  # fmt: skip
    records = result.pop("per_image", None)
    print(evaluation.format_tables(result))
    if args.json:
        evaluation.write_results(args.json, result)
        print(f"wrote {args.json}")
    if records is not None:
        evaluation.write_per_image_csv(args.per_image, records)
        print(f"wrote {args.per_image}")
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the shipped default model on generated scenes",
        description="Generate synthetic water scenes with GT into OUT/data, predict them "
        "(figures, depth maps, point clouds in OUT/predictions), evaluate and print the "
        "metric table (also OUT/metrics.json). A few minutes on two CPU cores.",
    )
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--num", type=int, default=6, help="number of scenes (default: 6)")
    p.add_argument(
        "--size", type=_size, default=(256, 128), metavar="WxH",
        help="scene image size (default: 256x128)",
    )  # fmt: skip
    p.add_argument("--weights", action="append", metavar="PATH", help="model (default: shipped)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument(
        "--seed", type=int, default=DEMO_SEED,
        help=f"scene generator seed (default: {DEMO_SEED}; the shipped model was trained on "
        "seed 0, so the demo's scenes are unseen)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from reflectdepth import evaluation
    from reflectdepth.demo import run_demo

    done = run_demo(
        args.out, args.num, args.size, args.weights, args.device, args.seed,
        progress=not args.no_progress,
    )  # fmt: skip
    if done.get("model", True) is None:
        print(
            "reflectdepth demo: no default model ships yet, so no model ran: wrote the "
            f"synthetic scenes ({done['data']}) and their ground-truth figures "
            f"({done['figures']}). Train a model (README, 'Training') and run "
            "`reflectdepth demo --weights RUN/model.safetensors`.",
            file=sys.stderr,
        )
        return 0
    print(evaluation.format_tables(done["result"]))
    print(f"scenes: {done['data']}\npredictions: {done['predictions']}\nmetrics: {done['metrics']}")
    return 0


def _add_training(sub: argparse._SubParsersAction) -> None:
    for name, text in (
        ("train-seg", "train the water-segmentation U-Net (Dice loss)"),
        ("train-depth", "train depth + pose self-supervised on the reflection"),
    ):
        p = sub.add_parser(
            name,
            help=text,
            description=f"{text[0].upper()}{text[1:]}. Writes RUN/config.yaml, checkpoints "
            "(last.ckpt, best.ckpt), logs and RUN/model.safetensors + model.json for predict. "
            "Overrides are config keys as key=value (YAML values), e.g. max_steps=500 lr=2e-4.",
        )
        p.add_argument("--data", required=True, help="dataset folder (DESIGN.md §4 layout)")
        p.add_argument("--out", required=True, help="run folder")
        p.add_argument("--config", help="YAML config (e.g. configs/cpu.yaml)")
        p.add_argument("--resume", action="store_true", help="continue RUN/last.ckpt")
        if name == "train-depth":
            p.add_argument(
                "--loss", choices=["passim+l1", "ssim+l1", "l1"], help="photometric loss"
            )
            p.add_argument("--kernel", type=int, help="SSIM/PASSIM window size (odd)")
            p.add_argument("--gaussian", action="store_true", help="Gaussian window weights")
            p.add_argument("--pose", choices=["free", "mirror"], help="pose parameterisation")
            p.add_argument(
                "--supervision", choices=["self", "gt"], help="self (reflection) or gt depth"
            )
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
        p.set_defaults(func=_run_train, kind=name)


def _run_train(args: argparse.Namespace) -> int:
    from reflectdepth import training

    overrides = list(args.overrides)
    if args.kind == "train-depth":
        for key in ("loss", "kernel", "pose", "supervision"):
            if getattr(args, key) is not None:
                overrides.append(f"{key}={getattr(args, key)}")
        if args.gaussian:
            overrides.append("gaussian=true")
        train = training.train_depth
    else:
        train = training.train_segmentation
    best = train(args.data, args.out, args.config, overrides, args.resume)
    print(f"checkpoint: {best}\nmodel for predict: {Path(args.out) / 'model.safetensors'}")
    return 0


# Mirror reflectdepth.temporal (not imported: it imports torch); a test checks they agree.
TEMPORAL_FILTERS = ("none", "plane", "plane+level")
DEFAULT_TEMPORAL_FILTER = "plane+level"
DEFAULT_FILTER_TIME = 0.25

# Mirrors reflectdepth.bench.STAGES / DEFAULT_LEVERS / LEVERS (not imported: it imports torch).
BENCH_STAGES = ("segmentation", "depth", "pose", "plane", "predict", "warp_loss", "train_step")
BENCH_LEVERS = ("eager_fp32", "inference_mode", "channels_last", "bf16", "bf16_channels_last")
BENCH_EXTRA_LEVERS = ("compile", "compile_bf16_channels_last", "onnx", "fp16",
                      "fp16_channels_last")  # fmt: skip


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="parameters, FLOPs, latency and memory per stage",
        description="Benchmark random-initialised networks of a config: per stage "
        f"({', '.join(BENCH_STAGES)}) parameters, FLOPs, median latency after warm-up, peak "
        "memory, and the fraction of the machine's fp32/bf16 matmul rate measured in the same run; "
        "every CPU lever is measured against eager fp32. Prints tables; --json writes all.",
    )
    p.add_argument(
        "--config", default="cpu", metavar="cpu|paper|PATH",
        help="network preset or a depth config YAML (default: cpu)",
    )  # fmt: skip
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="input size")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs before timing")
    p.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda")
    p.add_argument(
        "--stages", default=",".join(BENCH_STAGES),
        help=f"comma-separated subset of {','.join(BENCH_STAGES)}",
    )  # fmt: skip
    p.add_argument(
        "--levers", default=",".join(BENCH_LEVERS),
        help="comma-separated levers to compare with eager_fp32 "
        f"({', '.join(BENCH_LEVERS + BENCH_EXTRA_LEVERS)})",
    )  # fmt: skip
    p.add_argument("--compile", action="store_true", help="add the torch.compile levers")
    p.add_argument("--onnx", action="store_true", help="add the onnxruntime lever")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--train-batch", type=int, default=None, help="training-step batch (1)")
    p.add_argument(
        "--predict-batch", type=int, default=4, help="images per batched predict call (1: off)"
    )
    p.add_argument("--no-memory", action="store_true", help="skip the memory measurements")
    p.set_defaults(func=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    import torch

    from reflectdepth import bench, io

    if args.threads is not None:
        if args.threads < 1:
            raise UserError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    spec = bench.resolve_spec(args.config, args.size, args.train_batch)
    levers = [v for v in args.levers.split(",") if v]
    if args.compile:
        levers += ["compile", "compile_bf16_channels_last"]
    if args.onnx:
        levers.append("onnx")
    result = bench.run_bench(
        spec, device=args.device, repeats=args.repeats, warmup=args.warmup,
        stages=[s for s in args.stages.split(",") if s], levers=dict.fromkeys(levers),
        predict_batch=args.predict_batch, measure_memory_=not args.no_memory,
        progress=lambda line: print(f"  measuring {line}", file=sys.stderr, flush=True),
    )  # fmt: skip
    result["command"] = _command_line()
    print(bench.format_table(result))
    if args.json:
        io.write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export the networks to ONNX",
        description="Write segmentation.onnx, depth.onnx and pose.onnx (batch, height and "
        "width dynamic) and onnx.json (inputs, outputs, configs, parity with PyTorch) into DIR.",
    )
    p.add_argument("--onnx", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--weights", action="append", metavar="PATH",
        help="exported model (default: the shipped model); repeat to merge exports",
    )  # fmt: skip
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17; default 17)")
    p.add_argument(
        "--exporter", choices=["torchscript", "dynamo"], default="torchscript",
        help="torch.onnx exporter (default: torchscript; dynamo needs onnxscript)",
    )  # fmt: skip
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from reflectdepth import export
    from reflectdepth.predictor import Predictor

    predictor = Predictor.from_weights(args.weights)
    nets = {"segmentation": predictor.seg_net, "depth": predictor.depth_net,
            "pose": predictor.pose_net}  # fmt: skip
    meta = {"weights": predictor.source, "input_size": predictor.config.get("input_size")}
    manifest = export.export_onnx(
        args.onnx, nets, opset=args.opset, exporter=args.exporter, check=not args.no_check,
        meta=meta,
    )  # fmt: skip
    for entry in manifest["networks"].values():
        diff = entry.get("parity_max_abs_diff")
        check = (
            ""
            if diff is None
            else "  max |onnx - torch|: " + ", ".join(f"{k} {v:.1e}" for k, v in diff.items())
        )
        print(f"{Path(args.onnx) / entry['file']}{check}")
    print(f"wrote {Path(args.onnx) / 'onnx.json'}")
    return 0


def _command_line() -> str:
    return " ".join(["reflectdepth", *sys.argv[1:]]) if sys.argv else "reflectdepth"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reflectdepth",
        description="Self-supervised monocular depth on water scenes via specular reflection.",
    )
    parser.add_argument("--version", action="version", version=f"reflectdepth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_synth(sub)
    _add_training(sub)
    _add_predict(sub)
    _add_evaluate(sub)
    _add_adapt(sub)
    _add_demo(sub)
    _add_serve(sub)
    _add_bench(sub)
    _add_export(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None:  # a real command line: set up the allocator (reflectdepth.runtime)
        from reflectdepth.runtime import maybe_reexec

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


if __name__ == "__main__":
    sys.exit(main())
