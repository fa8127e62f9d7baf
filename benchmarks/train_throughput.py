"""Training throughput: images/s of one DepthSystem step at the CPU config and the paper config.

A step is what ``train-depth`` does per batch: depth + pose forward, reflection warp,
PASSIM + SmoothL1 loss, backward, Adam (depth) and SGD (pose) steps; random-initialised
networks, random images, the config's loss and kernel. Compared: fp32, channels-last,
bf16 autocast (bf16-mixed; CPUs with native bf16), both.

    .venv/bin/python benchmarks/train_throughput.py [--cpu-batch 4] [--paper-batch 1]
        [--steps 5] [--device cpu]

The CPU config's batch is its YAML's (4). The paper's batch (4 in configs/paper.yaml) takes
about a minute per step on two CPU cores, so it defaults to 1 on CPU and 4 on CUDA.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402
import torch  # noqa: E402

from reflectdepth import bench  # noqa: E402

LEVERS = ("eager_fp32", "channels_last", "bf16", "bf16_channels_last")


def measure(spec: bench.BenchSpec, steps: int, device: torch.device) -> list[list[object]]:
    nets = bench.build_networks(spec)
    rows = []
    ref = None
    for lever in LEVERS:
        settings = bench.LEVERS[lever]
        if settings.get("bf16") and not bench.bf16_supported(device):
            continue
        fn = bench.train_step_call(nets, spec, settings, device)
        t = bench.time_calls(fn, steps, 1, device)
        ref = ref or t["median_s"]
        rows.append([
            f"{spec.name} {spec.size[0]}x{spec.size[1]}", lever, spec.train_batch,
            f"{t['median_s']:.3f}", f"{spec.train_batch / t['median_s']:.2f}",
            f"{ref / t['median_s']:.2f}x",
        ])  # fmt: skip
        print(rows[-1], file=sys.stderr, flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cpu-batch", type=int, default=4)
    p.add_argument("--paper-batch", type=int, default=None)
    p.add_argument("--steps", type=int, default=5, help="timed steps (after 1 warm-up)")
    p.add_argument("--paper-steps", type=int, default=2)
    p.add_argument("--configs", default="cpu,paper")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--force-record", action="store_true")
    args = p.parse_args()
    device = torch.device(args.device)
    monitor = _report.LoadMonitor().start()
    rows = []
    for name in args.configs.split(","):
        spec = bench.PRESETS[name]
        if name == "cpu":
            spec = dataclasses.replace(spec, train_batch=args.cpu_batch)
            steps = args.steps
        else:
            batch = args.paper_batch or (4 if device.type == "cuda" else 1)
            spec = dataclasses.replace(spec, train_batch=batch)
            steps = args.paper_steps
        rows += measure(spec, steps, device)
    other = monitor.stop()
    text = _report.table(["config", "lever", "batch", "s / step", "images / s", "vs fp32"], rows)
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores\n{text}")
    if not args.no_record:
        body = (
            "One `DepthSystem` training step (forward, warp, loss, backward, Adam + SGD), "
            "random-initialised networks, median of the timed steps after one warm-up.\n\n" + text
        )
        _report.update_benchmarks_md(
            "train", _report.section("training throughput", body, other, args.force_record)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
