"""Depth evidence where the land meets the water: the shoreline lies on the plane.

A dry surface that stands on the water touches it along its waterline: a quay wall's foot,
a bank, a boat's hull, a facade rising from a canal. There its depth is the water plane's,
``z = d / (n·r)`` (``r = K⁻¹[u, v, 1]ᵀ``, unit z), with no matching and no network. In the
image the waterline is where a dry pixel has water directly below it. So the dry pixels just
above the mask's upper edges are sparse depth observations in the plane's own unit, the same
kind of map as the reflection's stereo depth (:mod:`reflectdepth.mirror_stereo`), usable for
the level of the network's depth and for its local correction.

Where the rule does not hold: an edge that is not a contact (a bridge deck or foliage above
the water; there the dry surface is nearer than the plane, ``z = d·(h − c)/h`` for a
clearance ``c``), an edge of a wrong mask, and rays near the horizon, where a small error of
the normal changes the plane depth a lot (relative error ≈ normal error / depression angle;
rays within ``min_angle_deg`` of the horizon are left out). The medians and the smooth
correction that use the map are robust to a minority of such pixels.

The same geometry bounds every dry pixel below the horizon, not only the waterline's: its ray
reaches the dry surface before it reaches the water, so ``z ≤ d / (n·r)``
(:func:`plane_bound`; equal at a contact, less elsewhere).
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_ANGLE_DEG", "plane_bound", "shoreline_depth", "with_shoreline"]

MIN_ANGLE_DEG = 5.0
"""Smallest depression of a shoreline ray below the plane's horizon, in degrees. The plane
depth's relative error is about the normal's error over the depression: at 5 deg a 0.5 deg
error (the reflection plane's mean on our scenes, findings §19) is 10 %, a 3 deg error (the
pose net's, the fallback) 60 %. Chosen on our scenes against 2 deg (findings §23 (e): the
water's AbsRel 0.0720 → 0.0685 over 9 evaluations, the dry region's unchanged)."""


def shoreline_depth(
    water: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    distance: float = 1.0,
    *,
    gap: int = 1,
    min_angle_deg: float = MIN_ANGLE_DEG,
) -> np.ndarray:
    """The plane's depth at the shoreline pixels of a water mask.

    Args:
        water: ``bool (H, W)`` water mask.
        K: ``(3, 3)`` intrinsics in pixels.
        normal: ``(3,)`` the plane's normal (camera → water; normalised here).
        distance: the plane's distance ``d``; the depths are in its unit.
        gap: the observation sits on the dry pixel ``gap`` rows above the edge (every pixel
            from it down to the edge dry), away from the network depth's blend with the
            water's; the depth is the plane's at the edge's own dry pixel.
        min_angle_deg: rays less than this far below the plane's horizon are left out.

    Returns:
        ``float32 (H, W)``: the plane z-depth at the observation pixels, ``0`` elsewhere.
    """
    water = np.asarray(water, bool)
    h, w = water.shape
    out = np.zeros((h, w), np.float32)
    if h < gap + 2:
        return out
    dry = ~water
    # edge[v]: dry at v, water at v + 1, and dry from v - gap to v
    edge = dry[gap : h - 1] & water[gap + 1 :]
    for k in range(1, gap + 1):
        edge &= dry[gap - k : h - 1 - k]
    rows, cols = np.nonzero(edge)
    rows = rows + gap  # the edge's own dry pixel
    denom, usable = _plane_rays(K, normal, rows, cols, min_angle_deg)
    out[rows[usable] - gap, cols[usable]] = (distance / denom[usable]).astype(np.float32)
    return out


def _plane_rays(
    K: np.ndarray, normal: np.ndarray, rows: np.ndarray, cols: np.ndarray, min_angle_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """``n·r`` of the rays ``r = K⁻¹[u, v, 1]ᵀ`` (unit z; pixel_rays' closed form) of the
    pixels ``(rows, cols)``, and whether each ray is at least ``min_angle_deg`` below the
    plane's horizon."""
    K = np.asarray(K, np.float64)
    y = (rows - K[1, 2]) / K[1, 1]
    x = (cols - K[0, 2] - K[0, 1] * y) / K[0, 0]
    n = np.asarray(normal, np.float64).reshape(3)
    n = n / np.linalg.norm(n)
    denom = n[0] * x + n[1] * y + n[2]
    return denom, denom >= np.sin(np.radians(min_angle_deg)) * np.sqrt(x * x + y * y + 1.0)


def with_shoreline(stereo: np.ndarray, shore: np.ndarray) -> np.ndarray:
    """The sparse ``stereo`` depth (H, W; 0 = no match) with the ``shore`` depth (H, W, the
    same unit; :func:`shoreline_depth`) where it has no match."""
    return np.where(stereo > 0, stereo, shore)


def plane_bound(
    depth: np.ndarray,
    water: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    distance: float = 1.0,
    *,
    slack: float = 1.0,
    min_angle_deg: float = MIN_ANGLE_DEG,
) -> tuple[np.ndarray, int]:
    """The dry depth limited to the water plane's along each ray below the horizon.

    Args:
        depth: ``(H, W)`` z-depth in the unit of ``distance`` (``<= 0``: none, kept).
        water: ``bool (H, W)`` water mask (its pixels are kept).
        K: ``(3, 3)`` intrinsics in pixels.
        normal: ``(3,)`` the plane's normal (camera → water; normalised here).
        distance: the plane's distance ``d``.
        slack: the limit is ``slack`` times the plane's depth.
        min_angle_deg: rays less than this far below the plane's horizon are left as they
            are (there a small error of the normal moves the plane's depth a lot).

    Returns:
        ``float32 (H, W)``: ``depth`` with each dry pixel's value at most ``slack·d / (n·r)``,
        and how many pixels that moved.
    """
    depth = np.asarray(depth, np.float32)
    rows, cols = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]].astype(np.float64)
    denom, usable = _plane_rays(K, normal, rows, cols, min_angle_deg)
    usable &= ~np.asarray(water, bool)
    bound = np.where(usable, slack * distance / np.maximum(denom, 1e-12), np.inf)
    moved = usable & (depth > bound) & (depth > 0)
    return np.where(moved, bound, depth).astype(np.float32), int(moved.sum())
