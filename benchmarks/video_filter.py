"""Does the temporal plane filter help? ``predict`` on synthetic videos with ground truth.

Renders sequences of ONE scene each (``reflectdepth.data.synth.sequence``): a rocking boat
(roll 1.5° sin(2πt/4 s), pitch p0 + 0.8° sin(2πt/5 s)) and a steady tripod (constant pitch
and roll, only the sensor noise and the drifting ripples change), writes them as mp4 (mp4v,
as a user's clip would be: lossy), runs the real command

    reflectdepth predict CLIP.mp4 --out DIR --outputs depth,json --temporal-filter MODE

with the shipped model and its defaults for each filter mode (``--intrinsics``: the camera's
own K, as ``evaluate`` takes it from ``cameras.json``), and scores every frame against its
ground truth: entire-image AbsRel with per-frame median scaling (DESIGN.md §8,
``reflectdepth.metrics.depth_metrics_per_image``), water AbsRel at the entire image's scale
(as ``evaluate``'s water row) and at its own median scale (the plane's shape alone, whatever
the dry level), the plane normal's error in degrees and how much that error changes from one
frame to the next (flicker). Then, in the same run, the wall time of
``reflectdepth predict CLIP.mp4 --out O`` (the defaults, start-up included) on the first clip
and the median of 5 fp32 2048³ matmuls.

The filter's defaults were chosen on other clips (seeds 11, 12, 101, 102) than the ones
reported (seeds 21-24 by default).

    .venv/bin/python benchmarks/video_filter.py [--frames 48] [--size 448x224] [--fps 12]
        [--seeds 21 22 23 24] [--out runs/video_filter] [--record]

``--grid`` adds an offline grid of the filter's parameters on the unfiltered run's per-frame
normals (normal error only; to choose the defaults on seeds that are not the reported ones).
``--record`` writes the tables into BENCHMARKS.md's "Video" section; ``--reuse`` scores the
predictions an earlier run left in ``--out`` instead of predicting again.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402
import numpy as np  # noqa: E402

MODES = ("none", "plane", "plane+level")
TIMED = {
    "the defaults": [],
    "--temporal-filter none": ["--temporal-filter", "none"],
    "--plane network --level network --fuse none --tta none (the paper's inference)":
        _report.PAPER_INFERENCE,
}
"""The timing runs: ``predict`` options."""
PATHS = ("boat", "tripod")


def render_clips(out: Path, seeds: list[int], frames: int, size: tuple[int, int], fps: float):
    """``{name: (mp4, GT npz, K JSON)}``; rendered once, reused when present. The K JSON is
    the camera's own (``--intrinsics``), as a user who knows their camera gives it and as
    ``evaluate`` takes it from ``cameras.json``."""
    from reflectdepth.data.synth.sequence import boat_path, render_sequence, tripod_path
    from reflectdepth.video_io import VideoWriter

    out.mkdir(parents=True, exist_ok=True)
    clips = {}
    for kind, seed in zip(itertools.cycle(PATHS), seeds):
        name = f"{kind}_s{seed}"
        mp4, gt, k_json = out / f"{name}.mp4", out / f"{name}_gt.npz", out / f"{name}_K.json"
        clips[name] = (mp4, gt, k_json)
        if not (mp4.exists() and gt.exists()):
            t0 = time.perf_counter()
            pitch, roll = boat_path(frames, fps) if kind == "boat" else tripod_path(frames)
            seq = render_sequence(seed, size[0], size[1], pitch, roll, fps=fps)
            writer = VideoWriter(mp4, fps)
            for rgb in seq.rgb:
                writer.write(rgb)
            writer.close()
            np.savez_compressed(gt, depth=seq.depth, mask=seq.mask, normal=seq.normal, K=seq.K)
            print(
                f"rendered {name}: {seq.family}, {len(seq)} frames, water "
                f"{seq.mask.mean():.0%}, {time.perf_counter() - t0:.0f} s",
                flush=True,
            )
        k_json.write_text(json.dumps({"K": np.load(gt)["K"].tolist()}))
    return clips


def run_predict(mp4: Path, out: Path, *extra: str, threads: int | None = None) -> float:
    """Wall seconds of ``reflectdepth predict mp4 --out out ...`` in a fresh process
    (``threads``: its OMP_NUM_THREADS, else the default)."""
    cmd = [
        sys.executable,
        "-m",
        "reflectdepth",
        "predict",
        str(mp4),
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]
    env = dict(os.environ, **({} if threads is None else {"OMP_NUM_THREADS": str(threads)}))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return wall


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def score(pred_dir: Path, name: str, gt_path: Path) -> list[dict]:
    """Per-frame metrics of one predict run against the ground truth."""
    import torch

    from reflectdepth.metrics import depth_metrics_per_image

    gt = np.load(gt_path)
    lines = [json.loads(t) for t in (pred_dir / f"{name}.jsonl").read_text().splitlines()]
    if len(lines) != len(gt["depth"]):
        raise SystemExit(f"{name}: {len(lines)} frames predicted, {len(gt['depth'])} rendered")
    from reflectdepth.temporal import rotation_between

    rows, last = [], None
    for line in lines:
        i = line["frame"]
        depth = np.load(pred_dir / f"{name}_frames" / f"{i:06d}_depth.npy")
        pred_t = torch.from_numpy(depth)[None, None]
        gt_t = torch.from_numpy(gt["depth"][i])[None, None]
        water = torch.from_numpy(gt["mask"][i])[None, None]
        entire = depth_metrics_per_image(pred_t, gt_t)
        scale = torch.nan_to_num(entire["scale"], nan=1.0)
        wet = depth_metrics_per_image(pred_t, gt_t, water, scale=scale)
        wet_own = depth_metrics_per_image(pred_t, gt_t, water)  # the plane's shape alone
        # the error as a rotation (GT -> predicted normal); its change between frames = flicker
        error = rotation_between(np.asarray(gt["normal"][i]), np.asarray(line["plane"]["normal"]))
        jitter = None if last is None else float(np.degrees(np.linalg.norm(error - last)))
        last = error
        rows.append(
            {
                "frame": i,
                "entire_abs_rel": float(entire["abs_rel"][0]),
                "water_abs_rel": float(wet["abs_rel"][0]),
                "water_own_abs_rel": float(wet_own["abs_rel"][0]),
                "normal_err_deg": angle_deg(line["plane"]["normal"], gt["normal"][i]),
                "normal_jitter_deg": jitter,
                "normal_source": line["plane"]["normal_source"],
                "outlier": bool(line.get("temporal_filter", {}).get("outlier", False)),
            }
        )
    return rows


def grid(pred_dir: Path, name: str, gt_path: Path, fps: float) -> list[list[object]]:
    """Mean normal error of filter settings replayed on an unfiltered run's normals."""
    from reflectdepth.temporal import PlaneFilter

    gt = np.load(gt_path)["normal"]
    lines = [json.loads(t) for t in (pred_dir / f"{name}.jsonl").read_text().splitlines()]
    normals = [np.asarray(line["plane"]["normal"]) for line in lines]
    rows = [
        [
            "frame's own",
            "",
            "",
            np.mean([angle_deg(n, g) for n, g in zip(normals, gt, strict=True)]),
        ]
    ]
    for velocity, tau, thr in itertools.product((False, True), (0.25, 0.5, 1.0), (1.0, 2.0, 4.0)):
        filt = PlaneFilter(tau, outlier_deg=thr, velocity=velocity)
        errs = [
            angle_deg(filt.update(n, 1.0, 1.0 / fps).normal, g)
            for n, g in zip(normals, gt, strict=True)
        ]
        rows.append(["alpha-beta" if velocity else "exponential", tau, thr, float(np.mean(errs))])
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--size", default="448x224")
    parser.add_argument("--fps", type=float, default=12.0)
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[21, 22, 23, 24],
        help="one per clip, boat and tripod in turn",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/video_filter"))
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--grid", action="store_true", help="the offline parameter grid")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="OMP_NUM_THREADS of the accuracy runs (the timing run: default)",
    )
    parser.add_argument("--no-timing", action="store_true", help="skip the timing run")
    parser.add_argument(
        "--reuse", action="store_true", help="score the predictions already in OUT (no predict)"
    )
    parser.add_argument("--record", action="store_true", help="write BENCHMARKS.md's section")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    modes = [m for m in args.modes.split(",") if m]
    monitor = _report.LoadMonitor().start()
    clips = render_clips(args.out / "clips", args.seeds, args.frames, size, args.fps)
    results: dict[str, dict[str, list[dict]]] = {}
    for name, (mp4, gt, k_json) in clips.items():
        results[name] = {}
        for mode in modes:
            pred_dir = args.out / f"pred_{mode}"
            if args.reuse and (pred_dir / f"{name}.jsonl").exists():
                results[name][mode] = score(pred_dir, name, gt)
                continue
            wall = run_predict(
                mp4,
                pred_dir,
                "--outputs",
                "depth,json",
                "--temporal-filter",
                mode,
                "--intrinsics",
                str(k_json),
                threads=args.threads,
            )
            results[name][mode] = score(pred_dir, name, gt)
            print(f"{name} {mode}: {wall:.1f} s", flush=True)
    mean_rows, frame_rows = [], []
    if len(results) > 1:  # the clips together
        pooled = {m: [r for by_mode in results.values() for r in by_mode[m]] for m in modes}
        results["all clips"] = pooled
    for name, by_mode in results.items():
        for mode, rows in by_mode.items():
            errs = [r["normal_err_deg"] for r in rows]
            mean_rows.append(
                [
                    name,
                    mode,
                    f"{np.mean([r['water_abs_rel'] for r in rows]):.4f}",
                    f"{np.mean([r['water_own_abs_rel'] for r in rows]):.4f}",
                    f"{np.mean([r['entire_abs_rel'] for r in rows]):.4f}",
                    f"{np.mean(errs):.3f}",
                    f"{np.percentile(errs, 90):.3f}",
                    f"{np.max(errs):.2f}",
                    f"{np.nanmean([r['normal_jitter_deg'] or np.nan for r in rows]):.3f}",
                    sum(r["outlier"] for r in rows),
                ]
            )
        if name == "all clips":
            continue
        for i in range(len(next(iter(by_mode.values())))):
            frame_rows.append(
                [name, i]
                + [
                    f"{by_mode[m][i]['water_abs_rel']:.4f} / {by_mode[m][i]['normal_err_deg']:.2f}"
                    for m in by_mode
                ]
            )
    means = _report.table(
        [
            "clip",
            "--temporal-filter",
            "water AbsRel",
            "water AbsRel, own scale",
            "entire AbsRel",
            "normal err mean (deg)",
            "p90 (deg)",
            "max (deg)",
            "error change per frame (deg)",
            "outlier frames",
        ],
        mean_rows,
    )
    per_frame = _report.table(
        ["clip", "frame", *(f"{m}: water AbsRel / normal deg" for m in modes)], frame_rows
    )
    print(means + "\n\n" + per_frame)
    grids = []
    if args.grid and "none" in modes:
        for name, (_, gt, _) in clips.items():
            table = _report.table(
                ["filter", "tau (s)", "outlier (deg)", "normal err mean (deg)"],
                [r[:3] + [f"{r[3]:.3f}"] for r in grid(args.out / "pred_none", name, gt, args.fps)],
            )
            grids.append(f"{name}:\n\n{table}")
            print(grids[-1])
    if args.no_timing:
        return 0
    first, _, first_k = next(iter(clips.values()))
    timing_rows, walls = [], {}
    for label, extra in TIMED.items():
        walls[label] = run_predict(first, args.out / "timing", "--intrinsics", str(first_k), *extra)
    matmul = _report.matmul_seconds()
    other = monitor.stop()
    for label, wall in walls.items():
        per_frame_s = wall / args.frames
        timing_rows.append(
            [label, f"{wall:.1f}", f"{per_frame_s * 1000:.0f}", f"{per_frame_s / matmul:.1f}"]
        )
    timing = (
        f"`time reflectdepth predict {first.name} --out O --intrinsics K.json [...]` in a fresh "
        f"process ({args.frames} frames, {size[0]}x{size[1]}, {args.fps:g} fps, start-up "
        "included; torch's default threads), beside the median of 5 fp32 2048³ matmuls of the "
        f"same run: **{matmul * 1000:.0f} ms** (acceptance: a frame within 2 matmuls).\n\n"
        + _report.table(["options", "wall s", "ms / frame", "matmuls / frame"], timing_rows)
    )
    print(timing)
    print(f"other processes' load during the run: {other:.2f} cores")
    (args.out / "results.json").write_text(
        json.dumps(
            {"results": results, "wall_s": walls, "matmul_s": matmul, "other_load": other}, indent=1
        )
    )
    if args.record:
        body = "\n".join(
            [
                "## Video",
                "",
                f"Command: `{_report.command()}`  ",
                f"Machine: {_report.machine()}, shared with other jobs; other processes' load "
                f"during the run: {other:.2f} cores (load average {os.getloadavg()[0]:.1f})  ",
                f"Date: {time.strftime('%Y-%m-%d')}",
                "",
                means,
                "",
                timing,
                "",
                "<details><summary>Per frame: water AbsRel / normal error (deg)</summary>",
                "",
                per_frame,
                "",
                "</details>",
            ]
        )
        _report.update_benchmarks_md("video", body)
        print(f"wrote {_report.BENCHMARKS_MD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
