"""The reflection's plane normal refitted by geometric least squares, with or without a prior

RANSAC finds the reflection's epipole ``e ~ K·n``; the normal was then refitted to all inliers
by the algebraic least squares of the lines ``p × q``. ``reflectdepth.plane_refine`` minimises
the pixel distances of the reflections from their epipolar lines instead (the gold standard),
and can fuse the pose net's normal as a Gaussian prior (maximum a posteriori). Variants:

* ``V0`` RANSAC + the algebraic refit (before);
* ``V1`` + the geometric refit (no prior);
* ``V2`` + the pose net's normal as a 3° prior, the keypoint noise from the residuals;
* ``V3`` the same with the noise fixed at 0.5 px.

Two measurements on our synthetic scenes (their labels are ours to use), shipped model, the
photos whose reflection normal passes the plausibility checks:

    # the normal's error against the GT plane, per set and input (5 inputs), and (c)
    python research/plane_refinement.py planes --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b
    # evaluate (--split all) with the algebraic and the geometric refit
    python research/plane_refinement.py evaluate --data /tmp/sel_v1 /tmp/sel_v2 /tmp/pl_v2b

(``reflectdepth synth /tmp/sel_v1 --num 60 --size 512x256 --seed 7`` [``--generator 2`` for
``/tmp/sel_v2``]; ``/tmp/pl_v2b``: ``--num 100 --seed 21 --generator 2``.) Findings §19.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from _rows import abs_rels  # noqa: E402  (research/ is the script's own folder)

INPUTS = ["none", "gamma 1.6", "blur", "noise", "jpeg 30"]


def variants(K, p, q, start, pose):
    """The four normals (module docstring) from RANSAC's algebraic fit ``start``."""
    from reflectdepth.plane_refine import refine_normal

    return {
        "V0": start,
        "V1": refine_normal(start, p, q, K),
        "V2": refine_normal(start, p, q, K, prior=pose, prior_deg=3.0),
        "V3": refine_normal(start, p, q, K, prior=pose, prior_deg=3.0, noise_px=0.5),
    }


def gated_map(K, p, q, pose, gate_px: float):
    """Findings §19 (c), for a photo that falls back: the matches within ``gate_px`` of the
    pose net's own epipolar lines, fused with its normal by the MAP of (b) (3°, 0.5 px);
    ``None`` without such a match."""
    from reflectdepth.plane_refine import geometric_residuals, map_normal

    keep = np.abs(geometric_residuals(pose, p, q, K)) < gate_px
    if not keep.any():
        return None
    return map_normal(pose, p[keep], q[keep], K, pose, prior_deg=3.0, noise_px=0.5)


def planes(args) -> None:
    from robustness import PERTURBATIONS, _uint8

    from reflectdepth.data import WaterSceneDataset
    from reflectdepth.predictor import Predictor
    from reflectdepth.reflection_plane import (
        check_plane_normal,
        normal_angle_deg,
        normal_from_correspondences,
        reflection_correspondences,
    )

    predictor = Predictor.from_weights(None, runtime="torch", plane="network", level="network",
                                       fuse="none")  # fmt: skip
    names = ["V0", "V1", "V2", "V3"]
    every: dict[str, list[float]] = {n: [] for n in names}
    fallback: dict[float, list[tuple[float, float]]] = {2.0: [], 4.0: []}
    print("| set | input | photos | " + " | ".join(f"{n} mean / p90 (deg)" for n in names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    for data in args.data:
        ds = WaterSceneDataset(data, split=None)
        for name in INPUTS:
            errors: dict[str, list[float]] = {n: [] for n in names}
            for i in range(len(ds)):
                s = ds[i]
                rgb = _uint8(PERTURBATIONS[name](s["image"]))
                pred = predictor.predict(rgb, K=s["K"].numpy())
                K, pose = np.asarray(pred.K, np.float64), np.asarray(pred.normal, np.float64)
                gt = s["plane_normal"].numpy().astype(np.float64)
                p, q = reflection_correspondences(rgb, pred.mask)
                passed = False
                if len(p) >= 4:
                    start, inliers = normal_from_correspondences(p, q, K, refit="algebraic")
                    passed = (
                        inliers.sum() >= 4 and check_plane_normal(start, pred.mask, K, pose).passed
                    )
                if not passed:  # the pose net's normal is used: not refined; (c) instead
                    for gate in (2.0, 4.0):
                        found = gated_map(K, p, q, pose, gate) if len(p) else None
                        if found is not None:
                            fallback[gate].append(
                                (normal_angle_deg(pose, gt), normal_angle_deg(found, gt))
                            )
                    continue
                for n, normal in variants(K, p[inliers], q[inliers], start, pose).items():
                    errors[n].append(normal_angle_deg(normal, gt))
            for n in names:
                every[n] += errors[n]
            cells = " | ".join(f"{np.mean(e):.3f} / {np.percentile(e, 90):.2f}"
                               for e in errors.values())  # fmt: skip
            print(f"| {Path(data).name} | {name} | {len(errors['V0'])} | {cells} |", flush=True)
    cells = " | ".join(f"**{np.mean(e):.3f}** / {np.percentile(e, 90):.2f} (median "
                       f"{np.median(e):.3f})" for e in every.values())  # fmt: skip
    print(f"| all | | {len(every['V0'])} | {cells} |")
    print("\n| (c) fallback photos: gate | photos with a match | pose net mean ° "
          "| gated MAP mean ° | MAP worse |\n|---|---|---|---|---|")  # fmt: skip
    for gate, pairs in fallback.items():
        a = np.array(pairs).reshape(-1, 2)
        print(f"| {gate:g} px | {len(a)} | {a[:, 0].mean():.3f} | {a[:, 1].mean():.3f} | "
              f"{int((a[:, 1] > a[:, 0]).sum())} |")  # fmt: skip


def evaluate_ab(args) -> None:
    """``evaluate --split all`` of the shipped model with V0 and with V3 (the default)."""
    from reflectdepth import reflection_plane
    from reflectdepth.evaluation import evaluate
    from reflectdepth.predictor import Predictor

    plain, prior = reflection_plane.normal_from_correspondences, reflection_plane.PRIOR_DEG
    print("| set | variant | entire | non-refl. | water | plane error (deg) |")
    print("|---|---|---|---|---|---|")
    for data in args.data:
        for refit, prior_deg in (("algebraic", None), ("geometric", prior)):
            reflection_plane.normal_from_correspondences = functools.partial(plain, refit=refit)
            reflection_plane.PRIOR_DEG = prior_deg
            res = evaluate(Predictor.from_weights(None), data, None, progress=False,
                           per_image=True)  # fmt: skip
            rows = [r for r in res.pop("per_image") if r["row"] == "predicted"]
            plane = [r["plane_normal_error_deg"] for r in rows
                     if r.get("plane_normal_error_deg") is not None]  # fmt: skip
            variant = "V0" if prior_deg is None else "V3"
            print(f"| {Path(data).name} | {variant} | {abs_rels(res)} | "
                  f"{np.mean(plane):.3f} |", flush=True)  # fmt: skip
    reflection_plane.normal_from_correspondences, reflection_plane.PRIOR_DEG = plain, prior


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=["planes", "evaluate"])
    ap.add_argument("--data", nargs="+", required=True, help="labelled sets (our layout)")
    args = ap.parse_args()
    planes(args) if args.mode == "planes" else evaluate_ab(args)


if __name__ == "__main__":
    main()
