"""Throughput of the synthetic generator (``reflectdepth synth``).

    .venv/bin/python benchmarks/bench_synth.py [--num 200] [--size 512x256] [--workers 2]
        [--render-only 10] [--json FILE] [--keep DIR] [--no-record] [--force-record]

Three measurements, in this order:

1. ``render_scene`` alone in this process, CPU time per image, with the compiled kernels
   (``reflectdepth.data.synth.kernels``) and with the NumPy references they replace
   (``kernels.disabled()``), scene by scene in turn so both see the same machine; the two
   renders are checked to be byte-identical.
2. With ``--stages N``: where a scene's time goes (N scenes, one process, timers wrapped
   around the renderer's stage functions; inclusive times, so nested stages overlap).
3. The three PNGs of one scene at Pillow's default zlib level (6) and at the dataset's
   (``writer.PNG_COMPRESS_LEVEL``).
4. ``write_dataset`` end to end (render + PNG writing + cameras.json, worker processes
   started with ``spawn``): images/s, and the CPU time of the run per image.

Prints the figures with the command line, CPU model and core count and writes them into the
``perf:synth`` section of BENCHMARKS.md when the machine was quiet (``_report``); ``--json``
writes the same figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402

from reflectdepth import io  # noqa: E402
from reflectdepth.data.synth import kernels, render_scene, scene_seed, write_dataset  # noqa: E402
from reflectdepth.data.synth.writer import PNG_COMPRESS_LEVEL  # noqa: E402


def _render_cpu_ms(seed: int, w: int, h: int):
    cpu = time.process_time()
    scene = render_scene(seed, w, h)
    return 1000 * (time.process_time() - cpu), scene


def _same(a, b) -> bool:
    names = ("rgb", "depth", "mask", "reflection_depth")
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


def compare_render(n: int, w: int, h: int) -> dict:
    """CPU ms per image with and without the kernels, alternating scene by scene."""
    render_scene(0, 64, 32)  # warm-up: noise tiles, kernel compilation or cache load
    with kernels.disabled():
        render_scene(0, 64, 32)
    fast, ref, identical = [], [], 0
    for i in range(n):
        seed = scene_seed(0, i)
        if i % 2:  # alternate which goes first
            t_f, a = _render_cpu_ms(seed, w, h)
            with kernels.disabled():
                t_r, b = _render_cpu_ms(seed, w, h)
        else:
            with kernels.disabled():
                t_r, b = _render_cpu_ms(seed, w, h)
            t_f, a = _render_cpu_ms(seed, w, h)
        fast.append(t_f)
        ref.append(t_r)
        identical += _same(a, b)
    return {
        "render_cpu_ms_kernels": float(np.mean(fast)),
        "render_cpu_ms_reference": float(np.mean(ref)),
        "render_speedup": float(np.sum(ref) / np.sum(fast)),
        "render_identical": f"{identical}/{n}",
    }


# (module, attribute, label, nested in): the stages timed by --stages
_STAGES = [
    ("generate", "build_scene", "scene construction (heightfields, objects)", ""),
    ("generate", "render", "rendering", ""),
    ("render", "trace", "ray tracing (closest hits)", "rendering"),
    ("terrain.Terrain", "intersect", "terrain", "ray tracing"),
    ("render", "_shade", "shading", "rendering"),
    ("render", "occluded", "sun shadow rays", "shading"),
    ("noise", "fbm", "noise octaves (all callers)", "construction, tracing, shading"),
    ("render", "_tonemap", "tone mapping", "rendering"),
]


def stage_times(n: int, w: int, h: int) -> list[list[object]]:
    """Inclusive wall ms per image of each of ``_STAGES`` over ``n`` scenes (timers wrapped
    around the functions for the measurement only)."""
    import functools
    import importlib

    totals = {label: 0.0 for _, _, label, _ in _STAGES}
    restore = []
    for path, attr, label, _ in _STAGES:
        mod_name, _, cls = path.partition(".")
        owner = importlib.import_module(f"reflectdepth.data.synth.{mod_name}")
        owner = getattr(owner, cls) if cls else owner
        original = getattr(owner, attr)

        def timed(*a, _f=original, _label=label, **k):
            t = time.perf_counter()
            try:
                return _f(*a, **k)
            finally:
                totals[_label] += time.perf_counter() - t

        setattr(owner, attr, functools.wraps(original)(timed))
        restore.append((owner, attr, original))
    try:
        render_scene(0, 64, 32)
        totals = dict.fromkeys(totals, 0.0)
        t0 = time.perf_counter()
        for i in range(n):
            render_scene(scene_seed(0, i), w, h)
        whole = time.perf_counter() - t0
    finally:
        for owner, attr, original in restore:
            setattr(owner, attr, original)
    rows = [["render_scene (whole)", f"{1000 * whole / n:.0f}", ""]]
    rows += [[label, f"{1000 * totals[label] / n:.0f}", inside] for _, _, label, inside in _STAGES]
    return rows


def png_cost(w: int, h: int) -> dict:
    """CPU ms for one scene's rgb, depth and mask PNGs at zlib level 6 and the dataset's."""
    scene = render_scene(scene_seed(0, 0), w, h)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for level in (6, PNG_COMPRESS_LEVEL):
            cpu, size = time.process_time(), 0
            for k in range(5):
                paths = [Path(tmp) / f"{name}{k}.png" for name in ("rgb", "depth", "mask")]
                io.write_image_png(paths[0], scene.rgb, compress_level=level)
                io.write_depth_png16(paths[1], scene.depth, compress_level=level)
                io.write_mask_png(paths[2], scene.mask, compress_level=level)
                size = sum(p.stat().st_size for p in paths)
            out[f"png_cpu_ms_level{level}"] = 1000 * (time.process_time() - cpu) / 5
            out[f"png_kib_level{level}"] = size / 1024
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num", type=int, default=200)
    parser.add_argument("--size", default="512x256")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--render-only",
        type=int,
        default=10,
        help="scenes timed with render_scene alone, with and without kernels (0: skip)",
    )
    parser.add_argument(
        "--stages", type=int, default=0, help="also time the stages over this many scenes"
    )
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--keep", help="write the dataset here instead of a temporary folder")
    parser.add_argument("--no-record", action="store_true", help="leave BENCHMARKS.md alone")
    parser.add_argument("--force-record", action="store_true", help="record even if busy")
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    cv2.setNumThreads(1)  # as in the dataset's worker processes

    result: dict = {
        "command": _report.command(),
        "cpu": _report.cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "numba": numba.__version__,
        "num": args.num,
        "size": [w, h],
        "workers": args.workers,
    }
    monitor = _report.LoadMonitor().start()
    if args.render_only:
        result.update(compare_render(args.render_only, w, h))
    if args.stages:
        result["stages"] = stage_times(args.stages, w, h)
    result.update(png_cost(w, h))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / "synth"
        before = os.times()
        t0 = time.perf_counter()
        write_dataset(out, args.num, size=(w, h), seed=0, workers=args.workers, progress=False)
        elapsed = time.perf_counter() - t0
        after = os.times()
    cpu = sum(getattr(after, f) - getattr(before, f) for f in ("user", "system"))
    cpu += sum(getattr(after, f) - getattr(before, f) for f in ("children_user", "children_system"))
    result["write_dataset_seconds"] = elapsed
    result["images_per_second"] = args.num / elapsed
    result["dataset_cpu_ms_per_image"] = 1000 * cpu / args.num
    result["other_load"] = monitor.stop()

    text = _format(result, w, h, args)
    print(f"{result['command']}\n{_machine(result)}\nother load {result['other_load']:.2f} cores")
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if not args.no_record:
        _report.update_benchmarks_md("synth", _section(text, result, args.force_record))


def _machine(r: dict) -> str:
    return (
        f"{r['cpu']}, {r['cores']} cores, Python {r['python']}, NumPy {r['numpy']}, "
        f"OpenCV {r['opencv']}, numba {r['numba']}"
    )


def _format(r: dict, w: int, h: int, args) -> str:
    rows = []
    if "render_speedup" in r:
        rows.append(
            [
                f"`render_scene` alone, {args.render_only} scenes, CPU ms / image",
                f"{r['render_cpu_ms_reference']:.0f}",
                f"{r['render_cpu_ms_kernels']:.0f}",
                f"{r['render_speedup']:.2f}x (byte-identical: {r['render_identical']})",
            ]
        )
    level = PNG_COMPRESS_LEVEL
    rows.append(
        [
            "rgb + depth + mask PNGs of one scene, CPU ms (KiB)",
            f"{r['png_cpu_ms_level6']:.0f} ({r['png_kib_level6']:.0f}) at zlib 6",
            f"{r[f'png_cpu_ms_level{level}']:.0f} ({r[f'png_kib_level{level}']:.0f}) at zlib "
            f"{level}",
            f"{r['png_cpu_ms_level6'] / r[f'png_cpu_ms_level{level}']:.1f}x",
        ]
    )
    table = _report.table(["what", "NumPy references", "kernels (default)", "ratio"], rows)
    if "stages" in r:
        table += (
            f"\n\nWhere a {w}x{h} scene's time goes (`--stages {args.stages}`: one process, "
            "wall ms per image, inclusive):\n\n"
            + _report.table(["stage", "ms / image", "inside"], r["stages"])
        )
    return (
        f"{table}\n\n`write_dataset`, {args.num} scenes {w}x{h}, {args.workers} workers: "
        f"**{r['images_per_second']:.2f} images/s** ({r['write_dataset_seconds']:.1f} s wall, "
        f"{r['dataset_cpu_ms_per_image']:.0f} CPU ms per image including process start-up)."
    )


def _section(text: str, r: dict, force: bool) -> str:
    load = r["other_load"]
    head = [
        f"Command: `{r['command']}`  ",
        f"Machine: {_machine(r)}  ",
        f"Date: {time.strftime('%Y-%m-%d')}; other processes' load during the run: "
        f"{load:.2f} cores",
        "",
    ]
    if _report.quiet(load) or force:
        if not _report.quiet(load):
            head.append(f"**Recorded with --force-record on a busy machine ({load:.2f} cores).**\n")
        head.append(text)
    else:
        head.append(_report.QUIET_NOTE)
    return "### Throughput\n\n" + "\n".join(head) + "\n"


if __name__ == "__main__":
    main()
