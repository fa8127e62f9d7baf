"""Evaluation metrics: depth errors with scale alignment, and water-segmentation scores.

Depth (DESIGN §8, the paper's protocol, as in Monodepth2's evaluation): GT depth in
``(0, max_depth]`` and finite is valid; per image the prediction is aligned by the median
ratio ``median(gt)/median(pred)`` over valid pixels (or by a known scale), clipped to
``[min_depth, max_depth]``, the seven standard metrics are computed per image and averaged over
images. Segmentation: precision, recall, FPR, FNR and average precision pooled over all pixels.
All metrics are fractions (multiply by 100 for the paper's percentages). Computation runs in
float64 on the inputs' device; results are Python floats.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

DEPTH_METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
SEGMENTATION_METRIC_KEYS = ("avg_precision", "precision", "recall", "fpr", "fnr")


def _check_same_shape(name: str, t: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    if t.shape != shape:
        raise ValueError(f"{name} must have the shape of gt {tuple(shape)}, got {tuple(t.shape)}")
    return t


def _median(values: torch.Tensor) -> torch.Tensor:
    """numpy-style median of a 1-D tensor (mean of the two middle values for even sizes)."""
    n = values.numel()
    low = torch.kthvalue(values, (n + 1) // 2).values
    high = torch.kthvalue(values, n // 2 + 1).values
    return 0.5 * (low + high)


def valid_depth_mask(
    gt: torch.Tensor, valid: torch.Tensor | None = None, max_depth: float = 120.0
) -> torch.Tensor:
    """Boolean mask of evaluated pixels: ``valid & isfinite(gt) & 0 < gt <= max_depth``."""
    mask = torch.isfinite(gt) & (gt > 0) & (gt <= max_depth)
    if valid is not None:
        mask &= _check_same_shape("valid", valid, gt.shape).bool()
    return mask


def depth_metrics_per_image(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    median_scaling: bool = True,
    max_depth: float = 120.0,
    min_depth: float = 1e-3,
    scale: torch.Tensor | float | Sequence[float] | None = None,
) -> dict[str, torch.Tensor]:
    """Per-image depth metrics -> dict of float64 tensors of shape ``(B,)``.

    ``pred``, ``gt`` (and ``valid``, bool or {0, 1}; ``None`` = all pixels) share one shape
    whose FIRST dimension is the batch, e.g. ``(B, 1, H, W)``; add a batch dimension to a
    single ``H × W`` map. Depths are z-depth in metres (or consistent relative units).

    Per image, over the pixels of :func:`valid_depth_mask`: the prediction is multiplied by
    ``scale[i]`` when ``scale`` (a float or ``(B,)``; e.g. metric scale from a known camera
    height) is given -- this overrides ``median_scaling`` -- else by
    ``median(gt)/median(pred)`` when ``median_scaling``, else left as is; then clipped to
    ``[min_depth, max_depth]``. Metrics (``d`` prediction, ``d*`` GT): AbsRel
    ``mean|d − d*|/d*``, SqRel ``mean (d − d*)²/d*``, RMSE ``sqrt(mean (d − d*)²)``, RMSE(log)
    ``sqrt(mean (ln d − ln d*)²)``, a1/a2/a3 the fractions with ``max(d/d*, d*/d) < 1.25^k``.

    Besides :data:`DEPTH_METRIC_KEYS` the dict holds ``"scale"`` (factor applied) and
    ``"num_valid"`` (pixel count); images with no valid pixel get NaN metrics and scale.
    """
    if pred.shape != gt.shape or gt.ndim < 2:
        raise ValueError(
            "pred and gt must have one shape with a leading batch dimension, "
            f"got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    batch = gt.shape[0]
    mask = valid_depth_mask(gt, valid, max_depth).reshape(batch, -1)
    pred = pred.detach().reshape(batch, -1).double()
    gt = gt.detach().reshape(batch, -1).double()
    if scale is not None:
        scale = torch.as_tensor(scale, dtype=torch.float64, device=gt.device).reshape(-1)
        scale = scale.expand(batch) if scale.numel() == 1 else scale
        if scale.shape != (batch,):
            raise ValueError(
                f"scale must be a float or have shape ({batch},), got {tuple(scale.shape)}"
            )

    nan = torch.full((batch,), math.nan, dtype=torch.float64, device=gt.device)
    out = {key: nan.clone() for key in (*DEPTH_METRIC_KEYS, "scale")}
    out["num_valid"] = mask.sum(dim=1)
    for i in range(batch):
        if not mask[i].any():
            continue
        d_gt, d = gt[i][mask[i]], pred[i][mask[i]]
        if scale is not None:
            factor = scale[i]
        elif median_scaling:
            # A non-positive median (a broken prediction) gives a huge factor, not NaN.
            factor = _median(d_gt) / _median(d).clamp_min(1e-12)
        else:
            factor = torch.ones((), dtype=torch.float64, device=gt.device)
        d = (d * factor).clamp(min_depth, max_depth)
        ratio = torch.maximum(d / d_gt, d_gt / d)
        sq_err = (d - d_gt) ** 2
        out["scale"][i] = factor
        out["abs_rel"][i] = ((d - d_gt).abs() / d_gt).mean()
        out["sq_rel"][i] = (sq_err / d_gt).mean()
        out["rmse"][i] = sq_err.mean().sqrt()
        out["rmse_log"][i] = ((d.log() - d_gt.log()) ** 2).mean().sqrt()
        for k, key in enumerate(("a1", "a2", "a3"), start=1):
            out[key][i] = (ratio < 1.25**k).double().mean()
    return out


def depth_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    median_scaling: bool = True,
    max_depth: float = 120.0,
    min_depth: float = 1e-3,
    scale: torch.Tensor | float | Sequence[float] | None = None,
) -> dict[str, float]:
    """Depth metrics of a batch -> ``{abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3}`` (floats).

    Per-image metrics (see :func:`depth_metrics_per_image` for shapes, protocol and ``scale``)
    averaged over the images that have at least one valid pixel; images without one are
    skipped (all NaN if none has). For a dataset use :class:`DepthMetricAccumulator`.
    """
    acc = DepthMetricAccumulator(median_scaling, max_depth, min_depth)
    acc.update(pred, gt, valid, scale=scale)
    return acc.compute()


class DepthMetricAccumulator:
    """Per-image depth metrics accumulated over a dataset, averaged over images.

    Like Monodepth2's evaluation (and the paper), every image with at least one valid pixel
    counts once, whatever its number of valid pixels: ``compute()`` returns the mean of the
    per-image metrics. ``count`` is the number of images averaged, ``skipped`` the number
    without any valid pixel (e.g. an image without water, for the water-region rows).
    """

    def __init__(
        self, median_scaling: bool = True, max_depth: float = 120.0, min_depth: float = 1e-3
    ) -> None:
        self.median_scaling, self.max_depth, self.min_depth = median_scaling, max_depth, min_depth
        self.reset()

    def reset(self) -> None:
        self.sums = dict.fromkeys(DEPTH_METRIC_KEYS, 0.0)
        self.count = 0
        self.skipped = 0

    def update(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        valid: torch.Tensor | None = None,
        scale: torch.Tensor | float | Sequence[float] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Add a batch (shapes as in :func:`depth_metrics_per_image`); returns its per-image dict.

        ``scale`` (float or ``(B,)``) replaces median scaling for this batch, as there."""
        per_image = depth_metrics_per_image(
            pred, gt, valid, self.median_scaling, self.max_depth, self.min_depth, scale
        )
        has_valid = per_image["num_valid"] > 0
        for key in DEPTH_METRIC_KEYS:
            self.sums[key] += per_image[key][has_valid].sum().item()
        self.count += int(has_valid.sum().item())
        self.skipped += int((~has_valid).sum().item())
        return per_image

    def compute(self) -> dict[str, float]:
        """Mean per-image metrics over all images so far (NaN for every key if ``count == 0``)."""
        if self.count == 0:
            return dict.fromkeys(DEPTH_METRIC_KEYS, math.nan)
        return {key: value / self.count for key, value in self.sums.items()}


def _ratio(num: int, den: int) -> float:
    return num / den if den > 0 else math.nan


class SegmentationAccumulator:
    """Binary water-segmentation scores pooled over ALL pixels of a dataset.

    ``precision``, ``recall``, ``fpr``, ``fnr`` come from the prediction thresholded at
    ``prob >= threshold`` (fractions; NaN when a denominator is empty). ``avg_precision`` is
    step-wise average precision ``Σ (R_n − R_{n−1}) P_n`` over decreasing score thresholds, as
    sklearn's ``average_precision_score``, computed from histograms of the scores of water and
    non-water pixels with ``bins`` equal bins on [0, 1]: scores within one bin count as tied, so
    it equals the exact value up to the reordering inside a bin (< 1e-3 with 1000 bins in our
    tests) at constant memory.
    """

    def __init__(self, threshold: float = 0.5, bins: int = 1000) -> None:
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {threshold}")
        if bins < 1:
            raise ValueError(f"bins must be >= 1, got {bins}")
        self.threshold, self.bins = threshold, bins
        self.reset()

    def reset(self) -> None:
        self.tp = self.fp = self.tn = self.fn = 0
        self.hist_pos = torch.zeros(self.bins, dtype=torch.int64)
        self.hist_neg = torch.zeros(self.bins, dtype=torch.int64)

    def update(
        self, prob: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None
    ) -> None:
        """Add a batch: ``prob`` water probabilities in [0, 1] ``(B, 1, H, W)``, ``gt`` the mask
        (water = nonzero / True) of the same shape; optional ``valid`` excludes pixels."""
        if prob.shape != gt.shape:
            raise ValueError(
                "prob and gt must have the same shape, "
                f"got {tuple(prob.shape)} and {tuple(gt.shape)}"
            )
        prob = prob.detach().reshape(-1).float()
        truth = gt.detach().reshape(-1) != 0
        if valid is not None:
            keep = _check_same_shape("valid", valid, gt.shape).reshape(-1).bool()
            prob, truth = prob[keep], truth[keep]
        positive = prob >= self.threshold
        self.tp += int((positive & truth).sum().item())
        self.fp += int((positive & ~truth).sum().item())
        self.fn += int((~positive & truth).sum().item())
        self.tn += int((~positive & ~truth).sum().item())
        index = (prob.clamp(0.0, 1.0) * self.bins).long().clamp_max(self.bins - 1)
        counts = torch.bincount(index + self.bins * truth.long(), minlength=2 * self.bins).cpu()
        self.hist_neg += counts[: self.bins]
        self.hist_pos += counts[self.bins :]

    def average_precision(self) -> float:
        """Step-wise AP from the score histograms (NaN without any water pixel)."""
        total_pos = int(self.hist_pos.sum())
        if total_pos == 0:
            return math.nan
        pos = self.hist_pos.flip(0).double()  # highest scores first
        neg = self.hist_neg.flip(0).double()
        tp, fp = pos.cumsum(0), neg.cumsum(0)
        has = pos > 0  # recall only steps where a bin holds water pixels
        precision = tp[has] / (tp[has] + fp[has])
        return float((pos[has] / total_pos * precision).sum())

    def compute(self) -> dict[str, float]:
        """``{avg_precision, precision, recall, fpr, fnr}`` as fractions."""
        return {
            "avg_precision": self.average_precision(),
            "precision": _ratio(self.tp, self.tp + self.fp),
            "recall": _ratio(self.tp, self.tp + self.fn),
            "fpr": _ratio(self.fp, self.fp + self.tn),
            "fnr": _ratio(self.fn, self.fn + self.tp),
        }


def segmentation_metrics(
    prob: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    threshold: float = 0.5,
    bins: int = 1000,
) -> dict[str, float]:
    """Scores of one batch, pooled over its pixels (see :class:`SegmentationAccumulator`)."""
    acc = SegmentationAccumulator(threshold, bins)
    acc.update(prob, gt, valid)
    return acc.compute()
