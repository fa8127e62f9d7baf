"""Tests for reflectdepth.metrics: the depth evaluation protocol and segmentation scores."""

import math

import numpy as np
import pytest
import torch

from reflectdepth import metrics


def as_batch(*rows):
    """Images given as lists of pixel values -> (B, 1, 1, N) tensor."""
    return torch.tensor(rows, dtype=torch.float32).view(len(rows), 1, 1, -1)


# hand-worked example: pred [2, 4, 5.5, 30] vs gt [1, 4, 5, 20]
PRED = [2.0, 4.0, 5.5, 30.0]
GT = [1.0, 4.0, 5.0, 20.0]
HAND = {
    "abs_rel": (1 + 0 + 0.1 + 0.5) / 4,
    "sq_rel": (1 + 0 + 0.25 / 5 + 100 / 20) / 4,
    "rmse": math.sqrt((1 + 0 + 0.25 + 100) / 4),
    "rmse_log": math.sqrt((math.log(2) ** 2 + math.log(1.1) ** 2 + math.log(1.5) ** 2) / 4),
    "a1": 2 / 4,  # ratios 2, 1, 1.1, 1.5
    "a2": 3 / 4,  # < 1.5625
    "a3": 3 / 4,  # < 1.953125 (2 is not)
}


def assert_metrics(got, want, abs_tol=1e-6):
    assert set(got) >= set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, abs=abs_tol), key


def test_depth_metrics_hand_values():
    got = metrics.depth_metrics(as_batch(PRED), as_batch(GT), None, median_scaling=False)
    assert set(got) == set(metrics.DEPTH_METRIC_KEYS)
    assert all(isinstance(v, float) for v in got.values())
    assert_metrics(got, HAND)


def test_median_scaling_uses_numpy_median():
    per_image = metrics.depth_metrics_per_image(as_batch(PRED), as_batch(GT))
    want_scale = np.median(GT) / np.median(PRED)  # 4.5 / 4.75 (even count: mean of middle two)
    assert per_image["scale"].item() == pytest.approx(want_scale)
    d = np.array(PRED) * want_scale
    g = np.array(GT)
    assert per_image["abs_rel"].item() == pytest.approx(np.mean(np.abs(d - g) / g))
    assert per_image["sq_rel"].item() == pytest.approx(np.mean((d - g) ** 2 / g))
    assert per_image["num_valid"].item() == 4


def test_median_scaling_makes_scaled_prediction_perfect():
    gt = 1 + 50 * torch.rand(3, 1, 16, 24)
    pred = gt * torch.tensor([0.013, 0.5, 7.0]).view(3, 1, 1, 1)
    got = metrics.depth_metrics(pred, gt, torch.ones_like(gt))
    assert_metrics(
        got, {"abs_rel": 0, "sq_rel": 0, "rmse": 0, "rmse_log": 0, "a1": 1, "a3": 1}, abs_tol=1e-5
    )
    unscaled = metrics.depth_metrics(pred, gt, None, median_scaling=False)
    assert unscaled["abs_rel"] > 0.3


def test_max_depth_cap_and_prediction_clipping():
    # gt 150 m is invalid (beyond 120 m); the wild prediction there must not matter
    capped = metrics.depth_metrics(
        as_batch(PRED + [1e4]), as_batch(GT + [150.0]), None, median_scaling=False
    )
    assert_metrics(capped, HAND)
    # predictions are clipped to [1e-3, 120]: 200 -> 120 against 100 (0.2), 0 -> 1e-3 against 1
    clipped = metrics.depth_metrics(
        as_batch([200.0, 0.0]), as_batch([100.0, 1.0]), None, median_scaling=False
    )
    assert clipped["abs_rel"] == pytest.approx((0.2 + (1 - 1e-3)) / 2)
    at_cap = metrics.depth_metrics(as_batch([130.0]), as_batch([120.0]), None, median_scaling=False)
    assert at_cap["abs_rel"] == pytest.approx(0.0)  # gt = 120 m is still valid


def test_valid_mask_and_invalid_gt_values_exclude_pixels():
    pred = as_batch(PRED + [99.0, 7.0, 3.0, 1.0])
    gt = as_batch(GT + [1.0, 0.0, float("nan"), float("inf")])  # 0 / NaN / inf are invalid
    valid = as_batch([1, 1, 1, 1, 0, 1, 1, 1]).bool()
    got = metrics.depth_metrics(pred, gt, valid, median_scaling=False)
    assert_metrics(got, HAND)
    with pytest.raises(ValueError, match="valid must have the shape of gt"):
        metrics.depth_metrics(pred, gt, valid[..., :4])
    with pytest.raises(ValueError, match="leading batch dimension"):
        metrics.depth_metrics(pred, gt[..., :4], None)


def test_per_image_average_differs_from_pooled():
    """One pixel with AbsRel 1 in image A, 99 perfect pixels in image B."""
    gt = torch.full((2, 1, 10, 10), 10.0)
    pred = gt.clone()
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[0] = False
    valid[0, 0, 0, 0] = True
    pred[0, 0, 0, 0] = 20.0
    valid[1, 0, 0, 0] = False
    got = metrics.depth_metrics(pred, gt, valid, median_scaling=False)
    pooled = 1.0 / 100  # the same pixels pooled: one error of 1 among 100 pixels
    assert got["abs_rel"] == pytest.approx(0.5)
    assert got["a1"] == pytest.approx(0.5)
    assert abs(got["abs_rel"] - pooled) > 0.4
    acc = metrics.DepthMetricAccumulator(median_scaling=False)
    acc.update(pred[:1], gt[:1], valid[:1])
    acc.update(pred[1:], gt[1:], valid[1:])
    assert acc.count == 2 and acc.skipped == 0
    assert acc.compute() == pytest.approx(got)


def test_known_scale_overrides_median_scaling():
    gt = 1 + 30 * torch.rand(2, 1, 8, 8)
    pred = gt / torch.tensor([3.0, 5.0]).view(2, 1, 1, 1)
    perfect = metrics.depth_metrics(pred, gt, None, scale=torch.tensor([3.0, 5.0]))
    assert perfect["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    # a wrong known scale is kept (no median scaling): d = 2/3 gt and 2/5 gt
    wrong = metrics.depth_metrics_per_image(pred, gt, None, median_scaling=True, scale=2.0)
    torch.testing.assert_close(wrong["abs_rel"], torch.tensor([1 / 3, 3 / 5], dtype=torch.float64))
    torch.testing.assert_close(wrong["scale"], torch.tensor([2.0, 2.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="scale must be a float or have shape"):
        metrics.depth_metrics(pred, gt, None, scale=[1.0, 2.0, 3.0])


def test_images_without_valid_pixels_are_skipped():
    pred = as_batch(PRED, [5.0, 5.0, 5.0, 5.0])
    gt = as_batch(GT, [0.0, 0.0, 0.0, 0.0])
    got = metrics.depth_metrics(pred, gt, None, median_scaling=False)
    assert_metrics(got, HAND)
    per_image = metrics.depth_metrics_per_image(pred, gt, None, median_scaling=False)
    assert per_image["num_valid"].tolist() == [4, 0]
    assert math.isnan(per_image["abs_rel"][1].item())
    acc = metrics.DepthMetricAccumulator(median_scaling=False)
    acc.update(pred, gt)
    assert (acc.count, acc.skipped) == (1, 1)
    assert_metrics(acc.compute(), HAND)
    empty = metrics.DepthMetricAccumulator()
    empty.update(pred[1:], gt[1:])
    assert all(math.isnan(v) for v in empty.compute().values())
    acc.reset()
    assert acc.count == 0 and acc.skipped == 0


# --- segmentation ------------------------------------------------------------------------------


def exact_average_precision(scores, labels):
    """Step-wise AP over distinct thresholds of the sorted scores (sklearn's definition)."""
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order].astype(np.float64)
    last_of_each_score = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]
    tp = np.cumsum(y)[last_of_each_score]
    precision = tp / (last_of_each_score + 1)
    recall = tp / y.sum()
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def test_segmentation_hand_values():
    prob = torch.tensor([0.9, 0.8, 0.3, 0.6, 0.1, 0.2]).view(1, 1, 2, 3)
    gt = torch.tensor([1, 1, 1, 0, 0, 0]).view(1, 1, 2, 3)
    got = metrics.segmentation_metrics(prob, gt)
    assert set(got) == set(metrics.SEGMENTATION_METRIC_KEYS)
    # thresholded at 0.5: TP 2, FP 1, FN 1, TN 2
    assert got["precision"] == pytest.approx(2 / 3)
    assert got["recall"] == pytest.approx(2 / 3)
    assert got["fpr"] == pytest.approx(1 / 3)
    assert got["fnr"] == pytest.approx(1 / 3)
    # ranked 0.9+ 0.8+ 0.6- 0.3+ 0.2- 0.1-: precisions at the positives 1, 1, 3/4
    assert got["avg_precision"] == pytest.approx((1 + 1 + 0.75) / 3)
    at_threshold = metrics.segmentation_metrics(
        torch.tensor([0.5]).view(1, 1, 1, 1), torch.ones(1, 1, 1, 1)
    )
    assert at_threshold["recall"] == 1.0  # prob >= threshold counts as water


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_average_precision_matches_exact_computation(seed):
    rng = np.random.default_rng(seed)
    labels = rng.random(40_000) < rng.uniform(0.2, 0.6)
    scores = np.clip(rng.normal(0.5 + rng.uniform(0.05, 0.3) * (2 * labels - 1), 0.2), 0, 1)
    scores = scores.astype(np.float32)
    prob = torch.from_numpy(scores).view(2, 1, 100, 200)
    gt = torch.from_numpy(labels).view(2, 1, 100, 200)
    acc = metrics.SegmentationAccumulator()
    acc.update(prob[:1], gt[:1])  # pooled over two updates
    acc.update(prob[1:], gt[1:])
    exact = exact_average_precision(scores.astype(np.float64), labels)
    assert acc.compute()["avg_precision"] == pytest.approx(exact, abs=1e-3)
    assert acc.compute() == pytest.approx(metrics.segmentation_metrics(prob, gt))


def test_segmentation_pooled_and_valid_mask():
    prob = torch.tensor([[0.9, 0.2], [0.7, 0.4]]).view(2, 1, 1, 2)
    gt = torch.tensor([[1, 0], [0, 1]]).view(2, 1, 1, 2).bool()
    acc = metrics.SegmentationAccumulator(threshold=0.5)
    acc.update(prob[:1], gt[:1])
    acc.update(prob[1:], gt[1:])
    got = acc.compute()  # pooled: TP 1, FP 1, FN 1, TN 1
    assert (got["precision"], got["recall"], got["fpr"]) == pytest.approx((0.5, 0.5, 0.5))
    valid = torch.tensor([[1, 1], [0, 1]]).view(2, 1, 1, 2)  # drop the false positive
    masked = metrics.segmentation_metrics(prob, gt, valid)
    assert (masked["precision"], masked["fpr"]) == pytest.approx((1.0, 0.0))
    no_water = metrics.segmentation_metrics(prob, torch.zeros_like(gt))
    assert math.isnan(no_water["avg_precision"]) and math.isnan(no_water["recall"])
    assert no_water["fpr"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="threshold"):
        metrics.SegmentationAccumulator(threshold=1.5)
