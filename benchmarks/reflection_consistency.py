"""Does the generator's reflection obey DESIGN.md §2? (issue 3's ground-truth check, in full)

For each family and seed, renders a calm-water scene and scores the real pixels against the
reflection warped with the GT depth and the GT mirror pose (``reflectdepth.data.synth.check``):
mean PASSIM (5×5 box) over the paper's valid set, over the occlusion-aware valid set
(``reflection_warp(..., occlusion=True)``, a z-buffer of the GT depth) and over the pixels
the generator knows to be visible in the reflection, plus the wrong-plane scores (distance
0.7·d and 1.4·d) and the share of non-water pixels in each set. Two camera settings: the
test's low camera (2 m, pitch −2°) and the generator's random cameras (1.5–15 m, −15°…+3°).

    python benchmarks/reflection_consistency.py --seeds 3 --size 384x192
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from reflectdepth.data.synth import FAMILIES, render_scene
from reflectdepth.data.synth.check import reflection_scores

SETTINGS = {"low camera (2 m, -2°)": {"camera_height": 2.0, "pitch_deg": -2.0}, "random": {}}
COLUMNS = (
    ("passim_valid", "PASSIM valid"),
    ("passim_aware", "PASSIM occlusion-aware"),
    ("passim_visible", "PASSIM visible (exact)"),
    ("wrong_0.7d", "valid, 0.7·d"),
    ("wrong_1.4d", "valid, 1.4·d"),
    ("found_fraction", "found"),
    ("aware_fraction", "aware"),
    ("visible_fraction", "visible"),
    ("aware_precision", "z-buffer precision"),
    ("aware_recall", "z-buffer recall"),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="scenes per family and setting")
    parser.add_argument("--size", default="384x192", help="WxH")
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    torch.set_num_threads(1)
    start = time.perf_counter()
    print("| cameras | " + " | ".join(c[1] for c in COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for label, kwargs in SETTINGS.items():
        rows = []
        for seed in range(args.seeds):
            for i, family in enumerate(FAMILIES):
                scene = render_scene(40 + i + 10 * seed, w, h, family=family, ripple=0.0, **kwargs)
                row = reflection_scores(scene)
                row["wrong_0.7d"] = reflection_scores(scene, 0.7)["passim_valid"]
                row["wrong_1.4d"] = reflection_scores(scene, 1.4)["passim_valid"]
                rows.append(row)
        means = [np.nanmean([r[k] for r in rows]) for k, _ in COLUMNS]
        print(f"| {label} | " + " | ".join(f"{m:.3f}" for m in means) + " |")
    n = args.seeds * len(FAMILIES)
    print(f"\n{n} scenes per setting at {w}x{h}, {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
