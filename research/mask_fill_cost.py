"""What ``--mask-fill reflection`` costs a photo (findings §27, the rule's third clause).

Session 23. On every ``--every``-th photo of a folder (the torch-free predictor's masks,
probabilities and planes with the shipped model):

* **parts** — the fill's own work, each the minimum of ``--repeats`` runs: its candidates
  (:func:`~reflectdepth.reflection_mask.fill_candidates`), the SIFT keypoints with and
  without them, and the seeds and their regions
  (:func:`~reflectdepth.reflection_mask.fill_missed_water`);
* **pair** — the whole plane step with the fill against without it, in turn, each first in
  every other round, the minimum of each per photo; its spread with the order of the calls is
  the SIFT detection's, not the fill's.

    .venv/bin/python research/mask_fill_cost.py --photos ../shared/foreign/pool --every 4
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from reflectdepth import io
from reflectdepth.lean import LeanPredictor
from reflectdepth.reflection_mask import fill_candidates, fill_missed_water
from reflectdepth.reflection_plane import estimate_plane_normal, reflection_keypoints


def best(call: Callable[[], object], repeats: int) -> float:
    """The fastest of ``repeats`` calls, seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return min(times)


def measure(image, mask, prob, K, normal, repeats: int) -> dict[str, float]:
    """One photo's parts and pair (module docstring), seconds."""
    cand = fill_candidates(mask, prob)
    found = estimate_plane_normal(image, mask, K, candidates=cand)

    def alone() -> None:
        estimate_plane_normal(image, mask, K)

    def filled() -> None:
        c = fill_candidates(mask, prob)
        e = estimate_plane_normal(image, mask, K, candidates=c)
        fill_missed_water(e, mask, prob, K, normal, candidates=c)

    out = {
        "candidates": best(lambda: fill_candidates(mask, prob), repeats),
        "keys": best(lambda: reflection_keypoints(image, mask), repeats),
        "keys+": best(lambda: reflection_keypoints(image, mask, candidates=cand), repeats),
        "fill": best(
            lambda: fill_missed_water(found, mask, prob, K, normal, candidates=cand), repeats
        ),
    }
    a, b = [], []
    for i in range(repeats + 1):
        for f, times in ((alone, a), (filled, b)) if i % 2 else ((filled, b), (alone, a)):
            times.append(best(f, 1))
    out["pair"] = min(b) - min(a)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", required=True, help="a folder with rgb/ and cameras.json")
    parser.add_argument("--every", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    root = Path(args.photos)
    cams = json.loads((root / "cameras.json").read_text())
    predictor = LeanPredictor.from_weights(None, mask_fill="off")  # the segmentation's mask
    names = sorted(p.stem for p in (root / "rgb").iterdir())[:: args.every]
    rows = []
    for name in names:
        image = io.read_image(next((root / "rgb").glob(name + ".*")))
        K = np.asarray(cams[name]["K"], np.float64)
        pred = predictor.predict(image, K=K)
        rows.append(measure(image, pred.mask, pred.water_prob, K, pred.normal, args.repeats))
    ms = {k: 1000 * float(np.mean([r[k] for r in rows])) for k in rows[0]}
    pair = 1000 * float(np.median([r["pair"] for r in rows]))
    print(f"{len(names)} photos of {root}, mean of the per-photo minima (ms):")
    print(f"  candidates {ms['candidates']:.2f}; SIFT keypoints {ms['keys']:.1f}, with the "
          f"candidates {ms['keys+']:.1f}; seeds and regions {ms['fill']:.2f}")  # fmt: skip
    print(f"  the plane step with the fill minus without it: median {pair:.1f}, "
          f"mean {ms['pair']:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
