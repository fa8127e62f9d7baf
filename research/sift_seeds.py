"""Reflections the mask missed, found by SIFT: do matched keypoints mark missed water?

Session 23, issue 15 (water recall; findings §27). Where the segmentation misses water on
photos we did not make (canals mirroring their facades, findings §20 (b)), the water shows a
clear reflection, and the reflection's plane is found from exactly such reflections: SIFT
keypoints of the dry part matched to the water's, seen flipped upside down
(:mod:`reflectdepth.reflection_plane`). §20 (b) asked the dense mirror stereo whether an
uncertain pixel shows a reflection and found the cue too weak (its chance matches on quay
stone). SIFT's matches are sparser and stricter: Lowe's ratio test against every keypoint of
the flipped water and candidates, the reflection below its source in the same column band,
and the pair on an epipolar line of the photo's own plane (within 1 px).

Per photo (the predictor's mask, water probability and plane) and per ``low`` of
:data:`LOWS`, :func:`reflectdepth.reflection_mask.fill_missed_water` with that ``low``: the
candidates are land below the water's top in its column and below the plane's horizon with
a water probability of at least ``low``; a match whose reflection lands on one is a *seed*,
and each seed's connected region of candidates becomes water (the seeds' regions only, not
every uncertain pixel as the hysteresis of §20 (a) did). With ground truth this counts the
seeds at the predictor's ``GROW_LOW`` that are water (the cue's precision) and the share of
the added pixels that are water, and scores the grown mask's precision and recall, pooled
over the pixels; on a folder without labels (a user's photos) it counts the seeds and the
added pixels only. A diagnostic: nothing here changes the predictor.

    .venv/bin/python research/sift_seeds.py --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b /tmp/conf_v2
    .venv/bin/python research/sift_seeds.py --data ../shared/foreign/pool
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from reflectdepth import io
from reflectdepth.predictor import Predictor, default_weights_path
from reflectdepth.reflection_mask import (
    GROW_LOW,
    below_horizon,
    fill_candidates,
    fill_missed_water,
    reflection_seeds,
)
from reflectdepth.reflection_plane import estimate_plane_normal

LOWS = (0.02, 0.05, 0.1, 0.2, 0.3)


def labels(root: Path, name: str, shape: tuple[int, int]) -> np.ndarray:
    """The GT water mask of ``name``, or all false where the folder has no ``mask/``."""
    if not (root / "mask").is_dir():
        return np.zeros(shape, bool)
    gt = np.array(Image.open(root / "mask" / f"{name}.png")) > 0
    return gt[..., 0] if gt.ndim == 3 else gt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--weights", default=None)
    args = parser.parse_args()
    predictor = Predictor.from_weights(args.weights or default_weights_path(), mask_fill="off")
    for data in args.data:
        root = Path(data)
        cams = json.loads((root / "cameras.json").read_text())
        names = sorted(p.stem for p in (root / "rgb").iterdir())
        tot = dict.fromkeys(("gt", "tp", "n", "seeds", "seeds_water"), 0)
        grown = {low: [0, 0, 0, 0] for low in LOWS}  # low -> [tp, n, added, added water]
        rows = []
        for name in names:
            image = io.read_image(next((root / "rgb").glob(name + ".*")))
            K = np.asarray(cams[name]["K"], np.float64)
            pred = predictor.predict(image, K=K)
            mask, prob, normal = pred.mask.astype(bool), pred.water_prob, pred.normal
            gt = labels(root, name, mask.shape)
            tot["gt"] += int(gt.sum())
            tot["tp"] += int((gt & mask).sum())
            tot["n"] += int(mask.sum())
            row = [name, int((gt & ~mask).sum())]
            for low in LOWS:
                estimate = estimate_plane_normal(
                    image, mask, K, candidates=fill_candidates(mask, prob, low)
                )
                if low == GROW_LOW:
                    region = fill_candidates(mask, prob, low) & below_horizon(K, normal, mask.shape)
                    s = reflection_seeds(estimate, K, normal, region)
                    tot["seeds"] += len(s)
                    tot["seeds_water"] += int(gt[s[:, 1], s[:, 0]].sum())
                    row.append(len(s))
                g = fill_missed_water(estimate, mask, prob, K, normal, low=low)[0]
                new = g & ~mask
                grown[low] = [
                    grown[low][0] + int((gt & g).sum()),
                    grown[low][1] + int(g.sum()),
                    grown[low][2] + int(new.sum()),
                    grown[low][3] + int((new & gt).sum()),
                ]
                row.append(int((new & gt).sum()) - int((new & ~gt).sum()))
            rows.append(row)
        print(f"{root} ({len(names)} photos), weights {args.weights or 'shipped'}")
        print(f"  seeds (low {GROW_LOW}) {tot['seeds']}, of them water {tot['seeds_water']} "
              f"({tot['seeds_water'] / max(tot['seeds'], 1):.1%})")  # fmt: skip
        recall = tot["tp"] / max(tot["gt"], 1)
        print(f"  mask as predicted: P {tot['tp'] / max(tot['n'], 1):.4f} R {recall:.4f}")
        for low, (tp, n, added, water) in grown.items():
            print(f"  grown, low {low:<4}: P {tp / n:.4f} R {tp / max(tot['gt'], 1):.4f}, "
                  f"{added} px added ({added / tot['n']:.2%} of the water), "
                  f"{water / max(added, 1):.1%} of them water")  # fmt: skip
        print("  photos with most missed water, then most seeds (missed px, net gain px at "
              f"low {LOWS[:3]}, seeds at {GROW_LOW}, net gain px at {LOWS[3:]}):")  # fmt: skip
        for row in sorted(rows, key=lambda r: (-r[1], -r[5]))[:8]:
            print("   ", *row)


if __name__ == "__main__":
    main()
