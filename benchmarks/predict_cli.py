"""``reflectdepth predict`` as a user runs it: start-up and time per photo, in matmul units.

The measurement of issue 16: a folder of 1 and a folder of ``--num`` (default 9) synthetic
512x256 photos, each predicted by the command in a fresh process with the shipped model and
its defaults; per photo = (wall for ``num`` − wall for 1) / (``num`` − 1), start-up = the wall
for 1 photo (process start to the photo's files written, and the exit). Each case runs once
to warm the disk (and the ONNX cache, in a temporary ``REFLECTDEPTH_CACHE``), then
``--repeats`` times alternating with the other cases; medians are reported. A 2048³ fp32
matmul (``torch.randn(2048, 2048) @ ...``, median of 5) is timed in this process between the
runs, so the ratios hold on a drifting machine.

    .venv/bin/python benchmarks/predict_cli.py [--num 9] [--repeats 3] [--weights PATH]
        [--no-record] [--force-record]

Cases: ``--runtime onnx`` (torch-free; what the default ``auto`` runs on a CPU without
native bf16) and ``--runtime torch``, each with the default outputs and with ``--outputs
depth``, the onnx runtime with one depth pass (``--tta none``), with every photo's level
from the photometric sweep (``--level photometric``: the fallback of a photo whose
reflection finds no plane, which must not import torch either), and the onnx runtime with
the paper's inference (``--plane network --level network --fuse none --tta none``).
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

CASES = {
    "onnx (default): default outputs": ["--runtime", "onnx"],
    "onnx (default): --outputs depth": ["--runtime", "onnx", "--outputs", "depth"],
    "onnx, --tta none: default outputs": ["--runtime", "onnx", "--tta", "none"],
    "onnx, --level photometric: default outputs": ["--runtime", "onnx", "--level", "photometric"],
    "onnx, paper inference: default outputs": ["--runtime", "onnx", *_report.PAPER_INFERENCE],
    "onnx, paper inference: --outputs depth": [
        "--runtime",
        "onnx",
        *_report.PAPER_INFERENCE,
        "--outputs",
        "depth",
    ],
    "torch: default outputs": ["--runtime", "torch"],
    "torch: --outputs depth": ["--runtime", "torch", "--outputs", "depth"],
}


def run(folder: Path, out: Path, extra: list[str], weights: str | None, env: dict) -> float:
    """Wall seconds of one ``reflectdepth predict`` process."""
    cmd = [sys.executable, "-m", "reflectdepth", "predict", str(folder), "--out", str(out),
           "--no-progress", *extra, *(["--weights", weights] if weights else [])]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--num", type=int, default=9, help="photos in the large folder")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--weights", help="model (default: the shipped one)")
    p.add_argument("--cases", default=";".join(CASES), help="semicolon-separated case names")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--force-record", action="store_true")
    args = p.parse_args()
    from reflectdepth import io
    from reflectdepth.data.synth import render_scene

    cases = {name: CASES[name] for name in args.cases.split(";")}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        one, many = tmp / "one", tmp / "many"
        one.mkdir()
        many.mkdir()
        for i in range(args.num):
            rgb = render_scene(i, 512, 256).rgb
            io.write_image_png(many / f"scene{i:03d}.png", rgb)
            if i == 0:
                io.write_image_png(one / "scene000.png", rgb)
        env = {**os.environ, "REFLECTDEPTH_CACHE": str(tmp / "cache")}
        for k in ("GLIBC_TUNABLES", "_REFLECTDEPTH_ALLOCATOR_APPLIED"):
            env.pop(k, None)
        monitor = _report.LoadMonitor().start()
        for i, extra in enumerate(cases.values()):  # warm-up: disk, ONNX cache
            run(one, tmp / f"warm{i}", extra, args.weights, env)
        walls: dict[str, dict[str, list[float]]] = {n: {"one": [], "many": []} for n in cases}
        matmuls = [_report.matmul_seconds()]
        for rep in range(args.repeats):
            for name, extra in cases.items():
                for key, folder in (("one", one), ("many", many)):
                    out = tmp / f"out-{rep}-{len(walls[name][key])}-{key}-{abs(hash(name))}"
                    walls[name][key].append(run(folder, out, extra, args.weights, env))
                matmuls.append(_report.matmul_seconds())
                print(name, walls[name], f"matmul {matmuls[-1] * 1e3:.0f} ms", file=sys.stderr)
        other = monitor.stop()
    mm = statistics.median(matmuls)
    rows = []
    for name, w in walls.items():
        per = [(m - o) / (args.num - 1) for m, o in zip(w["many"], w["one"], strict=True)]
        per_photo, start = statistics.median(per), statistics.median(w["one"])
        rows.append([name, f"{start:.2f}", f"{per_photo * 1e3:.0f}", f"{per_photo / mm:.2f}"])
    text = _report.table(
        ["case", "start-up s (1 photo, wall)", "ms / photo", "matmul units / photo"], rows
    )
    text += (
        f"\n\n2048³ fp32 matmul in the same run: median {mm * 1e3:.0f} ms "
        f"(min {min(matmuls) * 1e3:.0f}, max {max(matmuls) * 1e3:.0f}) over {len(matmuls)} "
        "timings between the cases."
    )
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores\n{text}")
    if not args.no_record:
        body = (
            f"`reflectdepth predict` on 1 and on {args.num} synthetic 512x256 photos in a fresh "
            f"process, the shipped model and its defaults; medians of {args.repeats} runs. "
            "Targets (issue 16): <= 1.5 matmul units per photo with the default outputs, "
            "<= 1.0 with `--outputs depth`, start-up <= 2.0 s (goal 1.0 s).\n\n" + text
        )
        _report.update_benchmarks_md(
            "predict_cli",
            _report.section(
                "predict start-up and per photo", body, other, args.force_record
            ),  # fmt: skip
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
