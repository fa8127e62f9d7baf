"""The figure of findings §26: the dry land that a depth puts beyond the water plane.

For one photo of a folder (unlabeled: ``--photos`` a folder or a dataset's rgb/ with its
cameras.json, ``--name`` the photo's file name): the photo, and for each ``--weights`` model
its network depth levelled as the predictor levels it (``fuse="none"``, ``shoreline="off"``)
and, over the photo, in red the dry pixels whose depth lies beyond the water plane along
their ray (:func:`reflectdepth.shoreline.plane_bound`; physically none), with their share of
the dry pixels in the title.

    .venv/bin/python research/plane_bound_figure.py --photos ../shared/foreign/pool \\
        --name 0184.jpg --weights shipped runs/adapt_s19/model.safetensors \\
        --out docs/plane_bound.jpg
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photos", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--weights", nargs="+", default=["shipped"], help="bundles; shipped = ours")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from reflectdepth import io, lean
    from reflectdepth.shoreline import plane_bound
    from reflectdepth.training.adapt_data import find_photos

    photo = next(p for p in find_photos(args.photos) if p.path.name == args.name)
    rgb = io.read_image(photo.path)
    fig, axes = plt.subplots(len(args.weights), 2, figsize=(10, 2.6 * len(args.weights)),
                             squeeze=False)  # fmt: skip
    for row, weights in zip(axes, args.weights, strict=True):
        name = "shipped" if weights == "shipped" else Path(weights).parent.name
        predictor = lean.LeanPredictor.from_weights(
            None if weights == "shipped" else weights, fuse="none", shoreline="off"
        )
        pred = predictor.predict(rgb, K=photo.K)
        depth = pred.network_depth
        bounded, moved = plane_bound(depth, pred.mask, pred.K, pred.normal, pred.distance)
        beyond = bounded < depth
        row[0].imshow(np.log(np.where(pred.mask, np.nan, np.maximum(depth, 1e-3))), cmap="magma_r")
        row[0].set_title(f"{name}: network depth, log (water blank)", fontsize=9)
        over = rgb.copy()
        over[beyond] = (0.35 * over[beyond] + 0.65 * np.array([255, 0, 0])).astype(np.uint8)
        row[1].imshow(over)
        share = 100.0 * moved / max(int((~pred.mask).sum()), 1)
        row[1].set_title(f"{name}: dry land beyond the water plane ({share:.1f} % of dry)",
                         fontsize=9)  # fmt: skip
        for ax in row:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
