"""Throughput of the synthetic generator (``reflectdepth synth``).

    .venv/bin/python benchmarks/bench_synth.py [--num 200] [--size 512x256] [--workers 2]
        [--json FILE] [--keep DIR]

Times ``write_dataset`` end to end (render + PNG writing + cameras.json, processes started
with ``spawn``) and, separately, ``render_scene`` alone in this process (CPU time per image,
which is what a core costs). Prints images/s with the command line, CPU model and core count;
``--json`` writes the same figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import cpu_model  # noqa: E402

from reflectdepth.data.synth import render_scene, scene_seed, write_dataset  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num", type=int, default=200)
    parser.add_argument("--size", default="512x256")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--render-only", type=int, default=10, help="scenes timed with render_scene alone (0: skip)"
    )
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--keep", help="write the dataset here instead of a temporary folder")
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))

    result = {
        "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_available": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "num": args.num,
        "size": [w, h],
        "workers": args.workers,
    }
    if args.render_only:
        render_scene(0, 64, 32)  # warm-up: noise tiles, imports
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for i in range(args.render_only):
            render_scene(scene_seed(0, i), w, h)
        n = args.render_only
        result["render_cpu_ms_per_image"] = 1000 * (time.process_time() - cpu0) / n
        result["render_wall_ms_per_image"] = 1000 * (time.perf_counter() - wall0) / n

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / "synth"
        t0 = time.perf_counter()
        write_dataset(out, args.num, size=(w, h), seed=0, workers=args.workers, progress=False)
        elapsed = time.perf_counter() - t0
    result["write_dataset_seconds"] = elapsed
    result["images_per_second"] = args.num / elapsed

    print(f"command : {result['command']}")
    print(
        f"machine : {result['cpu']}, {result['cores']} cores "
        f"({result['cores_available']} available), Python {result['python']}, "
        f"NumPy {result['numpy']}, OpenCV {result['opencv']}"
    )
    if args.render_only:
        print(
            f"render  : {result['render_cpu_ms_per_image']:.0f} ms CPU / "
            f"{result['render_wall_ms_per_image']:.0f} ms wall per {w}x{h} image "
            f"(one process, {args.render_only} scenes)"
        )
    print(
        f"dataset : {args.num} scenes {w}x{h} with {args.workers} workers in {elapsed:.1f} s "
        f"= {result['images_per_second']:.2f} images/s"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
