"""Where a default ``predict`` photo's time goes: each stage of the torch-free predictor, timed.

Runs :class:`reflectdepth.lean.LeanPredictor` (the shipped model and its defaults) on
``--num`` synthetic 512x256 photos one after the other in this process, the reflection's
SIFT on the calling thread instead of beside the networks (so the stages do not overlap),
and the outputs written after each photo as ``predict`` writes them. Each stage is timed
by wall clock and by the calling thread's CPU; a network's CPU is the process's (its
onnxruntime threads). OpenCV's own worker threads are not in a thread's CPU: ``--cv-threads
1`` runs OpenCV on the calling thread alone, so the SIFT and stereo figures become their
whole CPU. A 2048³ fp32 matmul (torch, median of 5) is timed in the same run for scale.

    .venv/bin/python benchmarks/predict_stages.py [--num 9] [--cv-threads 1]

The stages overlap in ``predict`` (SIFT beside the depth and pose networks, two photos in
flight, the outputs in a writer thread), so the table is the work a photo costs, not its
wall time in the command (``benchmarks/predict_cli.py`` measures that).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import machine, matmul_seconds  # noqa: E402


class _Inline:
    """An executor that runs each task at once on the calling thread."""

    def submit(self, fn, *args, **kwargs) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        future.set_result(fn(*args, **kwargs))
        return future


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num", type=int, default=9)
    ap.add_argument(
        "--cv-threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)"
    )
    args = ap.parse_args()
    import cv2

    if args.cv_threads is not None:
        cv2.setNumThreads(args.cv_threads)
    from reflectdepth import lean, mirror_stereo, outputs, reflection_plane, shoreline
    from reflectdepth.data.synth import render_scene

    times: dict[str, list[tuple[float, float]]] = {}

    def timed(module, name: str, key: str) -> None:
        """Wrap ``module.name`` to note its wall and calling-thread CPU under ``key``."""
        inner = getattr(module, name)

        def call(*a, **k):
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return inner(*a, **k)
            finally:
                times.setdefault(key, []).append(
                    (time.perf_counter() - w0, time.thread_time() - c0)
                )

        setattr(module, name, call)

    timed(reflection_plane, "reflection_keypoints", "reflection plane: SIFT keypoints")
    timed(reflection_plane, "estimate_plane_normal", "reflection plane: all (SIFT, match, RANSAC)")
    timed(mirror_stereo, "mirror_stereo_depth", "mirror stereo depth")
    timed(mirror_stereo, "stereo_correction", "stereo fusion")
    timed(shoreline, "shoreline_depth", "shoreline")
    predictor = lean.LeanPredictor.from_weights(None)
    predictor._worker = _Inline
    run = predictor._run

    def network(name, **inputs):
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            return run(name, **inputs)
        finally:
            times.setdefault(f"network: {name}", []).append(
                (time.perf_counter() - w0, time.process_time() - c0)
            )

    predictor._run = network
    photos = [render_scene(i, 512, 256).rgb for i in range(args.num + 1)]
    total = []
    with tempfile.TemporaryDirectory() as out:
        for i, photo in enumerate(photos):
            if i == 1:  # the first photo warms up
                times.clear()
                total.clear()
            w0, c0 = time.perf_counter(), time.process_time()
            pred = predictor.predict(photo)
            total.append((time.perf_counter() - w0, time.process_time() - c0))
            w0, c0 = time.perf_counter(), time.process_time()
            outputs.save_prediction(out, f"p{i}", photo, pred)
            times.setdefault("outputs (default)", []).append(
                (time.perf_counter() - w0, time.process_time() - c0)
            )
    n = args.num
    print(f"{machine()}; OpenCV threads {cv2.getNumThreads()}; {n} photos at 512x256; "
          f"matmul {1000 * matmul_seconds():.0f} ms")  # fmt: skip
    print("| stage | wall ms / photo | CPU ms / photo |")
    print("|---|---|---|")
    for key, values in times.items():
        v = np.asarray(values)
        print(f"| {key} | {1000 * v[:, 0].sum() / n:.1f} | {1000 * v[:, 1].sum() / n:.1f} |")
    v = np.asarray(total)
    print(f"| predict, all stages (process CPU) | {1000 * v[:, 0].mean():.1f} "
          f"| {1000 * v[:, 1].mean():.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()
