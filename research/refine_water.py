"""Where test-time refinement moves the water's error: each photo before and after ``--refine``.

For every photo of a labelled set (our layout: ``rgb/``, ``depth/``, ``mask/``,
``cameras.json``) the model predicts twice, without and with ``--refine STEPS`` (its bundle's
objective; the stereo one for an adapted model), and the script prints, per photo, the level
source and factor, the water's and the dry region's AbsRel as ``evaluate`` scores them (the
water at the entire image's median scale, the dry region at its own), and
``ln(r_dry / r_water)``, the log ratio of the two regions' own median scales (GT over
prediction): 0 when the dry depth's level agrees with the water plane's, whatever the
image's scale. Then the means.

    .venv/bin/python research/refine_water.py --data /tmp/sel_v2 \
        --weights runs/s25/own_ema0/model.safetensors

Findings §29 (b). About 3.5 s a photo on two cores.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from reflectdepth import io
from reflectdepth.metrics import depth_metrics_per_image
from reflectdepth.predictor import Predictor


def scores(depth: np.ndarray, gt: np.ndarray, water: np.ndarray) -> dict[str, float]:
    """``depth``, ``gt`` (H, W) metres (0 = none), ``water`` bool (H, W) -> AbsRel as
    ``evaluate`` scores it (:func:`reflectdepth.metrics.depth_metrics_per_image`): the water
    at the entire image's median scale, the dry region at its own; and ``ln(r_dry /
    r_water)``, the log ratio of the two regions' own median scales."""
    d, g = torch.from_numpy(depth)[None], torch.from_numpy(gt)[None]
    wet, dry = torch.from_numpy(water)[None], torch.from_numpy(~water)[None]
    entire = depth_metrics_per_image(d, g)
    on_water = depth_metrics_per_image(d, g, wet, scale=entire["scale"])
    own_water, own_dry = depth_metrics_per_image(d, g, wet), depth_metrics_per_image(d, g, dry)
    return {
        "water": float(on_water["abs_rel"][0]),
        "dry": float(own_dry["abs_rel"][0]),
        "log_ratio": float(torch.log(own_dry["scale"][0] / own_water["scale"][0])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument(
        "--keep-level", choices=("on", "off"), default=None,
        help="Predictor.refine_keeps_level for the refined prediction (default: the library's)",
    )  # fmt: skip
    args = ap.parse_args()
    cameras = json.loads((args.data / "cameras.json").read_text())
    names = sorted(p.stem for p in (args.data / "rgb").glob("*.png"))[: args.limit]
    predictor = Predictor.from_weights(args.weights)
    if args.keep_level is not None:
        predictor.refine_keeps_level = args.keep_level == "on"
    rows = []
    for name in names:
        gt = io.read_depth(args.data / "depth" / f"{name}.png")
        water = io.read_mask(args.data / "mask" / f"{name}.png")
        K = np.asarray(cameras[name]["K"], np.float64)
        pair = []
        for steps in (0, args.steps):
            pred = predictor.predict(args.data / "rgb" / f"{name}.png", K=K, refine_steps=steps)
            pair.append({**scores(pred.depth, gt, water), "factor": pred.level_factor,
                         "level": pred.level_source, "plane": pred.plane_source})  # fmt: skip
        a, b = pair
        rows.append(pair)
        print(
            f"{name} plane {a['plane']:<10} level {a['level']:<9} factor {a['factor']:.3f} -> "
            f"{b['factor']:.3f}  ln(r_dry/r_water) {a['log_ratio']:+.3f} -> {b['log_ratio']:+.3f}"
            f"  water {a['water']:.3f} -> {b['water']:.3f}  dry {a['dry']:.3f} -> {b['dry']:.3f}",
            flush=True,
        )
    for key, label in (("log_ratio", "mean |ln(r_dry/r_water)|"), ("water", "mean water AbsRel"),
                       ("dry", "mean dry AbsRel")):  # fmt: skip
        f = np.abs if key == "log_ratio" else (lambda v: v)
        before = np.nanmean([f(a[key]) for a, _ in rows])
        after = np.nanmean([f(b[key]) for _, b in rows])
        print(f"{label}: {before:.4f} -> {after:.4f} (refine {args.steps})")


if __name__ == "__main__":
    main()
