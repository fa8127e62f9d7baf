"""Accuracy gate of the bf16 lever: AbsRel of bf16 autocast against fp32 on a test split.

The same trained model predicts every test image twice — fp32 and bf16 autocast (with
channels-last, the fast combination) — and both are scored with the paper's protocol
(median scaling, GT in (0, 120]; the plane-completed depth over the entire image). The
lever may become a default only if the relative AbsRel change is below 1 %. Masks: the
model's segmentation when it has one, else the GT masks (both runs use the same).

    .venv/bin/python benchmarks/bf16_accuracy.py [--weights PATH ...] [--data DIR]
        [--split test] [--limit N] [--num 100]

Without ``--weights`` it uses the shipped model and stops (without failing) when there is
none. Without ``--data`` it generates ``--num`` synthetic scenes (seed 12345) at the
model's input size and scores all of them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

MAX_CHANGE = 0.01


def evaluate(weights: list[str] | None, data: Path, split: str, limit: int | None) -> dict:
    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.evaluation import image_to_uint8
    from reflectdepth.metrics import DepthMetricAccumulator
    from reflectdepth.pipeline import Predictor

    predictors = {
        "fp32": Predictor.from_weights(weights),
        "bf16": Predictor.from_weights(weights, precision="bf16", channels_last=True),
    }
    use_gt_mask = predictors["fp32"].seg_net is None
    acc = {k: DepthMetricAccumulator(median_scaling=True, max_depth=120.0) for k in predictors}
    times = {k: 0.0 for k in predictors}
    dataset = WaterSceneDataset(data, split=split)
    n = len(dataset) if limit is None else min(limit, len(dataset))
    worst = {"all": 0.0, "network, non-water": 0.0, "plane, water (same mask)": 0.0}
    flips, rels = [], []
    normal_deg = 0.0
    for i in range(n):
        sample = dataset[i]
        image = image_to_uint8(sample["image"])
        mask = sample["mask"][0].numpy() > 0.5 if use_gt_mask else None
        gt = sample["depth"][None].float()
        preds = {}
        for name, predictor in predictors.items():
            t0 = time.perf_counter()
            preds[name] = predictor.predict(image, K=sample["K"].double().numpy(), mask=mask)
            times[name] += time.perf_counter() - t0
            acc[name].update(torch.from_numpy(preds[name].depth)[None, None], gt)
        a, b = preds["fp32"], preds["bf16"]
        same = a.mask == b.mask
        flips.append(float((~same).mean()))
        cos = float(np.clip(a.normal @ b.normal, -1.0, 1.0))
        normal_deg = max(normal_deg, float(np.degrees(np.arccos(cos))))
        for key, ref, other, where in (
            ("all", a.depth, b.depth, np.ones_like(same)),
            ("network, non-water", a.network_depth, b.network_depth, ~a.mask & same),
            ("plane, water (same mask)", a.depth, b.depth, a.mask & same),
        ):
            keep = where & (ref > 0)
            if keep.any():
                rel = np.abs(other[keep] - ref[keep]) / ref[keep]
                worst[key] = max(worst[key], float(rel.max()))
                if key == "all":
                    rels.append(rel.astype(np.float32))
    out = {k: a.compute() for k, a in acc.items()}
    change = out["bf16"]["abs_rel"] / out["fp32"]["abs_rel"] - 1.0
    return {"metrics": out, "abs_rel_change": change, "images": n, "gt_mask": use_gt_mask,
            "max_pixel_rel_diff": worst["all"], "max_pixel_rel_diff_by_region": worst,
            "pixel_rel_diff_percentiles": {
                str(q): float(np.percentile(np.concatenate(rels), q)) for q in (50, 99, 99.9)},
            "mask_flip_fraction_mean": float(np.mean(flips)),
            "mask_flip_fraction_max": float(np.max(flips)), "max_normal_diff_deg": normal_deg,
            "seconds": times}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--weights", action="append", help="model (default: the shipped one)")
    p.add_argument("--data", help="dataset with GT (default: generate synthetic scenes)")
    p.add_argument("--split", default="test")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--num", type=int, default=100, help="scenes to generate without --data")
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args()
    from reflectdepth.pipeline import Predictor, default_weights_path

    if not args.weights and not default_weights_path().is_file():
        print("no shipped model (src/reflectdepth/weights/default.safetensors) and no "
              "--weights: the bf16 accuracy check needs a trained model; not run")  # fmt: skip
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(args.data) if args.data else Path(tmp) / "synth"
        if not args.data:
            from reflectdepth.data.synth import write_dataset

            size = Predictor.from_weights(args.weights).network_size or (256, 128)
            # a seed the training data did not use; every generated scene is unseen
            write_dataset(data, args.num, size=tuple(size), seed=12345, progress=False)
        split = args.split if args.data else None
        result = evaluate(args.weights, data, split, args.limit)
    rows = [[k, f"{v['abs_rel']:.4f}", f"{v['sq_rel']:.4f}", f"{v['rmse']:.3f}",
             f"{100 * v['a1']:.2f}", f"{result['seconds'][k]:.1f}"]
            for k, v in result["metrics"].items()]  # fmt: skip
    ok = abs(result["abs_rel_change"]) < MAX_CHANGE
    text = _report.table(["precision", "AbsRel", "SqRel", "RMS", "delta<1.25 %", "total s"], rows)
    text += (
        f"\n\nAbsRel change bf16 vs fp32: {100 * result['abs_rel_change']:+.3f} % "
        f"({'passes' if ok else 'FAILS'} the < 1 % gate); largest per-pixel relative depth "
        f"difference {result['max_pixel_rel_diff']:.3g}; {result['images']} images, "
        f"{'GT' if result['gt_mask'] else 'predicted'} masks; weights "
        f"{args.weights or 'shipped'}; data {args.data or 'generated synthetic scenes'}."
        "\n\nWhere the largest per-pixel differences are: "
        + "; ".join(f"{k} {v:.3g}" for k, v in result["max_pixel_rel_diff_by_region"].items())
        + "; percentiles of the per-pixel relative difference over all pixels: "
        + ", ".join(f"{q}th {v:.2g}" for q, v in result["pixel_rel_diff_percentiles"].items())
        + f"; water-mask pixels that flip: {100 * result['mask_flip_fraction_mean']:.3f} % "
        f"on average, at most {100 * result['mask_flip_fraction_max']:.3f} % of an image; "
        f"largest plane-normal difference {result['max_normal_diff_deg']:.3f}°."
    )
    print(f"{_report.command()}\n{_report.machine()}\n{text}")
    if not args.no_record:
        body = "Entire image, plane-completed depth, median scaling (DESIGN §8).\n\n" + text
        # Accuracy does not depend on machine load: record it whatever the load.
        section = _report.section("bf16 accuracy gate", body, float("nan"),
                                  load_independent=True)  # fmt: skip
        _report.update_benchmarks_md("bf16", section)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
