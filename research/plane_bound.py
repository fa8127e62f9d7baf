"""Does the water plane bound the dry depth below the horizon? An A/B of the predictor's
output with the bound applied (findings §26).

A ray below the plane's horizon meets the water at ``z_plane = d / (n·r)`` (``r = K⁻¹[u, v,
1]ᵀ``, unit z). A dry surface seen along it stands on or above the water, so the ray reaches
it before it reaches the water: ``z ≤ z_plane``, equal at a waterline (a contact) and less
everywhere else (a bank ``c`` above the water at ``z = z_plane·(h − c)/h`` for a camera ``h``
above it). The bound holds for every dry pixel below the horizon, matched by the reflection
or not, so it reaches the pixels the stereo depth does not; §15 (a) found that on our scenes
most dry pixels whose network depth exceeds it by 25 % are depth errors, not missed water.
Variants (the torch-free predictor, the shipped model and its defaults; each clamps the
prediction's dry depth, in its own unit, with :func:`reflectdepth.shoreline.plane_bound`,
where the ray is at least 5° below the horizon, the waterline's rule of §23 (e): nearer the
horizon a small error of the normal moves the plane's depth a lot):

* ``B0``: none (today's predictor);
* ``B1``: ``z ← min(z, z_plane)``;
* ``B2``: ``z ← min(z, 1.1·z_plane)`` (room for a plane 10 % too near).

Rule, written before the runs: over ``--data`` (``/tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b``,
``--split all``) × the inputs ``none``, ``jpeg 30`` and ``noise`` of
``benchmarks/robustness.py``, take the variant with the lowest mean non-reflective AbsRel;
adopt it if that is >= 0.001 below ``B0``'s, its mean entire AbsRel is not higher than
``B0``'s and its mean water AbsRel not higher by more than 0.0005. `dev/` is measured once
afterwards, whatever the outcome.

    .venv/bin/python research/plane_bound.py --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b
    .venv/bin/python research/plane_bound.py --data ../shared/foreign/dev --split test \\
        --inputs none    # the measurement

Each photo is predicted once per input; the variants post-process that prediction. Prints one
row per set, input and variant: ``evaluate``'s entire / non-reflective / water AbsRel and the
share of the dry pixels the bound moved.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import sys
from pathlib import Path

import numpy as np

from reflectdepth import lean
from reflectdepth.shoreline import plane_bound

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from _rows import abs_rels  # noqa: E402  (research/ is the script's own folder)

VARIANTS = {"B0": None, "B1": 1.0, "B2": 1.1}
"""Variant → the bound's slack (``None``: no bound)."""


class Bounded:
    """A predictor whose predictions take :data:`VARIANTS` ``[variant]``'s bound. The inner
    prediction of each photo is kept (by the photo's bytes), so the variants share it."""

    def __init__(self, inner) -> None:
        self.inner, self.variant = inner, "B0"
        self.cache: dict[str, object] = {}
        self.moved = self.dry = 0

    def describe(self):
        return self.inner.describe()

    def predict(self, image, **kwargs):
        key = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()
        if key not in self.cache:
            self.cache[key] = self.inner.predict(image, **kwargs)
        pred = self.cache[key]
        slack = VARIANTS[self.variant]
        self.dry += int((~pred.mask).sum())
        if slack is None:
            return pred
        depth, moved = plane_bound(
            pred.depth, pred.mask, pred.K, pred.normal, pred.distance, slack=slack
        )
        self.moved += moved
        return dataclasses.replace(pred, depth=depth)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--inputs", nargs="+", default=["none", "jpeg 30", "noise"])
    ap.add_argument("--weights")
    ap.add_argument("--split", default="all")
    ap.add_argument("--limit", type=int, help="the first N photos of each set")
    args = ap.parse_args()
    from robustness import PERTURBATIONS, PerturbedPredictor

    from reflectdepth.evaluation import evaluate

    predictor = lean.LeanPredictor.from_weights(args.weights)
    print("| set | input | variant | entire | non-refl. | water | dry pixels moved |")
    print("|---|---|---|---|---|---|---|")
    for data in args.data:
        for name in args.inputs:
            bounded = Bounded(PerturbedPredictor(predictor, PERTURBATIONS[name]))
            for variant in args.variants:
                bounded.variant, bounded.moved, bounded.dry = variant, 0, 0
                split = None if args.split == "all" else args.split
                res = evaluate(bounded, data, split, limit=args.limit, progress=False)
                share = 100.0 * bounded.moved / max(bounded.dry, 1)
                row = f"| {data} | {name} | {variant} | {abs_rels(res)} | {share:.2f} % |"
                print(row, flush=True)


if __name__ == "__main__":
    main()
