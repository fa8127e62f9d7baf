"""Does the network spread the dry depths too wide on photos we did not make, and can the
reflection tell by how much? (findings §16)

For each photo of a labeled set: the model's prediction with its defaults, the dry depth
before the stereo fusion (``network``) and the reflection's stereo depth
(:mod:`reflectdepth.mirror_stereo`). Per photo it fits, on the predicted dry pixels, the
slope of the true log depth against the network's (``b_gt``, labels) and of the stereo's
(``b_stereo``, no labels; :func:`reflectdepth.depth_range.stereo_log_slope`); then it scores
the dry region (the GT mask's, as ``evaluate``'s non-reflective row: median scaling, clip to
120 m) of the shipped output and of the network depth with its log depth scaled about its
median by a slope, before the fusion and the plane completion that the shipped output has:

* ``photo x F``: the photo's own ``b_stereo``, moved a fraction ``F`` of the way from 1;
* ``folder``: one slope for every photo, ``--slope`` (e.g. measured on an unlabeled folder
  with ``--measure``) or else the median ``b_stereo`` of this set's photos;
* ``oracle``: the photo's ``b_gt`` (labels: the bound of a per-photo slope).

``--measure FOLDER`` prints instead the folder slope of an unlabeled photo folder (the
median of its photos' ``b_stereo``), the number ``reflectdepth adapt`` measures.

    .venv/bin/python research/depth_range.py --data /tmp/sel_v2
    .venv/bin/python research/depth_range.py --measure ../shared/foreign/pool
    .venv/bin/python research/depth_range.py --data ../shared/foreign/dev --split test --slope 0.673
"""

from __future__ import annotations

import argparse

import numpy as np

from reflectdepth import predict_steps
from reflectdepth.depth_range import folder_slope, stereo_log_slope, with_log_slope
from reflectdepth.mirror_stereo import stereo_correction
from reflectdepth.predictor import Predictor

FRACTIONS = (1.0, 0.5, 0.25)


class Captured:
    """Wraps ``predict_steps.fuse_stereo`` to keep the depth before the fusion and the
    stereo depth of the last photo predicted (batch of one)."""

    def __init__(self) -> None:
        self.depth = self.stereo = None
        self._fuse = predict_steps.fuse_stereo
        predict_steps.fuse_stereo = self

    def __call__(self, depth, stereo):
        self.depth, self.stereo = depth[0, 0].float().cpu().numpy().copy(), stereo[0]
        return self._fuse(depth, stereo)

    def predict(self, predictor, image, K):
        self.depth = self.stereo = None
        return predictor.predict(image, K=K)


def dry_abs_rel(pred: np.ndarray, gt: np.ndarray, dry: np.ndarray) -> float:
    """evaluate's per-image AbsRel of ``pred`` (H, W) on the ``dry`` pixels
    (:func:`reflectdepth.metrics.depth_metrics_per_image`: median scaling, clip, 120 m)."""
    import torch

    from reflectdepth.metrics import depth_metrics_per_image

    pred_t, gt_t, dry_t = (torch.from_numpy(np.asarray(a))[None] for a in (pred, gt, dry))
    return float(depth_metrics_per_image(pred_t, gt_t, dry_t)["abs_rel"][0])


def measure(folder: str, weights: str | None) -> None:
    from reflectdepth import io
    from reflectdepth.training.adapt_data import find_photos

    predictor, cap = Predictor.from_weights(weights), Captured()
    slopes = []
    for photo in find_photos(folder):
        out = cap.predict(predictor, io.read_image(photo.path), photo.K)
        if cap.stereo is not None:
            slopes.append(stereo_log_slope(cap.depth, cap.stereo, ~out.mask)[0])
    found = [s for s in slopes if s is not None]
    quartiles = np.percentile(found, [25, 75]).round(3)
    print(f"{folder}: {len(found)} photos with a stereo slope; folder slope "
          f"{folder_slope(found)}; quartiles {quartiles}")  # fmt: skip


def cross_validate(folder: str, weights: str | None, fractions=(0.0, 0.25, 0.5, 1.0)) -> None:
    """Label-free: on each photo of an unlabeled folder, fit the slope on the stereo depth of
    one half of the photo (left or right), give the network depth the level of that half,
    and score it against the stereo depth of the other half (AbsRel, no median scaling: the
    level is part of the test). Slopes: none (1), the folder's (every photo's own, the
    median), and the photo's own moved a fraction of the way from the folder's."""
    from reflectdepth import io
    from reflectdepth.mirror_stereo import stereo_level_factor
    from reflectdepth.training.adapt_data import find_photos

    predictor, cap = Predictor.from_weights(weights), Captured()
    photos = []
    for photo in find_photos(folder):
        out = cap.predict(predictor, io.read_image(photo.path), photo.K)
        if cap.stereo is not None:
            photos.append((cap.depth, cap.stereo, ~out.mask))
    halves = []
    for depth, stereo, dry in photos:
        w = depth.shape[1]
        left = np.zeros_like(dry)
        left[:, : w // 2] = True
        for fit in (left, ~left):
            b = stereo_log_slope(depth, np.where(fit, stereo, 0.0), dry)[0]
            test = (stereo > 0) & dry & ~fit
            if b is not None and test.sum() >= 50:
                halves.append((depth, stereo, dry, fit, test, b))
    folder_b = folder_slope(h[-1] for h in halves)
    rows: dict[str, list[float]] = {}
    for depth, stereo, dry, fit, test, b in halves:
        slopes = {"none (1)": 1.0, f"folder ({folder_b:.3f})": folder_b}
        for f in fractions[1:]:
            slopes[f"photo x {f}"] = folder_b + f * (b - folder_b)
        for name, slope in slopes.items():
            d = with_log_slope(depth, slope, dry)
            level = stereo_level_factor(d, np.where(fit, stereo, 0.0))
            if level is None:
                continue
            pred, ref = d[test] * level, stereo[test]
            rows.setdefault(name, []).append(float(np.mean(np.abs(pred - ref) / ref)))
    print(f"{folder}: {len(photos)} photos with stereo, {len(halves)} half-photo tests")
    print("| slope | held-out half's stereo AbsRel, mean | median |\n|---|---|---|")
    for name, values in rows.items():
        print(f"| {name} | {np.mean(values):.4f} | {np.median(values):.4f} |")


def score(data: str, split: str | None, weights: str | None, slope: float | None) -> None:
    from reflectdepth.data.dataset import WaterSceneDataset

    predictor, cap = Predictor.from_weights(weights), Captured()
    dataset = WaterSceneDataset(data, split=split)
    photos = []
    for i in range(len(dataset)):
        s = dataset[i]
        out = cap.predict(predictor, predict_steps.image_to_uint8(s["image"]), s["K"].numpy())
        gt, water = s["depth"][0].numpy(), s["mask"][0].numpy() > 0.5
        b = None
        if cap.stereo is not None:
            b = stereo_log_slope(cap.depth, cap.stereo, ~out.mask)[0]
        photos.append((gt, water, out, cap.depth, cap.stereo, b))
    folder = slope if slope is not None else folder_slope(p[-1] for p in photos)
    rows: dict[str, list[float]] = {}
    for gt, water, out, depth, stereo, b in photos:
        dry = ~water & (gt > 0) & (gt <= 120.0)
        if b is None:  # no stereo: the shipped output is left as it is
            continue

        def completed(d, out=out, stereo=stereo):
            return np.where(out.mask, out.depth, stereo_correction(d, stereo))

        pred_dry = ~out.mask & (depth > 0)
        b_gt = stereo_log_slope(depth, np.where(dry, gt, 0.0), pred_dry)[0]
        slopes = {"photo x " + str(f): 1 + f * (b - 1) for f in FRACTIONS}
        slopes["folder"] = folder
        if b_gt is not None:
            slopes["oracle"] = b_gt
        rows.setdefault("shipped", []).append(dry_abs_rel(out.depth, gt, dry))
        if b_gt is not None:
            rows.setdefault("b_gt", []).append(b_gt)
        rows.setdefault("b_stereo", []).append(b)
        for name, value in slopes.items():
            scaled = completed(with_log_slope(depth, value, pred_dry))
            rows.setdefault(name, []).append(dry_abs_rel(scaled, gt, dry))
    n = len(rows.get("shipped", []))
    print(f"{data}: {len(photos)} photos, {n} with a stereo slope; folder slope {folder:.3f}"
          f" ({'given' if slope is not None else 'this set'})")  # fmt: skip
    print("| on the photos with a stereo slope | mean | median |\n|---|---|---|")
    for name, values in rows.items():
        kind = "slope" if name.startswith("b_") else "dry AbsRel"
        print(f"| {name} ({kind}) | {np.mean(values):.4f} | {np.median(values):.4f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="a labeled set (our layout)")
    parser.add_argument("--split", default="all", help="a split name, or all")
    parser.add_argument("--weights", default=None, help="default: the shipped model")
    parser.add_argument("--slope", type=float, default=None, help="the folder row's slope")
    parser.add_argument("--measure", help="an unlabeled photo folder: print its folder slope")
    parser.add_argument("--cross-validate", metavar="FOLDER", help="an unlabeled photo folder: "
                        "score slopes on each photo's other half's stereo depth")  # fmt: skip
    args = parser.parse_args()
    if args.measure:
        measure(args.measure, args.weights)
    if args.cross_validate:
        cross_validate(args.cross_validate, args.weights)
    if args.data:
        split = None if args.split == "all" else args.split
        score(args.data, split, args.weights, args.slope)


if __name__ == "__main__":
    main()
