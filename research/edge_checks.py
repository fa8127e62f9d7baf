"""Label-free scores of the dry depth where the reflection's stereo rarely matches: the
waterline's shape and the share of dry pixels beyond the water plane, per model, on a folder
of photos (findings §26).

For each photo whose plane is the reflection's, with the predictor's level but no fusion and
no shoreline (``fuse="none"``, ``shoreline="off"``: the network's own depth, levelled):

* ``waterline AbsRel``: the network depth at the waterline pixels against the plane's depth
  there (:func:`reflectdepth.shoreline.shoreline_depth`), median-scaled per photo, over the
  photos with 50 such pixels (mean and median);
* ``beyond the plane``: the share of the dry pixels whose depth lies beyond the plane along
  its ray, at least 5° below the horizon (:func:`reflectdepth.shoreline.plane_bound`;
  physically none), and those pixels' mean log excess.

Both see the land near the water, which the stereo's matches (the reflected faces of things)
mostly miss; neither sees the far dry land. §26 asks whether they rank ``adapt``'s
``prior_weight`` as `dev/`'s labels did (1 better than 0.5).

    .venv/bin/python research/edge_checks.py --photos ../shared/foreign/pool --every 2 \\
        --weights shipped runs/adapt_s19/model.safetensors runs/adapt_s21/model.safetensors \
        runs/adapt_s22/model.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from reflectdepth import io, lean
from reflectdepth.shoreline import plane_bound, shoreline_depth
from reflectdepth.training.adapt_data import find_photos


def scores(weights: str | None, photos: list, min_pixels: int = 50) -> dict[str, float]:
    """The module docstring's scores of one model over ``photos`` (``find_photos``')."""
    predictor = lean.LeanPredictor.from_weights(weights, fuse="none", shoreline="off")
    lines, shares, excess, planes = [], [], [], 0
    for photo in photos:
        pred = predictor.predict(io.read_image(photo.path), K=photo.K)
        if pred.plane_source != "reflection":
            continue
        planes += 1
        depth = pred.network_depth
        shore = shoreline_depth(pred.mask, pred.K, pred.normal, pred.distance)
        on = (shore > 0) & (depth > 0)
        if on.sum() >= min_pixels:
            scale = np.median(shore[on] / depth[on])
            lines.append(np.mean(np.abs(depth[on] * scale - shore[on]) / shore[on]))
        bounded, moved = plane_bound(depth, pred.mask, pred.K, pred.normal, pred.distance)
        shares.append(moved / max(int((~pred.mask).sum()), 1))
        beyond = bounded < depth
        excess.append(float(np.mean(np.log(depth[beyond] / bounded[beyond]))) if moved else 0.0)
    return {
        "planes": planes,
        "waterline_photos": len(lines),
        "waterline_mean": float(np.mean(lines)),
        "waterline_median": float(np.median(lines)),
        "beyond_share": float(np.mean(shares)),
        "beyond_log_excess": float(np.mean(excess)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photos", required=True, help="a folder (or a dataset: its rgb/, K)")
    ap.add_argument("--every", type=int, default=1, help="every N-th photo")
    ap.add_argument("--weights", nargs="+", default=["shipped"], help="bundles; shipped = ours")
    args = ap.parse_args()
    photos = find_photos(args.photos)[:: args.every]
    print(f"{args.photos}: {len(photos)} photos")
    print("| model | photos with a reflection plane | waterline AbsRel: mean / median (photos) "
          "| dry pixels beyond the plane | their mean log excess |")  # fmt: skip
    print("|---|---|---|---|---|")
    for weights in args.weights:
        s = scores(None if weights == "shipped" else weights, photos)
        name = weights if weights == "shipped" else Path(weights).parent.name or weights
        print(f"| {name} | {s['planes']} | {s['waterline_mean']:.4f} / "
              f"{s['waterline_median']:.4f} ({s['waterline_photos']}) | "
              f"{100 * s['beyond_share']:.2f} % | {s['beyond_log_excess']:.3f} |",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
