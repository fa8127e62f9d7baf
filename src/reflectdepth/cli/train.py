"""The commands that make data and models: ``synth``, ``train-seg`` / ``train-depth``,
``adapt`` and ``demo``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reflectdepth import DEMO_SEED
from reflectdepth.cli.common import add_intrinsics_args, check_positive, intrinsics_spec, parse_size
from reflectdepth.errors import UserError


def add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="generate synthetic water-reflection scenes with GT")
    p.add_argument("out", help="output dataset folder (DESIGN.md §4 layout)")
    p.add_argument("--num", type=int, required=True, help="number of scenes")
    p.add_argument("--size", type=parse_size, default=(512, 256), help="image size WxH")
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


def add_adapt(sub: argparse._SubParsersAction) -> None:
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
        help="wall-clock budget of the whole command (default 30)",
    )  # fmt: skip
    p.add_argument("--steps", type=int, metavar="N", help="optimisation steps (default 1500)")
    p.add_argument("--resume", action="store_true", help="continue RUN/last.ckpt")
    p.add_argument(
        "--statistics-only", action="store_true",
        help="only re-estimate the segmentation's BatchNorm statistics on the photos (seconds; "
        "no training): RUN/model.safetensors is the initial model with them",
    )  # fmt: skip
    add_intrinsics_args(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    p.set_defaults(func=_run_adapt)


def _run_adapt(args: argparse.Namespace) -> int:
    from reflectdepth.training.adapt import adapt

    overrides = list(args.overrides)
    if args.max_minutes is not None:
        check_positive("--max-minutes", args.max_minutes)
        overrides.append(f"max_minutes={args.max_minutes}")
    if args.steps is not None:
        if args.steps < 1:
            raise UserError(f"--steps must be >= 1, got {args.steps}")
        overrides.append(f"max_steps={args.steps}")
    spec = intrinsics_spec(args)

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
    if summary.get("seg_self_train_photos"):
        seg += f", self-trained on {summary['seg_self_train_photos']} photos"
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


def add_demo(sub: argparse._SubParsersAction) -> None:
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
        "--size", type=parse_size, default=(256, 128), metavar="WxH",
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


def add_training(sub: argparse._SubParsersAction) -> None:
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
