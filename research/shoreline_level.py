"""Does the shoreline, where the land meets the plane, give the dry depth a better level?
An A/B of the predictor's level and fusion with :mod:`reflectdepth.shoreline` (findings §23).

The water is scored at the entire image's one median scale, so it is only as right as the
dry depth's level beside the plane (§16, §20, §21). The level comes from the reflection's
stereo depth where it has 50 matches, else from the photometric sweep (10 of `dev/`'s 40
photos, whose water is the worst). The dry pixels just above the mask's upper edges touch
the water, so there the plane itself gives their depth. Variants (the torch-free predictor,
the shipped model and its defaults otherwise; every variant patches the steps of the
``shoreline="off"`` predictor, so the script reproduces its figures whatever the default):

* ``V0``: the predictor before §23 (``shoreline="off"``);
* ``V1``: a photo without a stereo level takes the shoreline's level
  (``exp median(ln z_plane − ln z_net)`` over >= 50 shoreline pixels) instead of the sweep;
* ``V2``: the shoreline pixels join the stereo depth (where it has no match) for the level
  and the fusion of the photos whose plane is the reflection's;
* ``V3``: ``V1`` and ``V2`` (adopted first: the library's ``shoreline="on"`` between
  48aa8f4 and V5's adoption);
* ``V4``: ``V3``, and a photo whose plane is the pose net's is fused with its shoreline
  pixels too;
* ``V5``: ``V3``, but a photo with stereo takes its level from its shoreline pixels alone
  (where it has 50), the fusion from both — adopted: the library's ``shoreline="on"`` since;
* ``V6``: ``V3``, but where a photo has both, its level is the geometric mean of the stereo
  depth's level and the shoreline's (each source one vote, however many pixels it has).
* ``V7``: ``V5``, the shoreline's level a weighted median of ``ln z_plane − ln z_net`` with
  the weights ``1 / z_plane²``. A normal off by ``δ`` moves the plane's log depth along a ray
  at the angle ``θ`` to the plane by ``δ·cot θ``, and ``sin θ = d / (z·|r|)`` (``r`` the ray
  with ``r_z = 1``, ``|r|`` within 1.3 for these fields of view), so the inverse variance of
  a waterline pixel's level is about ``tan² θ ∝ 1 / z²``: the near shore counts, the far shore
  (where a degree is tens of percent) hardly;
* ``V8``: ``V5``, with the waterline's rays within 5° of the plane's horizon left out
  (``min_angle_deg=5``, today 2°).

Rule, written before the runs: over ``--data`` (``/tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b``,
``--split all``) × the inputs ``none``, ``jpeg 30`` and ``noise`` of
``benchmarks/robustness.py`` (the degraded inputs make photos fall back), take the variant
with the lowest mean water AbsRel; adopt it if that is >= 0.002 below ``V0``'s, its mean
entire and non-reflective AbsRel are not higher than ``V0``'s by more than 0.0005, and on the
clean inputs alone its mean entire AbsRel is not higher either. `dev/` is measured once
afterwards, whatever the outcome.

Rule for ``V4``, written before its run (session 20, after V3's adoption): against ``V3`` over
the same 9 evaluations, adopt it if its mean water AbsRel is >= 0.001 lower, its mean entire
and non-reflective not higher by more than 0.0005, and its clean inputs' mean entire not
higher.

Rule for ``V5`` and ``V6``, written before their run (session 20): the same clauses against
``V3``; of two that pass, the lower mean water.

Rule for ``V7`` and ``V8``, written before their run (session 21): the same clauses against
``V5`` (today's default), the water by >= 0.001; of two that pass, the lower mean water.

    .venv/bin/python research/shoreline_level.py --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b
    .venv/bin/python research/shoreline_level.py --data ../shared/foreign/dev --split test \\
        --inputs none    # the measurement

Prints one row per set, input and variant: ``evaluate``'s entire / non-reflective / water
AbsRel and how many photos took the shoreline's level.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

from reflectdepth import lean, mirror_stereo
from reflectdepth.intrinsics import scale_K
from reflectdepth.shoreline import shoreline_depth, with_shoreline

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from _rows import abs_rels  # noqa: E402  (research/ is the script's own folder)

_STEREO = mirror_stereo.mirror_stereo_depth
_SWEEP = lean.LeanPredictor._photometric_factor
_FUSION = lean.LeanPredictor._fusion_depth
_LEVEL_FN = mirror_stereo.stereo_level_factor
TOOK_SHORE = [0]
LAST_SHORE: list = [None]  # the photo's shoreline map, for the V4-V8 patches
MIN_ANGLE = [2.0]  # the shoreline's min_angle_deg (V8: 5)


def _weighted_level(depth, shore, min_pixels=50):
    """``V7``: ``exp`` of the weighted median of ``ln shore − ln depth``, weights
    ``1 / shore²``; ``None`` with fewer than ``min_pixels`` pixels."""
    sel = (shore > 0) & (depth > 0)
    if int(sel.sum()) < min_pixels:
        return None
    ratio = np.log(shore[sel]) - np.log(depth[sel])
    weight = 1.0 / np.square(shore[sel].astype(np.float64))
    order = np.argsort(ratio)
    cum = np.cumsum(weight[order])
    return float(np.exp(ratio[order][np.searchsorted(cum, 0.5 * cum[-1])]))


def _shore_level(self, x_n, water, K_n, normal, distance, depth_n):
    """``V1``: the shoreline's level where it has 50 pixels, else the sweep."""
    h, w = water.shape
    h_n, w_n = depth_n.shape
    K = scale_K(np.asarray(K_n, np.float64), w / w_n, h / h_n)
    shore = LAST_SHORE[0] = shoreline_depth(water, K, normal, distance, min_angle_deg=MIN_ANGLE[0])
    depth = cv2.resize(depth_n, (w, h), interpolation=cv2.INTER_LINEAR)
    factor = mirror_stereo.stereo_level_factor(depth, shore)
    if factor is None:
        return _SWEEP(self, x_n, water, K_n, normal, distance, depth_n)
    TOOK_SHORE[0] += 1
    return factor


def _stereo_and_shore(image, water, K, normal, *args, distance=1.0, **kwargs):
    """``V2``: the stereo depth with the shoreline pixels where it has no match."""
    found = _STEREO(image, water, K, normal, *args, distance=distance, **kwargs)
    shore = LAST_SHORE[0] = shoreline_depth(
        np.asarray(water, bool), K, normal, distance, min_angle_deg=MIN_ANGLE[0]
    )
    return dataclasses.replace(found, depth=with_shoreline(found.depth, shore))


def _fuse_shore_alone(stereo, shore):
    """``V4``: the shoreline's pixels are fused where the photo has no stereo depth."""
    return stereo if stereo is not None else LAST_SHORE[0]


def _level_by(variant: str):
    """``V5`` - ``V8``: the level of a union map (stereo + shoreline) from its parts."""
    shore_level = _weighted_level if variant == "V7" else _LEVEL_FN

    def level(depth, sparse, min_pixels=50):
        union = _LEVEL_FN(depth, sparse, min_pixels)
        shore = LAST_SHORE[0]
        if shore is None:
            return union
        if sparse is shore:  # no stereo: the shoreline's level
            return shore_level(depth, shore, min_pixels)
        own = shore_level(depth, shore, min_pixels)
        stereo = _LEVEL_FN(depth, np.where(shore > 0, 0.0, sparse), min_pixels)
        if own is None:
            return union
        if variant in ("V5", "V7", "V8"):
            return own
        return union if stereo is None else float(np.sqrt(own * stereo))

    return level


def use(variant: str) -> None:
    """Patch the ``shoreline="off"`` predictor's steps for ``variant`` (V4-V6 are V3 with one
    more patch)."""
    on_v3 = variant in ("V3", "V4", "V5", "V6", "V7", "V8")
    lean.LeanPredictor._photometric_factor = _shore_level if on_v3 or variant == "V1" else _SWEEP
    stereo = _stereo_and_shore if on_v3 or variant == "V2" else _STEREO
    mirror_stereo.mirror_stereo_depth = stereo
    fusion = _fuse_shore_alone if variant == "V4" else _FUSION
    lean.LeanPredictor._fusion_depth = staticmethod(fusion)
    by_parts = variant in ("V5", "V6", "V7", "V8")
    mirror_stereo.stereo_level_factor = _level_by(variant) if by_parts else _LEVEL_FN
    MIN_ANGLE[0] = 5.0 if variant == "V8" else 2.0
    LAST_SHORE[0] = None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", default=["V0", "V1", "V2", "V3", "V4", "V5", "V6"])
    ap.add_argument("--inputs", nargs="+", default=["none", "jpeg 30", "noise"])
    ap.add_argument("--weights")
    ap.add_argument("--split", default="all")
    ap.add_argument("--limit", type=int, help="the first N photos of each set")
    args = ap.parse_args()
    from robustness import PERTURBATIONS, PerturbedPredictor

    from reflectdepth.evaluation import evaluate

    predictor = lean.LeanPredictor.from_weights(args.weights, shoreline="off")
    print("| set | input | variant | entire | non-refl. | water | shoreline level |")
    print("|---|---|---|---|---|---|---|")
    for data in args.data:
        for name in args.inputs:
            for variant in args.variants:
                wrapped = PerturbedPredictor(predictor, PERTURBATIONS[name])
                use(variant)
                TOOK_SHORE[0] = 0
                split = None if args.split == "all" else args.split
                res = evaluate(wrapped, data, split, limit=args.limit, progress=False)
                print(f"| {data} | {name} | {variant} | {abs_rels(res)} | "
                      f"{TOOK_SHORE[0]} |", flush=True)  # fmt: skip
    use("V0")


if __name__ == "__main__":
    main()
