"""The paper's evaluation protocol (DESIGN.md §8) on any dataset in our layout.

Every test image is read at its ground-truth resolution (the :class:`~reflectdepth.predictor.
Predictor` resizes internally and returns depth at the input resolution). The model gets only
what a user would have: the image and its intrinsics ``K`` — from ``cameras.json`` when the
dataset gives them (a user knows their camera), else the documented default. GT masks, GT
planes and camera heights enter only in the rows that say so.

Rows (depth metrics per image, then averaged over images; GT depth in (0, 120] valid;
per-image median scaling unless stated):

``entire``          the plane-completed depth over all valid GT pixels;
``non_reflective``  the same depth map on GT non-water pixels (GT mask = 0), median-scaled
                    over that region;
``water``           the same map on GT water pixels (GT mask = 1), scaled by the ``entire``
                    row's factor, so the plane completion is judged at the scene's scale;
``segmentation``    average precision, precision, recall, FPR, FNR of the predicted water
                    probability against the GT mask, pooled over all pixels (the pixels
                    ``mask_fill`` adds to the mask score 1: the scores are the mask's);
``metric_scale``    entire image WITHOUT median scaling, the depth made metric by the known
                    camera height (``scale = h / d``); only images whose ``cameras.json`` entry
                    gives ``camera_height`` (present when at least one does);
``oracle_gt_mask``  (``gt_mask=True``) entire / non_reflective / water with the GT mask given
                    to the model instead of the segmentation net — an oracle;
``oracle_gt_plane`` (``gt_plane=True``) the same three with the GT plane NORMAL replacing the
                    pose net's (the distance, i.e. the scale, stays the model's) — an oracle.

All values are fractions (multiply by 100 for %); ``meta`` records counts, the data, the
split and the model.

With ``per_image=True`` the result also holds ``"per_image"``: one record per image and row
kind (:data:`PER_IMAGE_ROWS`; the kinds that apply to that image), columns
:data:`PER_IMAGE_COLUMNS` — the very per-image depth metrics the rows above average (NaN where a
region has no valid pixel), that photo's segmentation scores where the mask was predicted, and
the angle between the predicted plane normal and the GT one (``cameras.json`` ``"plane"``)
where the normal was predicted. :func:`write_per_image_csv` writes them.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from reflectdepth import geometry
from reflectdepth.errors import UserError
from reflectdepth.intrinsics import default_intrinsics
from reflectdepth.metrics import (
    DEPTH_METRIC_KEYS,
    SEGMENTATION_METRIC_KEYS,
    DepthMetricAccumulator,
    SegmentationAccumulator,
    segmentation_metrics,
)
from reflectdepth.predict_steps import image_to_uint8
from reflectdepth.prediction import Prediction

PathLike = str | os.PathLike
REGIONS = ("entire", "non_reflective", "water")
MAX_DEPTH = 120.0
# per-image records: "predicted" is the main entire / non_reflective / water rows
PER_IMAGE_ROWS = ("predicted", "metric_scale", "oracle_gt_mask", "oracle_gt_plane")
PER_IMAGE_COLUMNS = (
    "name",
    "row",
    *(f"{region}_{key}" for region in REGIONS for key in DEPTH_METRIC_KEYS),
    *(f"seg_{key}" for key in SEGMENTATION_METRIC_KEYS),
    "plane_normal_error_deg",
)


class _RegionRows:
    """Accumulators of the three region rows of one kind of prediction."""

    def __init__(self, max_depth: float) -> None:
        self.acc = {r: DepthMetricAccumulator(True, max_depth) for r in REGIONS}

    def update(
        self, depth: torch.Tensor, gt: torch.Tensor, gt_water: torch.Tensor
    ) -> dict[str, dict[str, torch.Tensor]]:
        """Add one image; returns its per-image metrics by region."""
        entire = self.acc["entire"].update(depth, gt)
        scale = torch.nan_to_num(entire["scale"], nan=1.0)
        return {
            "entire": entire,
            "non_reflective": self.acc["non_reflective"].update(depth, gt, ~gt_water),
            "water": self.acc["water"].update(depth, gt, gt_water, scale=scale),
        }

    def compute(self) -> dict[str, dict[str, float]]:
        return {r: a.compute() for r, a in self.acc.items()}

    def counts(self) -> dict[str, int]:
        return {r: a.count for r, a in self.acc.items()}


def evaluate(
    predictor: Any,
    data: PathLike,
    split: str | None = "test",
    *,
    gt_mask: bool = False,
    gt_plane: bool = False,
    limit: int | None = None,
    refine_steps: int = 0,
    refine_lr: float | None = None,
    max_depth: float = MAX_DEPTH,
    progress: bool = False,
    meta: Mapping[str, Any] | None = None,
    per_image: bool = False,
) -> dict[str, Any]:
    """Evaluate ``predictor`` on ``data`` (module docstring for the rows).

    Args:
        predictor: a :class:`~reflectdepth.predictor.Predictor` (or anything with its
            ``predict(image, K=, mask=, camera_height=, plane_normal=) -> Prediction``
            and ``describe()``, e.g. :class:`ConstantDepthPredictor`).
        data: dataset folder (DESIGN.md §4 layout, with depth and masks).
        split: split name (``splits/NAME.txt``, see ``WaterSceneDataset``); ``None`` = all.
        gt_mask, gt_plane: add the oracle rows.
        limit: evaluate only the first ``limit`` images of the split.
        refine_steps, refine_lr: test-time refinement of every prediction (see
            :meth:`~reflectdepth.predictor.Predictor.predict`); 0 = none.
        max_depth: GT beyond this is invalid (metres; paper: 120).
        progress: tqdm bar over the images.
        meta: extra entries for ``result["meta"]`` (e.g. the command line).
        per_image: add ``result["per_image"]``, the per-image records (module docstring).

    Returns:
        ``{"entire": {abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3}, "non_reflective": ...,
        "water": ..., "segmentation": {avg_precision, precision, recall, fpr, fnr},
        ["metric_scale": ...], ["oracle_gt_mask": {region: ...}],
        ["oracle_gt_plane": {region: ...}], ["per_image": [...]], "meta": {...}}``.
    """
    from reflectdepth.data.dataset import WaterSceneDataset

    if limit is not None and limit < 1:
        raise UserError(f"--limit must be >= 1, got {limit}")
    dataset = WaterSceneDataset(data, split=split)
    indices: Iterable[int] = range(len(dataset) if limit is None else min(limit, len(dataset)))
    if progress:
        from tqdm import tqdm

        indices = tqdm(list(indices), desc="evaluate", unit="image")

    rows = _RegionRows(max_depth)
    seg = SegmentationAccumulator()
    metric = DepthMetricAccumulator(median_scaling=False, max_depth=max_depth)
    oracle_mask = _RegionRows(max_depth) if gt_mask else None
    oracle_plane = _RegionRows(max_depth) if gt_plane else None
    records: list[dict[str, Any]] = []
    n_images = n_heights = n_planes = 0
    for index in indices:
        sample = dataset[index]
        image = image_to_uint8(sample["image"])
        K = sample["K"].double().numpy()
        gt = sample["depth"][None].float()
        water = sample["mask"][None] > 0.5
        height = float(sample["camera_height"])
        known_height = math.isfinite(height) and height > 0
        refine = {"refine_steps": refine_steps, "refine_lr": refine_lr} if refine_steps else {}
        pred = predictor.predict(
            image, K=K, camera_height=height if known_height else None, **refine
        )
        depth = _depth_tensor(pred, gt)
        scored = [("predicted", pred, rows.update(depth, gt, water))]
        seg.update(_water_scores(pred, seg.threshold), water.float())
        if known_height:
            scored.append(("metric_scale", pred, {"entire": metric.update(depth, gt)}))
            n_heights += 1
        if oracle_mask is not None:
            mask = sample["mask"][0].numpy() > 0.5
            oracle = predictor.predict(image, K=K, mask=mask, **refine)
            regions = oracle_mask.update(_depth_tensor(oracle, gt), gt, water)
            scored.append(("oracle_gt_mask", oracle, regions))
        if oracle_plane is not None and bool(sample["has_plane"]):
            normal = sample["plane_normal"].double().numpy()
            oracle = predictor.predict(image, K=K, plane_normal=normal, **refine)
            regions = oracle_plane.update(_depth_tensor(oracle, gt), gt, water)
            scored.append(("oracle_gt_plane", oracle, regions))
            n_planes += 1
        if per_image:
            records += [_record(sample, kind, p, regions, seg) for kind, p, regions in scored]
        n_images += 1

    result: dict[str, Any] = rows.compute()
    result["segmentation"] = seg.compute()
    counts: dict[str, Any] = {"images": n_images, **rows.counts()}
    if n_heights:
        result["metric_scale"] = metric.compute()
        counts["metric_scale"] = metric.count
    if oracle_mask is not None:
        result["oracle_gt_mask"] = oracle_mask.compute()
        counts["oracle_gt_mask"] = oracle_mask.counts()
    if oracle_plane is not None:
        if n_planes == 0:
            raise UserError(f"--gt-plane: no image of {data} has a plane in cameras.json")
        result["oracle_gt_plane"] = oracle_plane.compute()
        counts["oracle_gt_plane"] = oracle_plane.counts()
    if per_image:
        result["per_image"] = records
    result["meta"] = {
        "data": str(data),
        "split": split,
        "counts": counts,
        "camera_heights_known": n_heights,
        "max_depth": max_depth,
        "refine_steps": refine_steps,
        "protocol": "DESIGN.md §8: per-image median scaling (metric_scale: none), "
        "clip [1e-3, max_depth], metrics averaged over images; values are fractions",
        "model": predictor.describe(),
        **dict(meta or {}),
    }
    return result


def _record(
    sample: Mapping[str, Any],
    kind: str,
    pred: Prediction,
    regions: Mapping[str, Mapping[str, torch.Tensor]],
    seg: SegmentationAccumulator,
) -> dict[str, Any]:
    """One per-image record (:data:`PER_IMAGE_COLUMNS`) of the row ``kind``: ``regions`` are
    the per-image metrics the row's accumulators just took (batch of one), NaN for what the
    row or the prediction does not have."""
    record: dict[str, Any] = dict.fromkeys(PER_IMAGE_COLUMNS, math.nan)
    record.update(name=sample["name"], row=kind)
    for region, values in regions.items():
        for key in DEPTH_METRIC_KEYS:
            record[f"{region}_{key}"] = float(values[key][0])
    if pred.mask_source == "predicted":
        prob = _water_scores(pred, seg.threshold)
        scores = segmentation_metrics(prob, sample["mask"][None], threshold=seg.threshold)
        record.update({f"seg_{key}": value for key, value in scores.items()})
    if bool(sample["has_plane"]) and pred.plane_source != "given":
        from reflectdepth.reflection_plane import normal_angle_deg

        gt_normal = sample["plane_normal"].double().numpy()
        record["plane_normal_error_deg"] = normal_angle_deg(np.asarray(pred.normal), gt_normal)
    return record


def _water_scores(pred: Prediction, threshold: float) -> torch.Tensor:
    """``(1, 1, H, W)`` water scores of ``pred``: its probability, and 1 on the pixels the
    predictor's ``mask_fill`` made water (:attr:`Prediction.mask_filled`), so that the
    scores at ``threshold`` are the mask the prediction completed its depth with."""
    prob = np.asarray(pred.water_prob, np.float32)
    if pred.mask_filled:
        prob = np.where(np.asarray(pred.mask, bool) & (prob < threshold), np.float32(1), prob)
    return torch.from_numpy(prob)[None, None].float()


def _depth_tensor(pred: Prediction, gt: torch.Tensor) -> torch.Tensor:
    depth = torch.from_numpy(np.asarray(pred.depth, dtype=np.float32))[None, None]
    if depth.shape != gt.shape:
        raise ValueError(
            f"prediction of shape {tuple(depth.shape[-2:])} for GT of shape {tuple(gt.shape[-2:])}"
        )
    return depth


class ConstantDepthPredictor:
    """Baseline: the same depth everywhere (after median scaling: the GT median per image).

    Water probability 0.5 everywhere (chance level: every pixel is called water, so
    precision is the water fraction); the plane is the level one at unit distance, so with a
    camera height the constant depth is that height in metres.

    With ``plane="level"`` (the *constant + level plane* prior) and a water mask given, the
    water pixels get the depth of the level plane (normal ``(0, 1, 0)``, distance 1, i.e.
    one camera height; 0 at or above the horizon) and the others ``depth`` camera heights:
    what the method's plane completion gives with no learning at all, so ``depth`` should be
    a dataset prior in camera heights (:func:`dry_depth_prior`). ``plane="reflection"``
    takes the normal from the photo's reflection instead
    (:func:`~reflectdepth.reflection_plane.estimate_plane_normal`; level where too few
    matches agree); a ``plane_normal`` given to :meth:`predict` replaces either. Without a
    mask it is the plain constant.

    ``photometric_level=True`` (needs a ``plane``) replaces the dataset prior by each photo's
    own level: the dry depth is
    :func:`~reflectdepth.reflection_level.photometric_level` of the photo through the mirror
    pose of its plane at unit distance — a plane sweep of the reflection, with no learning
    and no labels (a mask and the plane normal are all it uses).
    """

    def __init__(
        self, depth: float = 1.0, plane: str | None = None, photometric_level: bool = False
    ) -> None:
        if not (depth > 0 and math.isfinite(depth)):
            raise UserError(f"constant baseline depth must be > 0, got {depth}")
        if plane not in (None, "level", "reflection"):
            raise UserError(f"constant baseline plane must be level or reflection, got {plane!r}")
        if photometric_level and plane is None:
            raise UserError("the photometric-level baseline needs a plane (level or reflection)")
        self.value = float(depth)
        self.plane = plane
        self.photometric_level = bool(photometric_level)

    def describe(self) -> dict[str, Any]:
        if self.photometric_level:
            return {"baseline": f"photometric-level+{self.plane}-plane"}
        kind = "constant" if self.plane is None else f"constant+{self.plane}-plane"
        return {"baseline": kind, "depth": self.value}

    def _level(
        self, image: np.ndarray, water: np.ndarray, K: np.ndarray, normal: np.ndarray
    ) -> float:
        """The photo's photometric level in camera heights (plane at unit distance)."""
        from reflectdepth.reflection_level import photometric_level, sweep_options

        rgb = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
        R, t = geometry.mirror_pose(torch.from_numpy(normal).float()[None], torch.ones(1))
        found = photometric_level(
            rgb, torch.from_numpy(water)[None, None].float(), torch.from_numpy(K).float()[None],
            R, t, **sweep_options(),
        )  # fmt: skip
        return float(found.level[0])

    def predict(
        self,
        image: np.ndarray,
        K: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        camera_height: float | None = None,
        refine_steps: int = 0,
        *,
        plane_normal: Sequence[float] | None = None,
        **_: Any,
    ) -> Prediction:
        h, w = np.asarray(image).shape[:2]
        scale = 1.0 if camera_height is None else float(camera_height)
        water = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
        K = default_intrinsics(w, h) if K is None else np.asarray(K, np.float64)
        normal = np.array([0.0, 1.0, 0.0])
        depth = np.full((h, w), self.value * scale, np.float32)
        network_depth = depth.copy()
        source, level_source = "network", "network"
        if self.plane is not None and mask is not None:
            if plane_normal is not None:
                normal = np.asarray(plane_normal, np.float64)
                normal, source = normal / np.linalg.norm(normal), "given"
            elif self.plane == "reflection":
                from reflectdepth.reflection_plane import estimate_plane_normal

                found = estimate_plane_normal(np.asarray(image), water, K).normal
                if found is not None:
                    normal, source = found, "reflection"
            if self.photometric_level:
                level = self._level(np.asarray(image), water, K, normal)
                depth = np.full((h, w), level * scale, np.float32)
                network_depth, level_source = depth.copy(), "photometric"
            plane = geometry.plane_depth(
                torch.from_numpy(normal)[None], torch.tensor([scale], dtype=torch.float64),
                torch.from_numpy(K)[None], h, w,
            )[0, 0].numpy()  # fmt: skip
            depth = np.where(water, np.minimum(plane, MAX_DEPTH * scale), depth).astype("f4")
        return Prediction(
            depth=depth,
            mask=water,
            water_prob=np.full((h, w), 0.5, np.float32) if mask is None else water.astype("f4"),
            network_depth=network_depth,
            normal=normal,
            distance=scale,
            K=K,
            scale=scale,
            unit="relative" if camera_height is None else "m",
            unit_description="constant baseline",
            camera_height=camera_height,
            mask_source="predicted" if mask is None else "user",
            network_size=(w, h),
            plane_source=source,
            level_source=level_source,
        )


def dry_depth_prior(data: PathLike, split: str | None = "train", limit: int = 200) -> float:
    """Median over images of the median GT depth of the non-water pixels, in camera heights.

    The dataset prior of the *constant + level plane* baseline, from the first ``limit``
    images of ``split`` that have a camera height in ``cameras.json`` (a training split, so
    the test split is not looked at). Raises :class:`UserError` when none has one.
    """
    from reflectdepth.data.dataset import WaterSceneDataset

    dataset = WaterSceneDataset(data, split=split)
    medians = []
    for index in range(len(dataset)):
        if len(medians) >= limit:
            break
        sample = dataset[index]
        height = float(sample["camera_height"])
        gt = sample["depth"][0]
        dry = (gt > 0) & (gt <= MAX_DEPTH) & (sample["mask"][0] < 0.5)
        if math.isfinite(height) and height > 0 and bool(dry.any()):
            medians.append(float(gt[dry].median()) / height)
    if not medians:
        raise UserError(f"{data} (split {split!r}): no image with a camera height and dry GT")
    return float(np.median(medians))


# --------------------------------------------------------------------------------------------
# tables

_DEPTH_HEADERS = ("AbsRel", "SqRel", "RMS", "RMS(log)", "δ<1.25", "δ<1.25²", "δ<1.25³")
_SEG_HEADERS = ("AP", "Precision", "Recall", "FPR", "FNR")
_ROW_LABELS = {
    "entire": "entire image",
    "non_reflective": "non-reflective (GT mask = 0)",
    "water": "water (GT mask = 1)",
    "metric_scale": "metric scale (camera height, no median scaling)",
}


def _fmt(value: Any, percent: bool) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{100.0 * value:.1f}" if percent else f"{value:.3f}"


def _depth_line(label: str, row: Mapping[str, float], width: int) -> str:
    cells = [_fmt(row.get(k), percent=k in ("a1", "a2", "a3")) for k in DEPTH_METRIC_KEYS]
    return f"{label:<{width}}" + "".join(f"{c:>10}" for c in cells)


def format_tables(result: Mapping[str, Any]) -> str:
    """The metric tables as text, like the paper: AbsRel, SqRel, RMS, RMS(log) as numbers
    (RMS in the GT's unit, metres), δ thresholds and segmentation scores in %."""
    lines: list[tuple[str, Mapping[str, float]]] = []
    for key in ("entire", "non_reflective", "water", "metric_scale"):
        if key in result:
            lines.append((_ROW_LABELS[key], result[key]))
    for key, title in (
        ("oracle_gt_mask", "oracle GT mask"),
        ("oracle_gt_plane", "oracle GT plane"),
    ):
        for region in REGIONS:
            if key in result and region in result[key]:
                lines.append((f"{title}: {_ROW_LABELS[region]}", result[key][region]))
    width = max(len(label) for label, _ in lines) + 2
    counts = result.get("meta", {}).get("counts", {})
    title = f"Depth ({counts.get('images', '?')} images, per-image median scaling unless noted)"
    out = [title, " " * width + "".join(f"{h:>10}" for h in _DEPTH_HEADERS)]
    out += [_depth_line(label, row, width) for label, row in lines]
    seg = result.get("segmentation", {})
    out += ["", "Water segmentation (%)", " " * width + "".join(f"{h:>10}" for h in _SEG_HEADERS)]
    cells = [_fmt(seg.get(k), percent=True) for k in SEGMENTATION_METRIC_KEYS]
    out.append(f"{'predicted mask':<{width}}" + "".join(f"{c:>10}" for c in cells))
    return "\n".join(out)


def write_results(path: PathLike, result: Mapping[str, Any]) -> Path:
    """Write the evaluation result as JSON (atomically; NaN as ``null``)."""
    from reflectdepth import io

    return io.write_json(_with_parent(path), result)


def _with_parent(path: PathLike) -> Path:
    """``path`` as a Path, its parent folder created when missing."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_per_image_csv(path: PathLike, records: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``result["per_image"]`` as CSV (atomically): a header of
    :data:`PER_IMAGE_COLUMNS`, then one line per record; NaN as an empty cell."""
    from reflectdepth import io

    path = _with_parent(path)

    def cell(value: Any) -> Any:
        return "" if isinstance(value, float) and not math.isfinite(value) else value

    with io.atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(PER_IMAGE_COLUMNS)
        writer.writerows([cell(r[c]) for c in PER_IMAGE_COLUMNS] for r in records)
    return path
