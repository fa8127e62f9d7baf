"""How right is the reflection's teacher of the water mask (session 12, issue 15)?

On scenes with ground truth (ours, never the foreign ``dev/``): the initial model's mask, the
teacher's hits (candidates that showed a dry pixel's reflection) and its label, each against
the GT mask. Pooled over the scenes' pixels; the weighted rows count only pixels of weight > 0.

The teacher (tried for ``reflectdepth adapt``'s segmentation, not adopted: its hits were
right on only 54-61 % of their pixels on our scenes, docs/self_supervision_findings.md §14):

The labels of :func:`reflection_teacher` (the initial model's own mask, corrected by the
reflection):

1. the *candidate* pixels the segmentation calls land but that could be water: below the
   horizon of the plane (a ray that meets the water) and below the top of the predicted
   water in their column (:func:`candidate_land`) — a facade above the quay is never one,
   a dark reflection of it below the quay edge is;
2. the mirror stereo of :mod:`reflectdepth.mirror_stereo` between the dry pixels and the
   mirror image of the water and the candidates (:func:`reflection_hits`): a candidate that
   shows a dry pixel's reflection — left-right checked, unique, its scene point above the
   water — is water (a *hit*);
3. the label is the initial mask plus the hits; the weight leaves out what the teacher is
   unsure of: pixels whose initial probability is near 0.5, and the candidates near hits
   that did not match themselves (the rest of a reflection the matcher could not follow).

Everything is in the photo's pixels; no labels and no network.

    .venv/bin/python research/reflection_teacher.py --data /tmp/sel_v2 [--weights W] [--limit 60] \
        [--min-height H] [--tolerance T]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from reflectdepth import io, mirror_stereo, reflection_mask
from reflectdepth.predictor import Predictor, default_weights_path
from reflectdepth.reflection_mask import below_horizon


@dataclasses.dataclass
class Teacher:
    """Result of :func:`reflection_teacher` (all ``(H, W)``).

    Attributes:
        label: ``uint8`` 1 = water (the initial mask plus the hits), 0 = land.
        weight: ``float32`` in [0, 1], 0 where the teacher says nothing.
        hits: ``bool`` candidates that showed a reflection (added to the mask).
        candidates: ``bool`` the pixels called land that the teacher examined.
    """

    label: np.ndarray
    weight: np.ndarray
    hits: np.ndarray
    candidates: np.ndarray


def candidate_land(mask: np.ndarray, K: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``bool (H, W)``: land pixels of ``mask`` below the horizon and below the water's top in
    their column (module docstring, step 1; :mod:`reflectdepth.reflection_mask`'s)."""
    return reflection_mask.candidate_land(mask) & below_horizon(K, normal, np.shape(mask))


def reflection_teacher(
    image: np.ndarray,
    prob: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    *,
    threshold: float = 0.5,
    unsure: float = 0.35,
    grow_px: int = 1,
    ignore_px: int = 8,
    uniqueness: int = 20,
    min_height: float = 0.05,
    expected_depth: np.ndarray | None = None,
    tolerance: float = 1.3,
) -> Teacher:
    """The corrected water label of one photo and where to trust it (module docstring).

    Args:
        image: ``uint8 (H, W, 3)`` RGB.
        prob: ``float (H, W)`` the initial water probability.
        K: ``(3, 3)`` intrinsics (pixels); ``normal`` ``(3,)`` the plane normal, camera → water.
        threshold: the probability at and above which the initial mask is water.
        unsure: pixels with ``|prob − 0.5| < unsure`` get weight 0 (unless hit).
        grow_px: hits are dilated by this many pixels (the matcher's window is 5 px).
        ignore_px: candidates within this distance of a hit get weight 0 (unless hit).
        uniqueness: the matcher's uniqueness ratio (:func:`~reflectdepth.mirror_stereo.
            mirror_stereo_depth`).
    """
    prob = np.asarray(prob, np.float32)
    water = prob >= threshold
    candidates = candidate_land(water, K, normal)
    hits = np.zeros_like(water)
    if water.any() and (~water).any() and candidates.any():
        found = reflection_hits(
            image, ~water, water | candidates, K, normal, uniqueness=uniqueness,
            min_height=min_height, expected_depth=expected_depth, tolerance=tolerance,
        )  # fmt: skip
        hits = found & candidates
    if grow_px > 0 and hits.any():
        kernel = np.ones((2 * grow_px + 1,) * 2, np.uint8)
        hits = (cv2.dilate(hits.astype(np.uint8), kernel) > 0) & candidates
    weight = (np.abs(prob - 0.5) >= unsure).astype(np.float32)
    if hits.any():
        kernel = np.ones((2 * ignore_px + 1,) * 2, np.uint8)
        near = (cv2.dilate(hits.astype(np.uint8), kernel) > 0) & candidates
        weight[near] = 0.0
    weight[hits] = 1.0
    label = (water | hits).astype(np.uint8)
    return Teacher(label, weight, hits, candidates)


def reflection_hits(
    image: np.ndarray,
    dry: np.ndarray,
    candidate: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    *,
    block_size: int = 5,
    max_depth: float = 50.0,
    uniqueness: int = 20,
    min_height: float = 0.05,
    expected_depth: np.ndarray | None = None,
    tolerance: float = 1.3,
    mode: str | None = None,
) -> np.ndarray:
    """Where the photo shows the reflection of one of its ``dry`` pixels: ``bool (H, W)``.

    The matcher of :func:`mirror_stereo_depth` between the ``dry`` pixels and the mirror
    image of the ``candidate`` pixels (e.g. the predicted water and every pixel below the
    horizon the segmentation calls land). Each trusted match (left-right checked, unique,
    nearer than ``max_depth`` plane distances) marks the photo pixel that shows the
    reflection; a match whose scene point lies less than ``min_height`` plane distances
    above the water is left out (a point on the plane is its own reflection: any pixel
    "matches" itself there). Inputs as :func:`mirror_stereo_depth`'s (``dry`` and
    ``candidate`` bool (H, W)). With ``expected_depth`` (``(H, W)`` z-depth of the photo in
    plane distances, 0 = unknown), a match counts only where its depth lies within a factor
    ``tolerance`` of the expected depth of its dry pixel.
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    dry = np.asarray(dry, bool)
    candidate = np.asarray(candidate, bool)
    height, width = gray.shape
    hits = np.zeros((height, width), bool)
    if not dry.any() or not candidate.any():
        return hits
    K = np.asarray(K, np.float64)
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    found = mirror_stereo._match(
        gray, dry, candidate, K, n,
        block_size=block_size, max_depth=max_depth, uniqueness=uniqueness, mode=mode,
    )  # fmt: skip
    rr, cc = np.nonzero(found.good)
    if rr.size == 0:
        return hits
    disp = found.disp[rr, cc].astype(np.float64)
    # the scene point in the rectified frame (y' = n): rectified ray times z_r = 2·fy / disp
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z_r = 2.0 * fy / disp
    height_above = 1.0 - (rr - cy) / fy * z_r  # d − n·X for d = 1
    keep = height_above >= min_height
    if expected_depth is not None:
        rays = np.stack([(cc - cx) / fx, (rr - cy) / fy, np.ones_like(z_r)], -1) * z_r[:, None]
        X = rays @ found.r_rect  # rectified frame -> camera frame (row vectors)
        with np.errstate(divide="ignore", invalid="ignore"):
            uq = np.rint(fx * X[:, 0] / X[:, 2] + cx).astype(np.int64)
            vq = np.rint(fy * X[:, 1] / X[:, 2] + cy).astype(np.int64)
        inside = (X[:, 2] > 0) & (uq >= 0) & (uq < width) & (vq >= 0) & (vq < height)
        expected = np.zeros_like(z_r)
        expected[inside] = np.asarray(expected_depth, np.float64)[vq[inside], uq[inside]]
        ratio = np.where(expected > 0, X[:, 2] / np.maximum(expected, 1e-9), 0.0)
        keep &= (ratio > 1.0 / tolerance) & (ratio < tolerance)
    rr, cc, disp = rr[keep], cc[keep], disp[keep]
    # the rectified virtual pixel of the match, and the photo pixel it was sampled from
    vrow = np.rint(rr - disp).astype(np.int64)
    inside = (vrow >= 0) & (vrow < height)
    src = found.virt_map[vrow[inside], cc[inside]]
    u = np.rint(src[:, 0]).astype(np.int64)
    v = np.rint(src[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    hits[v[ok], u[ok]] = True
    return hits & candidate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--weights", default=None)
    parser.add_argument("--limit", type=int, default=60)
    parser.add_argument("--min-height", type=float, default=0.05)
    parser.add_argument("--tolerance", type=float, default=0)
    args = parser.parse_args()
    root = Path(args.data)
    cams = json.loads((root / "cameras.json").read_text())
    predictor = Predictor.from_weights(args.weights or default_weights_path(), plane="reflection")
    tot = dict(
        gt=0,
        init_tp=0,
        init=0,
        hits=0,
        hits_tp=0,
        label_tp=0,
        label=0,
        w=0,
        w_gt=0,
        w_tp=0,
        w_lab=0,
        missed=0,
    )
    names = sorted(p.stem for p in (root / "rgb").iterdir())[: args.limit]
    for name in names:
        rgb = next((root / "rgb").glob(name + ".*"))
        image = io.read_image(rgb)
        gt = np.array(Image.open(root / "mask" / f"{name}.png")) > 0
        gt = gt[..., 0] if gt.ndim == 3 else gt
        K = np.asarray(cams[name]["K"], np.float64)
        pred = predictor.predict(image, K=K)
        expected = None
        if args.tolerance > 0:  # the network depth at the photo's own stereo level
            expected = pred.network_depth / pred.distance
        t = reflection_teacher(
            image,
            pred.water_prob,
            K,
            pred.normal,
            min_height=args.min_height,
            expected_depth=expected,
            tolerance=args.tolerance or 1.3,
        )
        init = pred.mask.astype(bool)
        lab = t.label.astype(bool)
        w = t.weight > 0
        tot["gt"] += gt.sum()
        tot["init"] += init.sum()
        tot["init_tp"] += (init & gt).sum()
        tot["hits"] += t.hits.sum()
        tot["hits_tp"] += (t.hits & gt).sum()
        tot["label"] += lab.sum()
        tot["label_tp"] += (lab & gt).sum()
        tot["missed"] += (gt & ~init).sum()
        tot["w"] += w.sum()
        tot["w_gt"] += (w & gt).sum()
        tot["w_tp"] += (w & gt & lab).sum()
        tot["w_lab"] += (w & lab).sum()
    f = {k: float(v) for k, v in tot.items()}
    print(f"{len(names)} scenes of {root}, weights {args.weights or 'shipped'}")
    print(f"initial mask   P {f['init_tp'] / f['init']:.4f}  R {f['init_tp'] / f['gt']:.4f}")
    print(f"teacher label  P {f['label_tp'] / f['label']:.4f}  R {f['label_tp'] / f['gt']:.4f}")
    print(
        f"hits: {int(f['hits'])} px, precision {f['hits_tp'] / max(f['hits'], 1):.4f}, "
        f"{f['hits_tp'] / max(f['missed'], 1):.2%} of the initially missed water"
    )
    print(
        f"weighted label P {f['w_tp'] / f['w_lab']:.4f}  R {f['w_tp'] / f['w_gt']:.4f}  "
        f"(weight>0 on {f['w'] / (len(names) * image.shape[0] * image.shape[1]):.1%} of pixels)"
    )


if __name__ == "__main__":
    main()
