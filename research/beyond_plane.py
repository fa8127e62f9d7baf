"""Land that lies beyond the water: can the depth say where the mask missed a reflection?

Session 13, issue 15. A surface the camera sees below the horizon stands on or above the
water, so along its ray it is no farther than the water plane: ``z ≤ z_plane = d / (n·r)``
(``r = K⁻¹(u, v, 1)``, ``n`` camera → water, ``d`` the camera's distance from the plane;
DESIGN.md §2). A pixel the segmentation calls land whose network depth is well *beyond* the
plane breaks that: either the depth is wrong there or the pixel shows a reflection (the
virtual scene lies beyond the mirror) — water the mask missed.

On scenes with ground truth, for the candidates of ``reflection_teacher.candidate_land``
(land below the horizon and below the water's top in their column) this prints, per factor
``k``, the pixels with ``z_network > k · z_plane`` (*flags*): how many are water (precision)
and what fraction of the water the mask missed they recover. Pooled over the scenes' pixels.

    .venv/bin/python research/beyond_plane.py --data /tmp/sel_v2 [--weights W] [--limit 60]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image
from reflection_teacher import candidate_land

from reflectdepth import io
from reflectdepth.lean import plane_depth
from reflectdepth.predictor import Predictor, default_weights_path

FACTORS = (1.0, 1.1, 1.25, 1.5, 2.0, 3.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--weights", default=None)
    parser.add_argument("--limit", type=int, default=60)
    args = parser.parse_args()
    root = Path(args.data)
    cams = json.loads((root / "cameras.json").read_text())
    predictor = Predictor.from_weights(args.weights or default_weights_path())
    names = sorted(p.stem for p in (root / "rgb").iterdir())[: args.limit]
    gt_total = missed_total = init_tp = init_n = 0
    flags = {k: [0, 0] for k in FACTORS}  # k -> [flagged, flagged and water]
    per_scene = []
    for name in names:
        image = io.read_image(next((root / "rgb").glob(name + ".*")))
        gt = np.array(Image.open(root / "mask" / f"{name}.png")) > 0
        gt = gt[..., 0] if gt.ndim == 3 else gt
        K = np.asarray(cams[name]["K"], np.float64)
        pred = predictor.predict(image, K=K)
        mask = pred.mask.astype(bool)
        cand = candidate_land(mask, K, pred.normal)
        z_plane = plane_depth(pred.normal, pred.distance, K, *mask.shape)  # 0: no hit
        ratio = np.divide(
            pred.network_depth, z_plane, out=np.zeros_like(z_plane), where=z_plane > 0
        )
        missed = gt & ~mask
        gt_total += gt.sum()
        missed_total += missed.sum()
        init_tp += (gt & mask).sum()
        init_n += mask.sum()
        for k in FACTORS:
            f = cand & (ratio > k)
            flags[k][0] += f.sum()
            flags[k][1] += (f & gt).sum()
        f = cand & (ratio > 1.25)
        per_scene.append((name, int(missed.sum()), int(f.sum()), int((f & gt).sum())))
    print(f"{len(names)} scenes of {root}, weights {args.weights or 'shipped'}")
    print(f"initial mask P {init_tp / init_n:.4f} R {init_tp / gt_total:.4f}; "
          f"missed water {missed_total} px")  # fmt: skip
    print("k      flagged px   precision   missed water recovered")
    for k, (n, tp) in flags.items():
        print(f"{k:<6} {n:>10}   {tp / max(n, 1):9.3f}   {tp / max(missed_total, 1):8.1%}")
    print("worst scenes (missed px, flagged at k=1.25, of them water):")
    for row in sorted(per_scene, key=lambda r: -r[1])[:8]:
        print("  ", *row)


if __name__ == "__main__":
    main()
