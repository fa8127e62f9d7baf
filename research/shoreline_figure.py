"""The figure of findings §23: where the waterline is, and what levelling by it does.

For one of our synthetic scenes (``--data`` in our layout, ``--name`` a photo of it): the
photo with the waterline pixels of its predicted mask (:func:`reflectdepth.shoreline.
shoreline_depth`, red); the depth with ``--shoreline off`` and ``on`` (the shipped model,
its defaults otherwise; each median-scaled to the ground truth, as ``evaluate`` scores it);
the ground truth; all depths on one colour scale; the entire image's AbsRel in the titles.

    .venv/bin/python research/shoreline_figure.py --data /tmp/pl_v2b --name scene_000001 \\
        --out docs/shoreline.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from reflectdepth import io
    from reflectdepth.lean import LeanPredictor
    from reflectdepth.shoreline import shoreline_depth

    root = Path(args.data)
    rgb = io.read_image(next((root / "rgb").glob(f"{args.name}.*")))
    gt = io.read_depth(root / "depth" / f"{args.name}.png")
    K = np.array(json.loads((root / "cameras.json").read_text())[args.name]["K"])
    preds = {m: LeanPredictor.from_weights(shoreline=m).predict(rgb, K=K) for m in ("off", "on")}
    on = preds["on"]
    shore = shoreline_depth(on.mask, on.K, on.normal, on.distance) > 0
    overlay = rgb.copy()
    rows, cols = np.nonzero(shore)
    for dr in (-1, 0, 1):  # three rows thick, to be seen
        overlay[np.clip(rows + dr, 0, rgb.shape[0] - 1), cols] = (255, 0, 0)
    valid = (gt > 0) & (gt <= 120.0)  # evaluate's range
    panels = [("photo and its waterline (red)", overlay, None)]
    for mode, pred in preds.items():
        scaled = pred.depth * np.median(gt[valid]) / np.median(pred.depth[valid])
        rel = float(np.mean(np.abs(scaled[valid] - gt[valid]) / gt[valid]))
        title = f"--shoreline {mode}: level from {pred.level_source}, AbsRel {rel:.3f}"
        panels.append((title, scaled, valid))
    panels.append(("ground truth", gt, valid))
    vmax = float(np.percentile(gt[valid], 98))
    fig, axes = plt.subplots(2, 2, figsize=(10, 5.4), constrained_layout=True)
    for ax, (title, image, mask) in zip(axes.flat, panels, strict=True):
        if mask is None:
            ax.imshow(image)
        else:
            shown = ax.imshow(np.where(mask, image, np.nan), cmap="magma_r", vmin=0, vmax=vmax)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.colorbar(shown, ax=axes, shrink=0.7, label="depth (m)")
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
