"""The paper configuration at 1024x512 on a GPU: inference per frame and training images/s.

One prepared run for a machine with CUDA (target on an H100-class GPU: <= 10 ms per
1024x512 frame; the paper reports 78 ms on an RTX 2080 Super):

1. ``reflectdepth bench`` stages at the paper config (two width-64 U-Nets, free-pose
   ResNet18): segmentation, depth, pose, plane completion and the whole Predictor, each in
   eager fp32, TF32 off and on, bf16 and fp16 autocast, with and without channels-last
   (and ``torch.compile`` with ``--compile``), against the card's fp32/bf16/fp16 matmul rates
   measured in the same run;
2. one training step (batch 4, the paper config's) in fp32, bf16 and fp16 autocast:
   images/s.

Results go to ``$OUT`` (or ``--out``): ``gpu_paper.json`` (everything), ``gpu_paper.md``
(tables with the command, card and torch version, ready for BENCHMARKS.md) and the printed
tables. Run from the repository root:

    .venv/bin/python benchmarks/gpu_paper.py [--out DIR] [--repeats 20] [--compile]

Needs ~25 GB of GPU memory for the batch-4 training step at 1024x512 (``--train-batch``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402
import torch  # noqa: E402

from reflectdepth import bench  # noqa: E402

INFER_LEVERS = ["eager_fp32", "inference_mode", "channels_last", "bf16", "bf16_channels_last",
                "fp16", "fp16_channels_last"]  # fmt: skip


def rows_of(result: dict) -> list[list[object]]:
    rows = []
    for stage, e in result["stages"].items():
        for lever, r in e["levers"].items():
            rows.append([
                stage, lever, e["batch"], f"{e['flops'] / 1e9:.0f}",
                f"{r['median_s'] * 1e3:.2f}", f"{r['per_image_s'] * 1e3:.2f}",
                f"{e['batch'] / r['median_s']:.1f}",
                f"{100 * r['fraction_of_peak']:.0f}% ({r['peak']})",
                f"{(r.get('peak_tensor_bytes') or 0) / 2**30:.2f}",
            ])  # fmt: skip
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default=os.environ.get("OUT", "gpu_paper_out"))
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--train-batch", type=int, default=4)
    p.add_argument("--compile", action="store_true", help="add torch.compile levers")
    p.add_argument("--size", default="1024x512")
    args = p.parse_args()
    if not torch.cuda.is_available():
        print("gpu_paper.py: no CUDA device; nothing measured", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    spec = bench.resolve_spec("paper", size, args.train_batch)
    say = lambda line: print(f"  {line}", file=sys.stderr, flush=True)  # noqa: E731
    levers = INFER_LEVERS + (["compile", "compile_bf16_channels_last"] if args.compile else [])
    results = {"command": _report.command(), "machine": _report.machine(),
               "card": torch.cuda.get_device_name(0), "started": time.ctime()}  # fmt: skip
    for tf32 in (False, True):
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
        torch.backends.cudnn.benchmark = True
        key = "inference_tf32" if tf32 else "inference"
        results[key] = bench.run_bench(
            spec, device="cuda", repeats=args.repeats, warmup=args.warmup,
            stages=("segmentation", "depth", "pose", "plane", "predict"),
            levers=levers if not tf32 else ["eager_fp32", "channels_last"], predict_batch=1,
            progress=say,
        )  # fmt: skip
        (out / "gpu_paper.json").write_text(json.dumps(results, indent=1))
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    results["train"] = bench.run_bench(
        spec, device="cuda", repeats=max(3, args.repeats // 4), warmup=2,
        stages=("train_step",), levers=["eager_fp32", "bf16", "bf16_channels_last", "fp16"],
        progress=say,
    )  # fmt: skip
    (out / "gpu_paper.json").write_text(json.dumps(results, indent=1))
    headers = ["stage", "lever", "batch", "GFLOP", "median ms", "ms / image", "images / s",
               "of peak", "peak GiB"]  # fmt: skip
    md = [f"## Performance: paper config on a GPU ({results['card']})\n",
          f"Command: `{results['command']}`  ", f"Machine: {results['machine']}  ",
          f"Date: {results['started']}\n"]  # fmt: skip
    for key, title in (("inference", "Inference, TF32 off"), ("inference_tf32", "TF32 on"),
                       ("train", "Training step")):  # fmt: skip
        rates = ", ".join(f"{k} {v['gflops'] / 1e3:.0f} TFLOP/s"
                          for k, v in results[key]["matmul"].items())  # fmt: skip
        md += [
            f"**{title}** (matmul: {rates})\n",
            _report.table(headers, rows_of(results[key])),
            "",
        ]
    (out / "gpu_paper.md").write_text("\n".join(md))
    for key in ("inference", "inference_tf32", "train"):
        print(bench.format_table(results[key]))
    print(f"wrote {out / 'gpu_paper.json'} and {out / 'gpu_paper.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
