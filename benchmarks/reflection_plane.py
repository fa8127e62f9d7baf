"""Accuracy and speed of the water-plane normal from the reflection (reflectdepth.reflection_plane).

Per image of a split with GT planes (``cameras.json``): the angle between the estimated
normal and the GT one, next to the level plane's (the pose net's answer in our self-supervised
runs, findings §9); images where too few matches agree count with the level plane (what
``--plane reflection`` falls back to is the pose net's normal, which is level there). GT
masks, the images as stored.

    python benchmarks/reflection_plane.py --data data/synth --split test
    python benchmarks/reflection_plane.py --split train --limit 460 --min-inliers 6
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import machine  # noqa: E402

from reflectdepth import io  # noqa: E402
from reflectdepth.data.dataset import WaterSceneDataset  # noqa: E402
from reflectdepth.evaluation import (  # noqa: E402
    MAX_DEPTH,
    ConstantDepthPredictor,
    dry_depth_prior,
    image_to_uint8,
)
from reflectdepth.metrics import DepthMetricAccumulator  # noqa: E402
from reflectdepth.reflection_plane import (  # noqa: E402
    LEVEL,
    estimate_plane_normal,
    normal_angle_deg,
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/synth")
    p.add_argument("--split", default="test")
    p.add_argument("--limit", type=int, default=None, help="first N images of the split")
    p.add_argument("--min-inliers", type=int, default=4)
    p.add_argument("--prior-split", default="train", help="split of the dry-depth prior")
    p.add_argument("--json", help="write the summary and per-image rows here")
    args = p.parse_args(argv)

    dataset = WaterSceneDataset(args.data, split=args.split)
    n = len(dataset) if args.limit is None else min(args.limit, len(dataset))
    prior = dry_depth_prior(args.data, args.prior_split)
    baseline = ConstantDepthPredictor(prior, plane="level")
    priors = {k: DepthMetricAccumulator(True, MAX_DEPTH) for k in ("level", "reflection", "gt")}
    rows, seconds = [], 0.0
    for i in range(n):
        s = dataset[i]
        if not bool(s["has_plane"]):
            continue
        image = image_to_uint8(s["image"])
        mask = s["mask"][0].numpy() > 0.5
        K = s["K"].double().numpy()
        start = time.perf_counter()
        found = estimate_plane_normal(image, mask, K, min_inliers=args.min_inliers)
        seconds += time.perf_counter() - start
        truth = s["plane_normal"].double().numpy()
        normal = LEVEL if found.normal is None else found.normal
        gt = s["depth"][None].float()
        for key, n_ in (("level", LEVEL), ("reflection", normal), ("gt", truth)):
            depth = baseline.predict(image, K=K, mask=mask, plane_normal=n_).depth
            priors[key].update(torch.from_numpy(depth)[None, None], gt)
        rows.append({
            "name": s["name"],
            "found": found.normal is not None,
            "matches": found.matches,
            "inliers": found.inliers,
            "error_deg": normal_angle_deg(normal, truth),
            "level_error_deg": normal_angle_deg(LEVEL, truth),
        })  # fmt: skip
    if not rows:
        raise SystemExit(f"{args.data}: no image of split {args.split!r} has a GT plane")
    err = np.array([r["error_deg"] for r in rows])
    level = np.array([r["level_error_deg"] for r in rows])
    summary = {
        "images": len(rows),
        "found_fraction": float(np.mean([r["found"] for r in rows])),
        "median_matches": float(np.median([r["matches"] for r in rows])),
        "error_mean_deg": float(err.mean()),
        "error_median_deg": float(np.median(err)),
        "error_p90_deg": float(np.percentile(err, 90)),
        "level_mean_deg": float(level.mean()),
        "level_median_deg": float(np.median(level)),
        "better_than_level": float(np.mean(err < level)),
        "ms_per_image": 1000.0 * seconds / len(rows),
        "dry_prior_camera_heights": prior,
        "constant_plane_entire_abs_rel": {k: a.compute()["abs_rel"] for k, a in priors.items()},
        "machine": machine(),
    }
    print(
        f"{summary['images']} images of {args.data} ({args.split}); a plane found on "
        f"{summary['found_fraction']:.0%} (median {summary['median_matches']:.0f} matches), "
        f"{summary['ms_per_image']:.0f} ms each\n"
        f"  normal error, reflection: mean {summary['error_mean_deg']:.2f}°, median "
        f"{summary['error_median_deg']:.2f}°, p90 {summary['error_p90_deg']:.2f}°\n"
        f"  normal error, level plane: mean {summary['level_mean_deg']:.2f}°, median "
        f"{summary['level_median_deg']:.2f}°\n"
        f"  reflection better than level on {summary['better_than_level']:.0%} of the images\n"
        f"  constant dry depth ({prior:.2f} camera heights, {args.prior_split} split) + plane, "
        "entire-image AbsRel: "
        + ", ".join(f"{k} {v:.3f}" for k, v in summary["constant_plane_entire_abs_rel"].items())
    )
    if args.json:
        io.write_json(args.json, {"summary": summary, "rows": rows, "args": vars(args)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
