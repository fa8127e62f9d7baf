"""Does the stereo depth reach further up the dry region if it is carried along upright
structures? An A/B of ``--fuse stereo``'s spreading (findings §21).

The reflection's stereo depth (``mirror_stereo``) covers the lower parts of what stands at
the water: facades, trunks, quay walls. A vertical line in the scene has one z-depth along
its whole height when the camera is level (and nearly so at the pitches of water photos),
and it images to a column. So the matched depth at a facade's foot is evidence for the
pixels above it, further than the isotropic spreading of ``stereo_correction`` (Gaussian of
width/64 pixels) reaches. Variants, applied where ``--fuse stereo`` applies its correction:

* ``F0``: today's ``stereo_correction``;
* ``A<a>``: the same normalised convolution with a Gaussian ``a`` times taller than wide;
* ``E<L>``: today's correction, then each dry pixel within ``L`` rows above a matched pixel
  of its column (the nearest below it) takes that match's depth with weight
  ``exp(-rows / (L/2))`` in log depth (an upright extrusion of the stereo depth).

    .venv/bin/python research/upright_fusion.py --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b \\
        --variants F0 A2 A4 E32 E64 [--weights PATH] [--split all]

Prints one row per set and variant: ``evaluate``'s entire / non-reflective / water AbsRel.
"""

from __future__ import annotations

import argparse
import functools

import numpy as np
from _rows import abs_rels  # research/ is the script's own folder

from reflectdepth import mirror_stereo

_PLAIN = mirror_stereo.stereo_correction


def anisotropic(depth: np.ndarray, stereo: np.ndarray, aspect: float) -> np.ndarray:
    """``stereo_correction`` with a Gaussian ``aspect`` times taller than wide."""
    import cv2

    depth = np.asarray(depth, np.float32)
    valid = (stereo > 0) & (depth > 0)
    if not valid.any():
        return depth.copy()
    sigma = mirror_stereo.FUSE_SIGMA_FRACTION * depth.shape[1]
    ratio = np.zeros_like(depth)
    ratio[valid] = np.log(stereo[valid]) - np.log(depth[valid])
    v = valid.astype(np.float32)
    blur = functools.partial(
        cv2.GaussianBlur, ksize=(0, 0), sigmaX=sigma, sigmaY=aspect * sigma,
        borderType=cv2.BORDER_REPLICATE,
    )  # fmt: skip
    num, den = blur(ratio * v), blur(v)
    out = depth * np.exp(den / (den + mirror_stereo.FUSE_CONFIDENCE) * num / np.maximum(den, 1e-6))
    return np.where(depth > 0, out, depth).astype(np.float32)


def extruded(depth: np.ndarray, stereo: np.ndarray, reach: int) -> np.ndarray:
    """Today's correction, then the nearest match below each pixel of its column carried
    up to ``reach`` rows with weight ``exp(-rows / (reach / 2))`` in log depth."""
    fused = _PLAIN(depth, stereo)
    h, w = depth.shape
    anchor = np.zeros(w, np.float32)
    since = np.full(w, np.inf, np.float32)
    carried = np.zeros((h, w), np.float32)
    rows = np.full((h, w), np.inf, np.float32)
    for r in range(h - 1, -1, -1):
        hit = stereo[r] > 0
        anchor = np.where(hit, stereo[r], anchor)
        since = np.where(hit, 0.0, since + 1.0)
        carried[r], rows[r] = anchor, since
    use = (stereo <= 0) & (rows <= reach) & (carried > 0) & (fused > 0)
    weight = np.where(use, np.exp(-rows / (0.5 * reach)), 0.0).astype(np.float32)
    safe_carried = np.where(use, carried, 1.0)
    log = (1.0 - weight) * np.log(np.maximum(fused, 1e-6)) + weight * np.log(safe_carried)
    return np.where(use, np.exp(log), fused).astype(np.float32)


def variant(name: str):
    if name == "F0":
        return _PLAIN
    if name.startswith("A"):
        return functools.partial(anisotropic, aspect=float(name[1:]))
    if name.startswith("E"):
        return functools.partial(extruded, reach=int(name[1:]))
    raise SystemExit(f"unknown variant {name}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", default=["F0", "A2", "A4", "E32", "E64"])
    ap.add_argument("--weights")
    ap.add_argument("--split", default="all")
    args = ap.parse_args()
    from reflectdepth.evaluation import evaluate
    from reflectdepth.lean import LeanPredictor

    predictor = LeanPredictor.from_weights(args.weights)
    print("| set | variant | entire | non-refl. | water |\n|---|---|---|---|---|")
    for data in args.data:
        for name in args.variants:
            mirror_stereo.stereo_correction = variant(name)
            res = evaluate(predictor, data, None if args.split == "all" else args.split)
            print(f"| {data} | {name} | {abs_rels(res)} |",
                  flush=True)  # fmt: skip
    mirror_stereo.stereo_correction = _PLAIN


if __name__ == "__main__":
    main()
