"""Per-stage latency, FLOPs and the CPU levers at the CPU config's sizes and the paper's size.

Runs ``reflectdepth.bench.run_bench`` (what ``reflectdepth bench`` runs) for each case and
writes one table per case into the "stages" section of BENCHMARKS.md, with the machine's
fp32 and bf16 matmul rates measured in the same run as the ceiling.

    .venv/bin/python benchmarks/stages.py [--cases cpu:256x128,cpu:512x256,paper:1024x512]
        [--repeats 5] [--compile] [--onnx] [--json FILE]

It runs under the allocator set-up the ``reflectdepth`` command uses (``reflectdepth.runtime``:
glibc tunables by default; ``REFLECTDEPTH_ALLOCATOR=system`` measures without), re-executing
itself once at start-up as the command does. The paper case on two CPU cores takes many
minutes (two width-64 U-Nets, 771 GFLOP each); ``--paper-repeats`` keeps it short.
``--flops-only`` records just the parameters and FLOPs
(no timing, so any machine load is fine).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402

from reflectdepth import bench, runtime  # noqa: E402


def case_table(result: dict) -> str:
    rows = []
    for stage, e in result["stages"].items():
        ref = e["levers"]["eager_fp32"]
        for lever, r in e["levers"].items():
            rows.append([
                stage if lever == "eager_fp32" else "", lever, e["batch"],
                f"{e['flops'] / 1e9:.2f}" if lever == "eager_fp32" else "",
                f"{r['median_s'] * 1e3:.1f}", f"{r['per_image_s'] * 1e3:.1f}",
                f"{ref['median_s'] / r['median_s']:.2f}x", f"{r['gflops_per_s']:.0f}",
                f"{100 * r['fraction_of_peak']:.0f}% ({r['peak']})",
                f"{r.get('peak_tensor_bytes', 0) / 2**20:.0f}",
            ])  # fmt: skip
    rates = ", ".join(f"{k} {v['gflops']:.0f} GFLOP/s" for k, v in result["matmul"].items())
    spec = result["spec"]
    head = (
        f"**{spec['name']} config at {spec['size'][0]}x{spec['size'][1]}** (widths seg "
        f"{spec['seg_width']} / depth {spec['depth_width']}, pose {spec['pose']}); matmul "
        f"ceiling {rates}; allocator {result['allocator']['mode']}; median of "
        f"{result['repeats']} runs after {result['warmup']} warm-up runs.\n\n"
    )
    return head + _report.table(
        ["stage", "lever", "batch", "GFLOP", "median ms", "ms / image", "vs eager fp32",
         "GFLOP/s", "of peak", "tensor MiB"], rows)  # fmt: skip


def flops_table(cases: list[str]) -> str:
    """Parameters and FLOPs per stage (no timing: independent of the machine's load)."""
    import torch

    rows = []
    for case in cases:
        config, size = case.split(":")
        spec = bench.resolve_spec(config, tuple(int(v) for v in size.lower().split("x")))
        nets = bench.build_networks(spec)
        inputs = bench._inputs(spec, 1, torch.device("cpu"))
        eager = bench.LEVERS["eager_fp32"]
        for stage in ("segmentation", "depth", "pose", "predict", "train_step"):
            fn = bench._stage_call(stage, nets, spec, inputs, eager, torch.device("cpu"), 1)
            params = sum(p.numel() for p in nets[stage].parameters()) if stage in nets else None
            rows.append([f"{spec.name} {spec.size[0]}x{spec.size[1]}", stage,
                         "-" if params is None else f"{params / 1e6:.2f} M",
                         f"{bench.count_flops(fn) / 1e9:.1f}"])  # fmt: skip
            print(rows[-1], file=sys.stderr, flush=True)
    return _report.table(["config", "stage (batch 1)", "parameters", "GFLOP"], rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cases", default="cpu:256x128,cpu:512x256,paper:1024x512")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--paper-repeats", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--compile", action="store_true", help="add the torch.compile levers")
    p.add_argument("--onnx", action="store_true", help="add the onnxruntime lever")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", help="write all results as JSON")
    p.add_argument("--no-record", action="store_true", help="do not update BENCHMARKS.md")
    p.add_argument("--force-record", action="store_true", help="record even on a busy machine")
    p.add_argument("--flops-only", action="store_true",
                   help="only parameters and FLOPs per stage (no timing)")  # fmt: skip
    args = p.parse_args()
    env = runtime.allocator_env()
    if env is not None:  # glibc reads its tunables only at start-up
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    if args.flops_only:
        text = flops_table(args.cases.split(","))
        print(f"{_report.command()}\n{_report.machine()}\n{text}")
        if not args.no_record:
            body = (
                "Random-initialised networks (the counts do not depend on the weights). "
                "FlopCounterMode: convolutions and matrix products, 2 FLOPs per multiply-add; "
                "`predict` = segmentation + depth + pose + plane completion; `train_step` = "
                "depth + pose forward, warp, loss and backward.\n\n" + text
            )
            section = _report.section("parameters and FLOPs", body, float("nan"),
                                      load_independent=True)  # fmt: skip
            _report.update_benchmarks_md("flops", section)
        return 0
    levers = list(bench.DEFAULT_LEVERS)
    levers += ["compile", "compile_bf16_channels_last"] if args.compile else []
    levers += ["onnx"] if args.onnx else []
    monitor = _report.LoadMonitor().start()
    results, parts = [], []
    for case in args.cases.split(","):
        config, size = case.split(":")
        spec = bench.resolve_spec(config, tuple(int(v) for v in size.lower().split("x")))
        repeats = args.paper_repeats if spec.name == "paper" else args.repeats
        stages = bench.STAGES if spec.name != "paper" else (
            "segmentation", "depth", "pose", "plane", "predict", "train_step")  # fmt: skip
        print(f"== {case}", file=sys.stderr, flush=True)
        case_monitor = _report.LoadMonitor().start()
        result = bench.run_bench(
            spec, device=args.device, repeats=repeats, warmup=args.warmup, stages=stages,
            levers=levers, predict_batch=4 if spec.name != "paper" else 1,
            progress=lambda line: print(f"  {line}", file=sys.stderr, flush=True),
        )  # fmt: skip
        case_load = case_monitor.stop()
        result["other_load"] = case_load
        results.append(result)
        if _report.quiet(case_load) or args.force_record:
            parts.append(case_table(result))
        else:  # one busy case does not spoil the others' figures
            parts.append(
                f"**{spec.name} config at {spec.size[0]}x{spec.size[1]}**: to be measured on a "
                f"quiet machine (other processes used {case_load:.2f} cores during this case)."
            )
        print(bench.format_table(result), flush=True)
    other = monitor.stop()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores")
    if not args.no_record:
        body = (
            "Random-initialised networks, batch 1 unless stated. `of peak`: achieved GFLOP/s "
            "(convolutions and matmuls, 2 FLOPs per multiply-add, FlopCounterMode) over the "
            "matmul rate measured in the same run (bf16 rate for bf16 levers). `tensor MiB`: "
            "peak live tensor memory of one call.\n\n" + "\n\n".join(parts)
        )
        _report.update_benchmarks_md(
            "stages", _report.section("stages and CPU levers", body, other, args.force_record)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
