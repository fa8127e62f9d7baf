"""Guided reflection matching for the photos whose reflection plane falls back (tried, not adopted)

Where too few SIFT matches agree (or the estimate fails the plausibility check), the
Predictor uses the pose network's normal (``reflection_plane.choose_normal``). On the
foreign ``dev/`` photos this is 9 of 40 with the adapted model. Guided matching (Hartley &
Zisserman §11.9) searches the matches again near the pose net's epipolar lines: a dry
keypoint ``p``'s reflection lies on the line through ``p`` and the epipole ``K·n``, so only
the water keypoints below ``p`` within ``max(2 px, |q − p|·sin(angle))`` of the prior's line
compete. The two nearest *candidates* take the ratio test (0.8; one candidate passes), a
match must be its water keypoint's nearest candidate too (cross-check), and then the same
RANSAC, 4-inlier minimum and ``check_plane_normal`` run as for the unguided estimate.

Two measurements on our synthetic scenes (their labels are ours to use), shipped model:

    # plane error of the fallback photos, pose net vs guided, under 5 inputs
    python research/guided_matching.py planes --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b \
        --angles 4 6 8
    # evaluate (--split all) with and without the guided fallback
    python research/guided_matching.py evaluate --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b

(``reflectdepth synth /tmp/sel_v1 --num 60 --size 512x256 --seed 7`` [``--generator 2`` for
``/tmp/sel_v2``]; ``/tmp/pl_v2b``: ``--num 100 --seed 21 --generator 2``.) Findings §18.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from _rows import abs_rels  # noqa: E402  (research/ is the script's own folder)

INPUTS = ["none", "gamma 1.6", "blur", "noise", "jpeg 30"]


def guided_matches(keys, K, prior, angle_deg: float, ratio: float = 0.8):
    """``p, q`` (N, 2): matches among ``keys`` (``reflection_plane.reflection_keypoints``,
    those of the unguided matching) near the epipolar lines of the ``prior`` normal (3,)."""
    a, da, b, db = keys.dry, keys.dry_descriptors, keys.water, keys.water_descriptors
    e = K @ prior
    toward = e[None, :2] - a * e[2]
    toward /= np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
    step = b[None] - a[:, None]  # (Na, Nb, 2)
    offset = np.abs(toward[:, None, 0] * step[..., 1] - toward[:, None, 1] * step[..., 0])
    reach = np.maximum(2.0, np.linalg.norm(step, axis=2) * np.sin(np.radians(angle_deg)))
    d2 = (da * da).sum(1)[:, None] + (db * db).sum(1)[None] - 2 * da @ db.T
    dist = np.where((step[..., 1] > 0) & (offset < reach), np.sqrt(np.maximum(d2, 0)), np.inf)
    two = np.argsort(dist, axis=1)[:, :2]
    best = np.take_along_axis(dist, two, 1)
    keep = np.isfinite(best[:, 0]) & (best[:, 0] < ratio * best[:, 1])
    keep &= np.argmin(dist, axis=0)[two[:, 0]] == np.arange(len(a))
    return a[keep], b[two[keep, 0]]


def guided_normal(keys, mask, K, prior, angle_deg: float):
    """The guided estimate (3,) from ``keys`` (``None`` = too few keypoints) that passes
    ``check_plane_normal`` against ``prior``, or ``None``."""
    from reflectdepth.reflection_plane import check_plane_normal, normal_from_correspondences

    if keys is None:
        return None
    p, q = guided_matches(keys, K, prior, angle_deg)
    if len(p) < 4:
        return None
    normal, inliers = normal_from_correspondences(p, q, K)
    if inliers.sum() < 4 or not check_plane_normal(normal, mask, K, prior).passed:
        return None
    return normal


def planes(args) -> None:
    """Mean GT-plane error of the fallback photos that take the guided estimate, per angle."""
    from robustness import PERTURBATIONS, _uint8

    from reflectdepth.data import WaterSceneDataset
    from reflectdepth.predictor import Predictor
    from reflectdepth.reflection_plane import (
        check_plane_normal,
        estimate_plane_normal,
        normal_angle_deg,
        reflection_keypoints,
    )

    predictor = Predictor.from_weights(None, runtime="torch", plane="network")
    errors = {a: ([], []) for a in args.angles}  # angle -> (pose net, guided) errors
    fallbacks = 0
    for data in args.data:
        ds = WaterSceneDataset(data, split=None)
        for name in INPUTS:
            for i in range(len(ds)):
                s = ds[i]
                rgb = _uint8(PERTURBATIONS[name](s["image"]))
                pred = predictor.predict(rgb, K=s["K"].numpy())
                K, net, gt = np.asarray(pred.K), np.asarray(pred.normal), s["plane_normal"].numpy()
                est = estimate_plane_normal(rgb, pred.mask, K).normal
                if est is not None and check_plane_normal(est, pred.mask, K, net).passed:
                    continue  # the reflection's own estimate is used: not a fallback
                fallbacks += 1
                keys = reflection_keypoints(rgb, pred.mask)  # once for every angle
                for a in args.angles:
                    found = guided_normal(keys, pred.mask, K, net, a)
                    if found is not None:
                        errors[a][0].append(normal_angle_deg(net, gt))
                        errors[a][1].append(normal_angle_deg(found, gt))
            print(f"{data} {name}: {fallbacks} fallbacks so far", flush=True)
    print("| angle | fallback photos | take the guided estimate | pose net's error | guided error "
          "| guided worse |\n|---|---|---|---|---|---|")  # fmt: skip
    for a, (net, guided) in errors.items():
        net, guided = np.array(net), np.array(guided)
        print(f"| {a:g} deg | {fallbacks} | {len(net)} | {net.mean():.3f} (median "
              f"{np.median(net):.2f}) | {guided.mean():.3f} (median {np.median(guided):.2f}) | "
              f"{int((guided > net).sum())} |")  # fmt: skip


def evaluate_ab(args) -> None:
    """``evaluate`` of the shipped model with and without the guided fallback."""
    from robustness import PERTURBATIONS, PerturbedPredictor

    from reflectdepth import predict_steps
    from reflectdepth.evaluation import evaluate
    from reflectdepth.predictor import Predictor
    from reflectdepth.reflection_plane import reflection_keypoints

    plain = predict_steps.reflection_normal
    taken = []

    def with_guided(x, mask, K, normal, i):
        source, checks, rejected = plain(x, mask, K, normal, i)
        if source == "network":
            net, water = normal[i].double().cpu().numpy(), mask.cpu().numpy()
            keys = reflection_keypoints(predict_steps.image_to_uint8(x), water)
            found = guided_normal(keys, water, K.double().cpu().numpy(), net, args.angle)
            if found is not None:
                normal[i] = torch.from_numpy(found).to(normal)
                taken.append(i)
                return "reflection", [], rejected
        return source, checks, rejected

    print("| set | input | fallback | photos guided | entire | non-refl. | water |")
    print("|---|---|---|---|---|---|---|")
    for data in args.data:
        for name in args.inputs:
            for variant, step in (("pose net", plain), ("guided", with_guided)):
                predict_steps.reflection_normal = step
                taken.clear()
                predictor = PerturbedPredictor(Predictor.from_weights(None), PERTURBATIONS[name])
                res = evaluate(predictor, data, None, progress=False)
                print(f"| {data} | {name} | {variant} | {len(taken)} | "
                      f"{abs_rels(res)} |", flush=True)  # fmt: skip
    predict_steps.reflection_normal = plain


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=["planes", "evaluate"])
    ap.add_argument("--data", nargs="+", required=True, help="labelled sets (our layout)")
    ap.add_argument("--angles", type=float, nargs="+", default=[4.0], help="planes mode")
    ap.add_argument("--angle", type=float, default=4.0, help="evaluate mode")
    ap.add_argument("--inputs", nargs="+", default=["none", "jpeg 30", "noise"])
    args = ap.parse_args()
    planes(args) if args.mode == "planes" else evaluate_ab(args)


if __name__ == "__main__":
    main()
