"""How much of a model's entire-image AbsRel is a scale mismatch between dry land and water?

The entire-image row median-scales the plane-completed depth once per image, so a dry depth
and a water plane that disagree in scale cost more there than either region does alone.
Per test image (GT water mask given to the model, GT depth in (0, max_depth]):

- ``ratio``: ln of (median GT / median pred on the water) / (the same on the dry pixels);
  0 = the two regions share one scale;
- ``entire``: the protocol's entire-image AbsRel (as ``reflectdepth evaluate``);
- ``oracle``: the same after rescaling the water's depth by the GT ratio (an oracle that
  shows the cost of the mismatch; it uses GT and is not a method).

    python research/scale_consistency.py --weights SEG --weights DEPTH --num 100
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from reflectdepth import io
from reflectdepth.data.dataset import WaterSceneDataset
from reflectdepth.evaluation import image_to_uint8
from reflectdepth.metrics import depth_metrics
from reflectdepth.pipeline import Predictor


def abs_rel(depth: np.ndarray, gt: np.ndarray, max_depth: float) -> float:
    """The protocol's AbsRel (median scaling) of one image."""
    pred, target = torch.from_numpy(depth)[None, None], torch.from_numpy(gt)[None, None]
    return depth_metrics(pred, target, max_depth=max_depth)["abs_rel"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/synth")
    p.add_argument("--split", default="test")
    p.add_argument("--weights", action="append", required=True)
    p.add_argument("--num", type=int, default=100, help="first N images of the split")
    p.add_argument("--max-depth", type=float, default=120.0)
    p.add_argument("--json", help="write the per-image rows and means here")
    args = p.parse_args(argv)

    predictor = Predictor.from_weights(args.weights)
    dataset = WaterSceneDataset(args.data, split=args.split)
    rows = []
    for i in range(min(args.num, len(dataset))):
        s = dataset[i]
        gt = s["depth"][0].numpy().astype(np.float32)
        water = s["mask"][0].numpy() > 0.5
        K = s["K"].double().numpy()
        pred = predictor.predict(image_to_uint8(s["image"]), K=K, mask=water)
        depth = pred.depth.astype(np.float32)
        valid = (gt > 0) & (gt <= args.max_depth) & (depth > 0)
        dry, wet = valid & ~water, valid & water
        if dry.sum() < 10 or wet.sum() < 10:
            continue
        s_dry = np.median(gt[dry]) / np.median(depth[dry])
        s_wet = np.median(gt[wet]) / np.median(depth[wet])
        oracle = np.where(water, depth * (s_wet / s_dry), depth)
        rows.append({
            "name": s["name"],
            "ratio": float(np.log(s_wet / s_dry)),
            "entire": abs_rel(depth, gt, args.max_depth),
            "oracle": abs_rel(oracle, gt, args.max_depth),
        })  # fmt: skip
    keys = ("ratio", "entire", "oracle")
    means = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    means["abs_ratio"] = float(np.mean([abs(r["ratio"]) for r in rows]))
    print(f"{len(rows)} images")
    for k, v in means.items():
        print(f"  {k:>10}: {v:.3f}")
    if args.json:
        io.write_json(args.json, {"means": means, "rows": rows, "args": vars(args)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
