"""End-to-end ``predict`` on a folder: per-frame latency in process and the CLI's wall time.

1. In process: ``Predictor.predict`` per frame on 512x256 photos (resize to the network
   size, segmentation, depth, pose, plane completion, tensors → numpy; no file I/O), median
   over the frames, for the Predictor's options (fp32 default, channels-last, bf16,
   onnxruntime) and for batches of 4 (``predict_batch``, time per image). Networks run at
   the CPU config's 256x128 (the shipped model's size) and at 512x256.
2. The command ``reflectdepth predict DIR --out OUT`` in a fresh process (start-up, model
   load, every output file: npy, PNGs, PLY, JSON, figure), with the default allocator set-up
   and with ``REFLECTDEPTH_ALLOCATOR=system``, runtime torch and onnx.

Weights: ``--weights`` or the shipped model when present, else random-initialised networks
of the CPU config exported to a temporary folder (speed does not depend on the values).

    .venv/bin/python benchmarks/predict_folder.py [--num 8] [--weights PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402
import numpy as np  # noqa: E402

OPTIONS = {
    "fp32 (Predictor default)": {},
    "channels_last": {"channels_last": True},
    "bf16": {"precision": "bf16"},
    "bf16 + channels_last": {"precision": "bf16", "channels_last": True},
    "onnxruntime": {"runtime": "onnx"},
    "--plane reflection": {"plane": "reflection"},
    "--plane reflection --level photometric": {"plane": "reflection", "level": "photometric"},
}


def make_inputs(folder: Path, num: int, size: tuple[int, int]) -> list[np.ndarray]:
    from reflectdepth import io
    from reflectdepth.data.synth import render_scene

    folder.mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(num):
        rgb = render_scene(i, *size).rgb
        io.write_image_png(folder / f"scene{i:03d}.png", rgb)
        images.append(rgb)
    return images


def random_weights(path: Path) -> Path:
    from reflectdepth import bench
    from reflectdepth.training.export import export_networks

    nets = bench.build_networks(bench.PRESETS["cpu"])
    return export_networks(path, nets, {"input_size": list(bench.PRESETS["cpu"].size)})


def in_process(weights: Path, images: list[np.ndarray], net_size: tuple[int, int]) -> list:
    from reflectdepth.pipeline import Predictor

    rows = []
    for label, options in OPTIONS.items():
        predictor = Predictor.from_weights(weights, network_size=net_size, **options)
        predictor.predict(images[0])  # warm-up
        times = []
        for image in images:
            t0 = time.perf_counter()
            predictor.predict(image)
            times.append(time.perf_counter() - t0)
        batch_times = []
        for start in range(0, len(images) - 3, 4):
            t0 = time.perf_counter()
            predictor.predict_batch(images[start : start + 4])
            batch_times.append((time.perf_counter() - t0) / 4)
        batched = f"{statistics.median(batch_times) * 1e3:.0f}" if batch_times else "-"
        median = f"{statistics.median(times) * 1e3:.0f}"
        rows.append([f"{net_size[0]}x{net_size[1]}", label, median, batched])
        print(rows[-1], file=sys.stderr, flush=True)
    return rows


def cli_runs(weights: Path, folder: Path, out: Path, num: int) -> list:
    from reflectdepth.pipeline import resolve_precision

    rows = []
    for allocator in ("tunables", "system"):
        for runtime, precision in (("torch", "auto"), ("torch", "fp32"), ("onnx", "auto")):
            env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES",)}
            env.pop("_REFLECTDEPTH_ALLOCATOR_APPLIED", None)
            env["REFLECTDEPTH_ALLOCATOR"] = allocator
            tag = f"{allocator}-{runtime}-{precision}"
            cmd = [sys.executable, "-m", "reflectdepth", "predict", str(folder), "--out",
                   str(out / tag), "--weights", str(weights), "--runtime", runtime,
                   "--precision", precision, "--no-progress"]  # fmt: skip
            t0 = time.perf_counter()
            subprocess.run(cmd, env=env, check=True, capture_output=True)
            wall = time.perf_counter() - t0
            used = resolve_precision(precision, "cpu", runtime)
            label = f"{precision} (= {used})" if precision == "auto" else precision
            rows.append(
                [allocator, runtime, label, num, f"{wall:.1f}", f"{wall / num * 1e3:.0f}"]
            )
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--num", type=int, default=8, help="photos in the folder")
    p.add_argument("--size", default="512x256", help="photo size WxH")
    p.add_argument("--weights", help="model (default: shipped, else random-initialised)")
    p.add_argument("--no-cli", action="store_true", help="skip the command-line runs")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--force-record", action="store_true")
    args = p.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    from reflectdepth.pipeline import default_weights_path

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.weights:
            weights, source = Path(args.weights), args.weights
        elif default_weights_path().is_file():
            weights, source = default_weights_path(), "the shipped model"
        else:
            weights = random_weights(tmp / "model")
            source = "random-initialised CPU-config networks (widths 16, mirror pose)"
        images = make_inputs(tmp / "photos", args.num, size)
        monitor = _report.LoadMonitor().start()
        rows = in_process(weights, images, (256, 128)) + in_process(weights, images, size)
        cli = [] if args.no_cli else cli_runs(weights, tmp / "photos", tmp / "out", args.num)
        other = monitor.stop()
    text = _report.table(["network size", "Predictor option", "ms / frame", "ms / frame, batch 4"],
                         rows)  # fmt: skip
    if cli:
        text += (
            "\n\n`reflectdepth predict DIR --out OUT` in a fresh process (wall time; "
            "`--precision auto` is the command's default):\n\n"
        )
        text += _report.table(
            ["allocator", "runtime", "--precision", "images", "wall s", "ms / image"], cli
        )
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores\n{text}")
    if not args.no_record:
        body = (
            f"{args.num} synthetic {size[0]}x{size[1]} photos; weights: {source}. In-process "
            "figures exclude file I/O; target: <= 150 ms per 512x256 frame (CPU config).\n\n" + text
        )
        _report.update_benchmarks_md(
            "predict", _report.section("predict on a folder", body, other, args.force_record)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
