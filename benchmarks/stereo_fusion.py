"""Choose the stereo fusion's reach and confidence on synthetic scenes (BENCHMARKS.md,
"Stereo fusion").

    python benchmarks/stereo_fusion.py --data /tmp/fuse_v1 /tmp/fuse_v2 [--weights W]

For every scene of the datasets (all splits) whose water plane comes from the reflection,
the model's dry depth (its defaults, without fusion) is corrected towards the reflection's
stereo depth with :func:`reflectdepth.mirror_stereo.stereo_correction` for a grid of
``sigma`` (pixels) and ``k``; prints the non-reflective AbsRel (per-image median scaling,
GT water and predicted water excluded) of each, the network's alone, and the stereo's and
the network's on the matched pixels. Make the datasets with e.g.

    reflectdepth synth /tmp/fuse_v1 --num 60 --size 512x256 --seed 7
    reflectdepth synth /tmp/fuse_v2 --num 60 --size 512x256 --seed 7 --generator 2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from reflectdepth import io
from reflectdepth.mirror_stereo import mirror_stereo_depth, stereo_correction
from reflectdepth.pipeline import Predictor

SIGMAS = (2.0, 4.0, 8.0, 16.0, 32.0)
KS = (0.02, 0.1, 0.3, 0.6, 1.0, 2.0)


def _abs_rel(depth: np.ndarray, gt: np.ndarray, sel: np.ndarray) -> float:
    scale = np.median(gt[sel]) / np.median(depth[sel])
    return float(np.mean(np.abs(depth[sel] * scale - gt[sel]) / gt[sel]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", nargs="+", required=True, help="datasets in our layout")
    parser.add_argument("--weights", default=None, help="model (default: the shipped one)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    predictor = Predictor.from_weights(args.weights, fuse="none")
    grid = [(s, k) for s in SIGMAS for k in KS]
    rows: dict = {"network": [], "stereo (matched px)": [], "network (matched px)": []}
    rows.update({g: [] for g in grid})
    coverage = []
    for root in map(Path, args.data):
        cameras = json.loads((root / "cameras.json").read_text())
        for name in sorted(cameras):
            rgb = io.read_image(root / "rgb" / f"{name}.png")
            gt = io.read_depth(root / "depth" / f"{name}.png")
            gt_water = io.read_mask(root / "mask" / f"{name}.png")
            K = np.asarray(cameras[name]["K"], np.float64)
            pred = predictor.predict(rgb, K=K)
            if pred.plane_source != "reflection":
                continue
            dry = ~pred.mask
            stereo = mirror_stereo_depth(
                rgb, pred.mask, K, pred.normal, distance=pred.distance
            ).depth
            net = pred.network_depth
            sel = (gt > 0) & ~gt_water & dry
            rows["network"].append(_abs_rel(net, gt, sel))
            matched = sel & (stereo > 0)
            coverage.append(matched.sum() / max(sel.sum(), 1))
            if matched.sum() > 50:
                rows["stereo (matched px)"].append(_abs_rel(stereo, gt, matched))
                rows["network (matched px)"].append(_abs_rel(net, gt, matched))
            for sigma, k in grid:
                fused = stereo_correction(net, stereo * dry, sigma=sigma, k=k)
                rows[(sigma, k)].append(_abs_rel(fused, gt, sel))
    print(f"{len(rows['network'])} scenes with a reflection plane; stereo covers "
          f"{100 * np.mean(coverage):.1f} % of their dry GT pixels")  # fmt: skip
    print("| what | non-reflective AbsRel |\n|---|---|")
    for key, values in rows.items():
        label = f"fused, sigma {key[0]:g} px, k {key[1]:g}" if isinstance(key, tuple) else key
        print(f"| {label} | {np.mean(values):.4f} |")


if __name__ == "__main__":
    main()
