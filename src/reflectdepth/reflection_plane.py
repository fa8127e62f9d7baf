"""The water-plane normal from the reflection alone: the epipole of the mirror stereo pair.

The virtual camera's centre is the real one mirrored in the water plane ``{X : n·X = d}``:
``C' = 2d·n`` (DESIGN.md §2). So a scene point ``X`` seen at pixel ``p`` and its reflection,
seen at pixel ``q`` (the image of the mirror point ``X' = X + 2(d − n·X)n``), lie on one
image line through the *epipole* ``e ~ K·C' ~ K·n`` — the vertical vanishing point of the
water plane — whatever the depth of ``X``. The depth only slides ``q`` along that line; the
line's direction is the plane's normal. Given correspondences, ``e`` is the common point of
the lines ``p × q`` (RANSAC over pairs, then least squares by SVD over the inliers, refined by
the reflections' pixel distances from their lines: :mod:`reflectdepth.plane_refine`) and
``n = K⁻¹e / |K⁻¹e|``; :func:`choose_normal` fuses a normal that passes its checks with the
pose net's as a prior.
For a level camera ``e`` is at infinity straight down (vertical lines); a pitch makes the
lines meet at a finite point ``f·cot|pitch|`` below (looking down) or above (looking up)
the principal point; a roll turns them.

This is the part of the pose that the photometric loss pins down only weakly, because a free
depth absorbs a pitch error (docs/self_supervision_findings.md §7): here the depth never
enters. Correspondences come from OpenCV SIFT keypoints of the dry part of the photo matched
to those of the water part flipped upside down (the virtual view, so that the descriptors
compare like with like), both contrast-equalised (CLAHE; the reflection is much darker),
with Lowe's ratio test and the reflection required below its source within a column band.
No labels, no network, no training: the image, its water mask and ``K``.

An epipole from a handful of matches can still be wrong (repeated texture, a mask that
lets shore through). :func:`check_plane_normal` tests any candidate normal against the
physics and the other evidence: the roll of its horizon, which side of its horizon the
water mask lies on, and its angle to a reference normal (the pose network's); the
:class:`~reflectdepth.predictor.Predictor` falls back or flags what fails.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np

from reflectdepth.plane_refine import epipolar_offsets, refine_normal

__all__ = [
    "MAX_ABOVE_HORIZON",
    "MAX_DISAGREEMENT_DEG",
    "MAX_ROLL_DEG",
    "PlaneCheck",
    "PlaneEstimate",
    "ReflectionKeypoints",
    "above_horizon_fraction",
    "check_plane_normal",
    "estimate_plane_normal",
    "normal_angle_deg",
    "normal_from_correspondences",
    "plane_roll_deg",
    "reflection_correspondences",
    "reflection_keypoints",
]

LEVEL = np.array([0.0, 1.0, 0.0])
"""The normal of a level camera's water plane (OpenCV frame, camera → water)."""


@dataclasses.dataclass
class PlaneEstimate:
    """Result of :func:`estimate_plane_normal`.

    Attributes:
        normal: ``(3,)`` unit normal, camera → water (``n_y > 0``), or ``None`` when fewer
            than ``min_inliers`` correspondences agree.
        matches: correspondences found.
        inliers: correspondences within the threshold of the final epipole.
        p, q: ``(inliers, 2)`` those correspondences' pixels (scene point, reflection), for
            :func:`choose_normal`'s fusion with the pose net's normal; ``None`` = not kept.
        keypoints: the keypoints, candidates' included, where
            :func:`estimate_plane_normal` was given ``candidates``; else ``None``.
        water_nearest: ``(N, 2)`` distances of each dry keypoint's two nearest water
            descriptors (the plane's matching), kept with ``keypoints``; else ``None``.
    """

    normal: np.ndarray | None
    matches: int
    inliers: int
    p: np.ndarray | None = None
    q: np.ndarray | None = None
    keypoints: ReflectionKeypoints | None = None
    water_nearest: np.ndarray | None = None


def normal_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two plane normals ``(3,)`` (sign-insensitive)."""
    cos = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(min(cos, 1.0))))


def _offsets(e: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Pixel distance of each ``q`` from the line through ``p`` and the epipole ``e`` (3,)
    (homogeneous; ``e_z = 0`` is a direction)."""
    return np.abs(epipolar_offsets(e, p, q))


def _fit(lines: np.ndarray, K_inv: np.ndarray) -> np.ndarray:
    """Unit normal whose epipole ``K·n`` is the least-squares common point of ``lines``."""
    _, _, vt = np.linalg.svd(lines)
    n = K_inv @ vt[-1]
    n = n / np.linalg.norm(n)
    return n if n[1] > 0 else -n


def normal_from_correspondences(
    p: np.ndarray,
    q: np.ndarray,
    K: np.ndarray,
    *,
    threshold_px: float = 1.0,
    iterations: int = 300,
    max_tilt_deg: float = 30.0,
    seed: int = 0,
    refit: str = "geometric",
) -> tuple[np.ndarray, np.ndarray]:
    """Plane normal from reflection correspondences, robustly.

    Args:
        p: ``(N, 2)`` pixels ``(u, v)`` of scene points in the photo.
        q: ``(N, 2)`` pixels where the water shows their reflections.
        K: ``(3, 3)`` intrinsics, pixels.
        threshold_px: inlier distance of ``q`` from the line through ``p`` and the epipole.
        iterations: RANSAC samples (pairs of correspondences).
        max_tilt_deg: hypotheses tilted further than this from level are rejected.
        seed: RANSAC's random generator seed (deterministic result).
        refit: how the normal is refitted to all inliers: ``"geometric"`` (the algebraic
            fit, then the pixel distances of the reflections from their epipolar lines
            minimised, :func:`~reflectdepth.plane_refine.refine_normal`) or
            ``"algebraic"`` (the least-squares common point of the lines only).

    Returns:
        ``(normal (3,), inliers (N,) bool)``; the normal (camera → water, ``n_y > 0``) is
        refitted to all inliers (unless the refit tilts beyond ``max_tilt_deg``). With fewer
        than 2 correspondences, the level normal and the inliers of it.
    """
    if refit not in ("geometric", "algebraic"):
        raise ValueError(f"refit must be 'geometric' or 'algebraic', got {refit!r}")
    p = np.asarray(p, np.float64).reshape(-1, 2)
    q = np.asarray(q, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    K_inv = np.linalg.inv(K)
    ones = np.ones((len(p), 1))
    lines = np.cross(np.hstack([p, ones]), np.hstack([q, ones]))
    lines = lines / np.maximum(np.linalg.norm(lines[:, :2], axis=1, keepdims=True), 1e-12)
    best = LEVEL.copy()
    best_in = _offsets(K @ best, p, q) < threshold_px
    if len(p) < 2:
        return best, best_in
    rng = np.random.default_rng(seed)
    pairs = np.array([rng.choice(len(p), 2, replace=False) for _ in range(iterations)])
    # all hypotheses at once: the common point of two lines is their cross product (the
    # null vector _fit's SVD finds for two rows), as a unit normal with n_y > 0
    normals = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]]) @ K_inv.T
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    normals *= np.where(normals[:, 1:2] > 0, 1.0, -1.0)
    level = np.degrees(np.arccos(np.minimum(np.abs(normals[:, 1]), 1.0)))
    epipoles = normals @ K.T  # (S, 3)
    toward = epipoles[:, None, :2] - p[None] * epipoles[:, None, 2:3]  # (S, N, 2)
    step = (q - p)[None]
    cross = np.abs(toward[..., 0] * step[..., 1] - toward[..., 1] * step[..., 0])
    counts = cross / np.maximum(np.linalg.norm(toward, axis=2), 1e-12) < threshold_px
    votes = np.where(level <= max_tilt_deg, counts.sum(axis=1), -1)
    first = int(np.argmax(votes))  # the first sample with the most inliers, as the loop kept
    if votes[first] > best_in.sum():
        best, best_in = normals[first], counts[first]
    if best_in.sum() >= 2:
        fitted = _fit(lines[best_in], K_inv)
        if refit == "geometric":
            fitted = refine_normal(fitted, p[best_in], q[best_in], K)
        if normal_angle_deg(fitted, LEVEL) <= max_tilt_deg:
            best = fitted
            best_in = _offsets(K @ best, p, q) < threshold_px
    return best, best_in


@dataclasses.dataclass
class ReflectionKeypoints:
    """SIFT keypoints of a photo's dry part and of its water seen flipped upside down (the
    virtual view), from :func:`reflection_keypoints`.

    Attributes:
        dry: ``(N, 2)`` pixels ``(u, v)`` of the dry part's keypoints.
        dry_descriptors: ``float32 (N, 128)`` their SIFT descriptors.
        water: ``(M, 2)`` pixels ``(u, v)`` of the flipped water's keypoints, in the photo's
            own (unflipped) coordinates.
        water_descriptors: ``float32 (M, 128)``.
        width: the photo's width in pixels.
        candidates: ``(C, 2)`` pixels of the flipped view's keypoints on the ``candidates``
            of :func:`reflection_keypoints` (land that may be missed water), photo
            coordinates; empty without them.
        candidate_descriptors: ``float32 (C, 128)``.
    """

    dry: np.ndarray
    dry_descriptors: np.ndarray
    water: np.ndarray
    water_descriptors: np.ndarray
    width: int
    candidates: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    candidate_descriptors: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros((0, 128), np.float32)
    )


def reflection_keypoints(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    contrast_threshold: float = 0.01,
    candidates: np.ndarray | None = None,
) -> ReflectionKeypoints | None:
    """Keypoints of the dry part of ``image`` and of its water flipped upside down.

    Args:
        image: ``uint8 (H, W, 3)`` RGB (or ``(H, W)`` gray).
        mask: ``bool (H, W)`` water.
        contrast_threshold: SIFT's detection threshold (low: the reflection is dim).
        candidates: ``bool (H, W)`` dry pixels whose flipped view's keypoints are wanted as
            well (:mod:`reflectdepth.reflection_mask`); the water's keypoints are the same
            with or without them (one detection over both: SIFT keeps a mask's keypoints
            after detecting over the whole image).

    Returns:
        :class:`ReflectionKeypoints`, or ``None`` when the mask is empty or full or either
        part has fewer than 2 keypoints. Both parts are contrast-equalised (CLAHE).
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    mask = np.asarray(mask, bool)
    height, width = gray.shape
    if not mask.any() or mask.all():
        return None
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4))
    sift = cv2.SIFT_create(contrastThreshold=contrast_threshold, edgeThreshold=20)
    dry = (~mask).astype(np.uint8) * 255
    seen = mask if candidates is None else mask | np.asarray(candidates, bool)
    flipped = np.ascontiguousarray(seen[::-1]).astype(np.uint8) * 255
    keys_a, desc_a = sift.detectAndCompute(clahe.apply(gray), dry)
    keys_b, desc_b = sift.detectAndCompute(clahe.apply(np.ascontiguousarray(gray[::-1])), flipped)
    if desc_a is None or desc_b is None:
        return None
    b = np.array([k.pt for k in keys_b], np.float64).reshape(-1, 2)
    # which mask a keypoint passed: the pixel OpenCV's mask filter reads, (int)(x + 0.5)
    rows = np.minimum((b[:, 1] + 0.5).astype(int), height - 1)
    on_water = mask[::-1][rows, np.minimum((b[:, 0] + 0.5).astype(int), width - 1)]
    b[:, 1] = height - 1 - b[:, 1]  # undo the flip: the reflection's pixels
    if len(keys_a) < 2 or on_water.sum() < 2:
        return None
    desc_b = desc_b.astype(np.float32)
    return ReflectionKeypoints(
        np.array([k.pt for k in keys_a], np.float64), desc_a.astype(np.float32),
        b[on_water], desc_b[on_water], width, b[~on_water], desc_b[~on_water],
    )  # fmt: skip


def reflection_correspondences(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    ratio: float = 0.8,
    column_band: float = 0.15,
    contrast_threshold: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """Matches between the dry part of ``image`` and its reflection in the water.

    Args:
        image: ``uint8 (H, W, 3)`` RGB (or ``(H, W)`` gray).
        mask: ``bool (H, W)`` water.
        ratio: Lowe's ratio test.
        column_band: a match's columns may differ by at most this fraction of ``W`` (the
            epipolar lines are near-vertical for the tilts a water photo has).
        contrast_threshold: SIFT's detection threshold (low: the reflection is dim).

    Returns:
        ``p (N, 2)``, ``q (N, 2)``: pixels ``(u, v)`` of the scene point and of its
        reflection, both in the photo's coordinates (``q`` below ``p``); the keypoints are
        :func:`reflection_keypoints`'.
    """
    keypoints = reflection_keypoints(image, mask, contrast_threshold=contrast_threshold)
    return _correspondences(keypoints, ratio, column_band)[:2]


def _correspondences(
    keypoints: ReflectionKeypoints | None, ratio: float = 0.8, column_band: float = 0.15
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`reflection_correspondences` of keypoints found already, and the distances
    ``(N, 2)`` of each dry keypoint's two nearest water keypoints (``None`` without any)."""
    if keypoints is None:
        return np.zeros((0, 2)), np.zeros((0, 2)), None
    a, b = keypoints.dry, keypoints.water
    two, dist = _two_nearest(keypoints.dry_descriptors, keypoints.water_descriptors)
    best = b[two[:, 0]]
    keep = (
        (dist[:, 0] < ratio * dist[:, 1])
        & (np.abs(a[:, 0] - best[:, 0]) < column_band * keypoints.width)
        & (best[:, 1] > a[:, 1])  # the reflection lies below its source
    )
    return a[keep], best[keep], dist


def _two_nearest(
    queries: np.ndarray, items: np.ndarray, chunk: int = 2048
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(N, 2)`` and L2 distances ``(N, 2)`` of the two nearest ``items`` (M >= 2
    rows) to each of the ``queries``, nearest first: the squared distances through one
    matrix product per ``chunk`` of queries (bounded memory for large photos)."""
    items = np.asarray(items, np.float32)
    norms = (items * items).sum(1)
    index = np.empty((len(queries), 2), np.int64)
    dist = np.empty((len(queries), 2), np.float64)
    for start in range(0, len(queries), chunk):
        q = np.asarray(queries[start : start + chunk], np.float32)
        d2 = (q * q).sum(1)[:, None] + norms[None, :] - 2.0 * (q @ items.T)
        two = np.argpartition(d2, 1, axis=1)[:, :2]
        pair = np.take_along_axis(d2, two, axis=1)
        order = np.argsort(pair, axis=1)
        index[start : start + chunk] = np.take_along_axis(two, order, 1)
        dist[start : start + chunk] = np.sqrt(np.maximum(np.take_along_axis(pair, order, 1), 0))
    return index, dist


def estimate_plane_normal(
    image: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    *,
    min_inliers: int = 4,
    threshold_px: float = 1.0,
    candidates: np.ndarray | None = None,
) -> PlaneEstimate:
    """The water-plane normal of one photo from its reflection (module docstring).

    Args:
        image: ``uint8 (H, W, 3)`` RGB; mask ``bool (H, W)`` water; ``K`` ``(3, 3)`` pixels.
        min_inliers: fewer agreeing correspondences give ``normal=None``.
        threshold_px: RANSAC inlier distance (pixels at the image's resolution).
        candidates: ``bool (H, W)`` land that may be missed water: the keypoints are kept
            in :attr:`PlaneEstimate.keypoints` with those of the candidates' flipped view
            (:mod:`reflectdepth.reflection_mask`); the normal is the same without them.
    """
    keypoints = reflection_keypoints(image, mask, candidates=candidates)
    p, q, dist = _correspondences(keypoints)
    kept = {} if candidates is None else {"keypoints": keypoints, "water_nearest": dist}
    if len(p) < min_inliers:
        return PlaneEstimate(None, len(p), 0, **kept)
    normal, inliers = normal_from_correspondences(p, q, K, threshold_px=threshold_px)
    count = int(inliers.sum())
    if count < min_inliers:
        return PlaneEstimate(None, len(p), count, **kept)
    return PlaneEstimate(normal, len(p), count, p[inliers], q[inliers], **kept)


# --------------------------------------------------------------------------------------------
# plausibility of a plane normal

# The limits below were checked on OUR synthetic data only: 200 scenes of
# `reflectdepth synth /tmp/plane_syn --num 200 --size 512x256 --seed 11`, the shipped model's
# predicted masks and pose-net normals, the reflection estimate of each (196 with one):
# 188 within 2 deg of the GT plane ("right"), 4 between 2 and 5 deg, 4 beyond 10 deg.

MAX_ROLL_DEG = 10.0
"""Largest plausible roll of the water's horizon, ``atan2(n_x, n_y)``, in degrees. A water
photo is taken level or nearly so: a horizon tilted by 10 deg is a spoilt photo, and boat or
drone gimbals hold a few degrees. Our generator rolls the camera by at most 3 deg
(``data/synth/scenes.py``), so the pose net never learnt more (its rolls on the 200 scenes:
-0.5..0 deg), and the right reflection estimates' roll is within 0.6 deg of the truth.
A 10 deg roll is 3x the generator's range plus far more than the estimator's error."""

MAX_ABOVE_HORIZON = 0.25
"""Largest fraction of the water mask allowed at or above a normal's horizon (rays that
never meet the plane, ``n·r ≤ 0``) — with a reference normal, beyond the fraction above the
reference's horizon. Real water lies wholly below the true horizon (0 % for every GT mask
under its GT plane), so this is the gross failure, a horizon through the water (a normal
pitched the wrong way: 51 % on our synthetic scenes). It is not the check for a few degrees
of error (the disagreement check is): a predicted mask's false positives on dry land lie
above every plausible horizon — on our scenes at most 1.3 % of the water above the GT
plane's horizon, but on a photo from another renderer a 3 % limit rejected right estimates
because the mask took a tree line for water (12 % above the reflection's horizon, 6 % above
the pose net's; findings §12)."""

MAX_DISAGREEMENT_DEG = 11.0
"""Largest angle in degrees between a reflection estimate and the pose network's normal.
Right estimates (< 2 deg from the GT) lie 0.2..8.5 deg from the pose net's normal (median
2.3, 95th percentile 4.6: the pose net's own error, up to 8.4 deg); wrong ones (> 5 deg)
13.5..24 deg; 11 is the middle of that gap (it rejects all 4 wrong estimates and none of
the 192 others)."""


@dataclasses.dataclass(frozen=True)
class PlaneCheck:
    """Result of :func:`check_plane_normal`.

    Attributes:
        roll_deg: roll of the plane's horizon, ``atan2(n_x, n_y)`` in degrees (positive:
            the horizon rises towards the right of the image).
        above_horizon: fraction of the water pixels at or above the horizon (``n·r ≤ 0``).
        disagreement_deg: angle to the reference normal in degrees (``None`` without one).
        reasons: why the normal is implausible, each starting with the failed check's name
            (``"roll"``, ``"horizon"``, ``"disagreement"``); empty when it passes.
    """

    roll_deg: float
    above_horizon: float
    disagreement_deg: float | None
    reasons: tuple[str, ...]

    @property
    def passed(self) -> bool:
        """No check failed."""
        return not self.reasons


def plane_roll_deg(normal: np.ndarray) -> float:
    """Roll of the horizon of the plane with normal ``(3,)`` (camera → water), degrees:
    ``atan2(n_x, n_y)``; for our generator's camera exactly its roll (``data/synth/camera.py``)."""
    return float(np.degrees(np.arctan2(normal[0], normal[1])))


def above_horizon_fraction(normal: np.ndarray, mask: np.ndarray, K: np.ndarray) -> float:
    """Fraction of the ``True`` pixels of ``mask`` ``bool (H, W)`` whose rays
    ``r = K⁻¹[u, v, 1]`` (``K`` ``(3, 3)`` pixels) never meet the plane: ``n·r ≤ 0``
    (0 for an empty mask)."""
    v, u = np.nonzero(np.asarray(mask, bool))
    if len(u) == 0:
        return 0.0
    g = np.linalg.inv(np.asarray(K, np.float64)).T @ np.asarray(normal, np.float64)
    return float(np.mean(g[0] * u + g[1] * v + g[2] <= 0.0))


def check_plane_normal(
    normal: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    reference: np.ndarray | None = None,
    *,
    max_roll_deg: float = MAX_ROLL_DEG,
    max_above_horizon: float = MAX_ABOVE_HORIZON,
    max_disagreement_deg: float = MAX_DISAGREEMENT_DEG,
) -> PlaneCheck:
    """Is ``normal`` a plausible water plane for this photo?

    Args:
        normal: ``(3,)`` candidate normal, camera frame (OpenCV), camera → water.
        mask: ``bool (H, W)`` the photo's water mask (predicted or given).
        K: ``(3, 3)`` intrinsics of the mask's resolution, pixels.
        reference: ``(3,)`` another estimate of the normal (the pose network's), or ``None``
            to skip the disagreement check; with one, the horizon check counts only the
            water above the candidate's horizon beyond that above the reference's.
        max_roll_deg, max_above_horizon, max_disagreement_deg: the limits
            (:data:`MAX_ROLL_DEG`, :data:`MAX_ABOVE_HORIZON`, :data:`MAX_DISAGREEMENT_DEG`).

    Returns:
        :class:`PlaneCheck` with the measured values and the failed checks' reasons.
    """
    normal = np.asarray(normal, np.float64)
    normal = normal / np.linalg.norm(normal)
    roll = plane_roll_deg(normal)
    above = above_horizon_fraction(normal, mask, K)
    reasons = []
    if abs(roll) > max_roll_deg:
        reasons.append(f"roll: the horizon is rolled {roll:.1f} deg (limit {max_roll_deg:g})")
    # With a reference, only the water the candidate puts above its horizon *beyond* what
    # the reference puts above its own counts: mask errors (sky or bright walls taken for
    # water, far above every plausible horizon) are not the candidate's fault.
    base = 0.0 if reference is None else above_horizon_fraction(reference, mask, K)
    if above - base > max_above_horizon:
        versus = "" if reference is None else f", {100 * base:.1f} % under the reference normal"
        reasons.append(
            f"horizon: {100 * above:.1f} % of the water pixels lie at or above the plane's "
            f"horizon{versus} (limit {100 * max_above_horizon:g} % more)"
        )
    angle = None
    if reference is not None:
        angle = normal_angle_deg(normal, np.asarray(reference, np.float64))
        if angle > max_disagreement_deg:
            reasons.append(
                f"disagreement: {angle:.1f} deg from the reference normal "
                f"(limit {max_disagreement_deg:g})"
            )
    return PlaneCheck(roll, above, angle, tuple(reasons))


# The pose net's normal as a prior of the reflection's (plane_refine.refine_normal, maximum a
# posteriori): its standard deviation per axis (deg) and the keypoints' noise (px), chosen on
# OUR scenes only (findings §19: sel_v1, sel_v2, pl_v2b under five inputs, 990 photos at
# 512x256, mean error against the GT plane 0.606 deg with the algebraic refit, 0.552 with
# the geometric one, 0.493 with this prior); None = the reflection's normal alone.
PRIOR_DEG: float | None = 3.0
PRIOR_NOISE_PX = 0.5


def choose_normal(
    estimate: PlaneEstimate, mask: np.ndarray, K: np.ndarray, network: np.ndarray
) -> tuple[np.ndarray | None, list[str], dict[str, Any] | None]:
    """Whether a photo takes the reflection's normal: ``(normal or None, check lines,
    rejected estimate or None)``. A normal that passes is fused with the pose net's
    (``network``) as a prior of :data:`PRIOR_DEG` where ``estimate`` keeps its inliers: the
    lines pin down the roll, the prior helps the pitch that near-level photos leave weak.

    ``estimate`` from :func:`estimate_plane_normal`; ``mask`` ``bool (H, W)``, ``K`` (3, 3)
    and the pose net's ``network`` normal (3,) for :func:`check_plane_normal`. ``None``
    means the pose net's normal is used: the lines say why (``"reflection unavailable:
    ..."`` or ``"reflection rejected: ..."``, :attr:`Prediction.plane_checks
    <reflectdepth.prediction.Prediction.plane_checks>`) and the rejected estimate is the
    record of :attr:`Prediction.rejected_normal <reflectdepth.prediction.Prediction>`.
    """
    if estimate.normal is None:
        why = f"{estimate.inliers} of {estimate.matches} reflection matches agree (need 4)"
        return None, [f"reflection unavailable: {why}"], None
    check = check_plane_normal(estimate.normal, mask, K, np.asarray(network, np.float64))
    if not check.passed:
        rejected = {
            "normal": [float(v) for v in estimate.normal],
            "reasons": list(check.reasons),
            "roll_deg": check.roll_deg,
            "above_horizon": check.above_horizon,
            "disagreement_deg": check.disagreement_deg,
        }
        return None, [f"reflection rejected: {r}" for r in check.reasons], rejected
    if PRIOR_DEG is None or estimate.p is None or estimate.q is None:
        return estimate.normal, [], None
    fused = refine_normal(
        estimate.normal, estimate.p, estimate.q, K, prior=np.asarray(network, np.float64),
        prior_deg=PRIOR_DEG, noise_px=PRIOR_NOISE_PX,
    )  # fmt: skip
    return fused, [], None
