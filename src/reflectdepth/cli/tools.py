"""The commands that measure and export: ``evaluate``, ``bench`` and ``export``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reflectdepth.cli.common import (
    add_model_args,
    add_refine_args,
    check_positive,
    check_refine_args,
    command_line,
    model_kwargs,
    parse_size,
)
from reflectdepth.errors import UserError


def add_evaluate(sub: argparse._SubParsersAction) -> None:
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
    add_model_args(p)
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
    add_refine_args(p, "test-time refinement steps on every image (slow; compare with and without)")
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
    check_refine_args(args)
    if args.refine and args.baseline:
        raise UserError("--refine needs a model, not --baseline")
    check_positive("--baseline-depth", args.baseline_depth)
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
            args.weights, args.device, args.size, **model_kwargs(args)
        )
    split = None if args.split == "all" else args.split
    result = evaluation.evaluate(
        predictor, args.data, split, gt_mask=args.gt_mask, gt_plane=args.gt_plane,
        limit=args.limit, refine_steps=args.refine, refine_lr=args.refine_lr,
        progress=not args.no_progress, per_image=bool(args.per_image),
        meta={"command": command_line(), "weights": args.weights, "baseline": args.baseline},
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


# Mirrors reflectdepth.bench.STAGES / DEFAULT_LEVERS / LEVERS (not imported: it imports torch).
BENCH_STAGES = ("segmentation", "depth", "pose", "plane", "predict", "warp_loss", "train_step")
BENCH_LEVERS = ("eager_fp32", "inference_mode", "channels_last", "bf16", "bf16_channels_last")
BENCH_EXTRA_LEVERS = ("compile", "compile_bf16_channels_last", "onnx", "fp16",
                      "fp16_channels_last")  # fmt: skip


def add_bench(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--size", type=parse_size, default=None, metavar="WxH", help="input size")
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
    result["command"] = command_line()
    print(bench.format_table(result))
    if args.json:
        io.write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def add_export(sub: argparse._SubParsersAction) -> None:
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
