"""Water the mask missed, found by its reflection: SIFT matches that land on "land".

A calm canal mirrors its facades so clearly that the segmentation can take the reflection for
the buildings themselves (docs/self_supervision_findings.md §20, §27). The reflection's plane
is found from exactly such mirror pairs (:mod:`reflectdepth.reflection_plane`: keypoints of
the dry part matched to the water's, seen flipped upside down). Here the flipped view is also
searched on *candidate* land — land pixels below the water's top in their column whose water
probability is at least :data:`GROW_LOW` (:func:`fill_candidates`) — and a dry keypoint whose
best match (Lowe's ratio test against the water's and the candidates' keypoints together)
lies on a candidate, below it, in its column band, below the plane's horizon and within
``offset_px`` of its epipolar line through the chosen plane's epipole ``K·n``, is a
**seed**: a point the mirror geometry says is a reflection. Each seed's connected region
(8-neighbours) of candidates below the horizon becomes water.

No network and no training: the photo, its mask and probability, ``K`` and the normal. The
keypoints are the plane's own (one SIFT detection over water and candidates: the water's
keypoints, and so the plane, are unchanged), so the cost is the candidates' descriptors and
their match.

Conventions (DESIGN.md §2): pixels ``(u, v)``, ``n`` unit camera → water; a pixel is below
the horizon when its ray meets the plane, ``n·K⁻¹(u, v, 1) > 0``.
"""

from __future__ import annotations

import cv2
import numpy as np

from reflectdepth.reflection_plane import PlaneEstimate, _offsets, _two_nearest

MIN_COMPONENT_FRACTION = 0.002
"""Water components smaller than this fraction of the photo do not set the water's top."""
HORIZON_MARGIN_DEG = 0.5
"""Seeds and their regions lie at least this far below the plane's horizon (degrees)."""
GROW_LOW = 0.2
"""Lowest water probability a seed's region grows through: the lowest limit whose added
pixels are >= 99 % water on our labelled scenes (0.1: 98.9 %, 0.2: 99.6 %), and the water
probability at the seeds of a folder of photos we did not make is 0.2-0.5 (findings §27)."""


def water_top(mask: np.ndarray) -> np.ndarray:
    """``int (W,)``: each column's first row of water in ``mask`` ``bool (H, W)``, counting
    only water components (8-connected) of at least :data:`MIN_COMPONENT_FRACTION` of the
    photo; ``H`` where a column has none."""
    mask = np.asarray(mask, bool)
    height, width = mask.shape
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8
    )
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= MIN_COMPONENT_FRACTION * height * width
    big = keep[labels]
    return np.where(big.any(0), big.argmax(0), height)


def candidate_land(mask: np.ndarray) -> np.ndarray:
    """``bool (H, W)``: land pixels of ``mask`` below the water's top in their column (where
    missed water can be; the horizon is applied once the plane is known)."""
    mask = np.asarray(mask, bool)
    return ~mask & (np.arange(mask.shape[0])[:, None] > water_top(mask)[None, :])


def below_horizon(
    K: np.ndarray,
    normal: np.ndarray,
    shape: tuple[int, int],
    margin_deg: float = HORIZON_MARGIN_DEG,
) -> np.ndarray:
    """``bool (H, W)``: pixels whose ray meets the plane of ``normal`` (3,) at least
    ``margin_deg`` below its horizon (``n·r > sin(margin) |n| |r|``), ``K`` (3, 3)."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return _below_horizon_at(K, normal, u.ravel(), v.ravel(), margin_deg).reshape(shape)


def _pixel_rays_at(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``K⁻¹ [u, v, 1]ᵀ`` ``(3, N)`` float64 of the pixels ``u``, ``v`` (N,)."""
    pixels = np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    return np.linalg.solve(np.asarray(K, np.float64), pixels)


def _below_horizon_at(
    K: np.ndarray, normal: np.ndarray, u: np.ndarray, v: np.ndarray, margin_deg: float
) -> np.ndarray:
    """:func:`below_horizon` at the pixels ``(u, v)`` (int arrays of one shape) only."""
    rays = _pixel_rays_at(K, u, v)  # (3, N)
    n = np.asarray(normal, np.float64)
    limit = np.sin(np.radians(margin_deg)) * np.linalg.norm(n) * np.linalg.norm(rays, axis=0)
    return n @ rays > limit


def fill_candidates(mask: np.ndarray, prob: np.ndarray, low: float = GROW_LOW) -> np.ndarray:
    """``bool (H, W)``: the land :func:`fill_missed_water` may take for water (before the
    plane's horizon is known): :func:`candidate_land` whose water probability ``prob``
    ``float (H, W)`` is at least ``low`` (a seed elsewhere could grow no region)."""
    return candidate_land(mask) & (np.asarray(prob) >= low)


def reflection_seeds(
    estimate: PlaneEstimate,
    K: np.ndarray,
    normal: np.ndarray,
    candidates: np.ndarray,
    *,
    ratio: float = 0.8,
    column_band: float = 0.15,
    offset_px: float = 1.0,
) -> np.ndarray:
    """``int (S, 2)`` pixels ``(u, v)`` of the seeds (module docstring) on ``candidates``
    ``bool (H, W)`` (below the horizon already) from the keypoints ``estimate`` kept
    (:func:`~reflectdepth.reflection_plane.estimate_plane_normal` given candidates). The
    ratio test runs against the water's and the candidates' keypoints together: the
    plane's two nearest water distances merged with the two nearest candidates'."""
    keys = estimate.keypoints
    if keys is None or len(keys.candidates) == 0 or estimate.water_nearest is None:
        return np.zeros((0, 2), int)
    if len(keys.candidates) == 1:
        one = ((keys.candidate_descriptors - keys.dry_descriptors) ** 2).sum(1) ** 0.5
        near, dist = np.zeros((len(one), 1), int), np.stack([one, np.full_like(one, np.inf)], 1)
    else:
        near, dist = _two_nearest(keys.dry_descriptors, keys.candidate_descriptors)
    water = estimate.water_nearest
    second = np.minimum(water[:, 0], dist[:, 1])
    a, q = keys.dry, keys.candidates[near[:, 0]]
    keep = (
        (dist[:, 0] < water[:, 0])
        & (dist[:, 0] < ratio * second)
        & (np.abs(a[:, 0] - q[:, 0]) < column_band * keys.width)
        & (q[:, 1] > a[:, 1])
        & (_offsets(np.asarray(K, np.float64) @ np.asarray(normal, np.float64), a, q) < offset_px)
    )
    h, w = candidates.shape
    px = np.clip(np.round(q[keep]).astype(int), 0, [w - 1, h - 1])
    return px[candidates[px[:, 1], px[:, 0]]]


def fill_missed_water(
    estimate: PlaneEstimate | None,
    mask: np.ndarray,
    prob: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    *,
    low: float = GROW_LOW,
    candidates: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """``(mask bool (H, W), pixels added)``: ``mask`` with the regions of its reflection's
    seeds (module docstring) made water. ``estimate`` is the plane's, found with
    :func:`fill_candidates` as its ``candidates`` (pass them again to save their
    computation); ``prob`` ``float (H, W)`` the water probability at the mask's size;
    ``normal`` (3,) the plane's chosen normal. No estimate or no kept keypoints leave
    ``mask`` as it is."""
    mask = np.asarray(mask, bool)
    if estimate is None or estimate.keypoints is None:
        return mask, 0
    region = fill_candidates(mask, prob, low) if candidates is None else candidates.copy()
    v, u = np.nonzero(region)
    region[v, u] = _below_horizon_at(K, normal, u, v, HORIZON_MARGIN_DEG)
    seeds = reflection_seeds(estimate, K, normal, region)
    if len(seeds) == 0:
        return mask, 0
    _, labels = cv2.connectedComponents(region.astype(np.uint8), connectivity=8)
    hit = np.unique(labels[seeds[:, 1], seeds[:, 0]])
    added = np.isin(labels, hit[hit > 0])
    return mask | added, int(added.sum())
