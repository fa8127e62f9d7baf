"""Fewer or coarser SIFT keypoints for the reflection's plane: what they cost in accuracy, what
they save in time (issue 16; findings §25).

The reflection's plane (:func:`reflectdepth.reflection_plane.estimate_plane_normal`) detects
SIFT keypoints twice per photo, on the dry part and on the water seen upside down, and is the
largest single stage of a default ``predict`` on two cores after the networks. Variants of
:func:`~reflectdepth.reflection_plane.reflection_keypoints` (everything else is the shipped
model's defaults on the torch-free predictor):

* ``S0``: today's (every keypoint at or above the contrast threshold, at full resolution);
* ``N<k>``: the ``k`` strongest keypoints of each view (OpenCV's ``nfeatures``: the pyramid
  and the detection are the same, the descriptors and the matching are fewer);
* ``H``: both views detected at half the photo's resolution (``INTER_AREA``), the keypoints
  mapped back to full-resolution pixels (``u = 2·u' + 0.5``); RANSAC, the refit and the
  checks as before, at full resolution.

Rule, written before the runs (after a look at 4 photos of ``/tmp/sel_v2``, where ``H`` and
``N500`` each lost the reflection's plane of 2 of them): over ``--data`` (``/tmp/sel_v2
/tmp/pl_v2b``, ``--split all``, the clean photos), a variant is acceptable if its mean
water AbsRel is not higher than ``S0``'s by more than 0.001, its mean entire and
non-reflective AbsRel not higher by more than 0.0005, and its mean plane error (degrees,
the photos whose plane is not given) not higher by more than 0.05; of the acceptable
variants take the one with the least keypoint time (thread CPU of
``reflection_keypoints``, the same run), and adopt it if that is at least 25 % below
``S0``'s. `dev/` is measured once afterwards, whatever the outcome.

    .venv/bin/python research/sift_budget.py --data /tmp/sel_v2 /tmp/pl_v2b --variants S0 N1000 H

Prints one row per set, input and variant: ``evaluate``'s entire / non-reflective / water
AbsRel, the mean plane error, the photos whose plane is the reflection's, and the keypoints'
CPU milliseconds per photo.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from reflectdepth import lean, reflection_plane

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from _rows import abs_rels  # noqa: E402  (research/ is the script's own folder)

_KEYPOINTS = reflection_plane.reflection_keypoints
SPENT: list[float] = []
SOURCES: list[str] = []


class Counting:
    """A predictor that notes each prediction's plane source in :data:`SOURCES`."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def predict(self, *args, **kwargs):
        pred = self.inner.predict(*args, **kwargs)
        SOURCES.append(pred.plane_source)
        return pred

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _half(image, mask, *, contrast_threshold=0.01):
    """``H``: the keypoints of the half-resolution photo, in full-resolution pixels."""
    h, w = mask.shape
    small = cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    small_mask = cv2.resize(
        np.asarray(mask, np.uint8), (w // 2, h // 2), interpolation=cv2.INTER_NEAREST
    ).astype(bool)
    found = _KEYPOINTS(small, small_mask, contrast_threshold=contrast_threshold)
    if found is None:
        return None
    found.dry = 2.0 * found.dry + 0.5
    found.water = 2.0 * found.water + 0.5
    found.width = w
    return found


def _strongest(count: int):
    """``N<count>``: OpenCV's SIFT keeps the ``count`` strongest keypoints of each view."""
    create = cv2.SIFT_create

    def keypoints(image, mask, *, contrast_threshold=0.01):
        cv2.SIFT_create = lambda **kw: create(nfeatures=count, **kw)
        try:
            return _KEYPOINTS(image, mask, contrast_threshold=contrast_threshold)
        finally:
            cv2.SIFT_create = create

    return keypoints


def use(variant: str) -> None:
    """Patch :func:`reflection_plane.reflection_keypoints` for ``variant``, timed."""
    if variant == "S0":
        chosen = _KEYPOINTS
    elif variant == "H":
        chosen = _half
    elif variant.startswith("N"):
        chosen = _strongest(int(variant[1:]))
    else:
        raise SystemExit(f"unknown variant {variant!r}")

    def timed(*args, **kwargs):
        start = time.thread_time()
        try:
            return chosen(*args, **kwargs)
        finally:
            SPENT.append(time.thread_time() - start)

    reflection_plane.reflection_keypoints = timed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", default=["S0", "N1000", "N500", "H"])
    ap.add_argument("--inputs", nargs="+", default=["none"], help="robustness.py's")
    ap.add_argument("--weights")
    ap.add_argument("--split", default="all")
    ap.add_argument("--limit", type=int, help="the first N photos of each set")
    args = ap.parse_args()
    from robustness import PERTURBATIONS, PerturbedPredictor

    from reflectdepth.evaluation import evaluate

    predictor = lean.LeanPredictor.from_weights(args.weights)
    print("| set | input | variant | entire | non-refl. | water | plane error deg "
          "| reflection planes | keypoints ms |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for data in args.data:
        for name in args.inputs:
            for variant in args.variants:
                wrapped = Counting(PerturbedPredictor(predictor, PERTURBATIONS[name]))
                use(variant)
                SPENT.clear()
                SOURCES.clear()
                split = None if args.split == "all" else args.split
                res = evaluate(
                    wrapped, data, split, limit=args.limit, progress=False, per_image=True
                )
                rows = [r for r in res["per_image"] if r["row"] == "predicted"]
                errors = [r["plane_normal_error_deg"] for r in rows]
                errors = [e for e in errors if np.isfinite(e)]
                planes = SOURCES.count("reflection")
                ms = 1000 * float(np.mean(SPENT)) if SPENT else float("nan")
                print(f"| {data} | {name} | {variant} | {abs_rels(res)} | "
                      f"{np.mean(errors):.3f} | {planes} | {ms:.1f} |", flush=True)  # fmt: skip
    use("S0")


if __name__ == "__main__":
    main()
