"""The depth range of the dry region: how far apart, in log depth, the network puts near and far.

A depth network trained on our scenes can get the *order* of a foreign photo's depths right
and still spread them too wide: on photos from another renderer the regression of the true
log depth on the network's has a slope near 0.6 (our own scenes: 0.92-0.96; findings §16).
Median scaling, which every metric applies, cannot correct that; a power of the depth can,
``D' = m·(D/m)^b`` (``m`` the median), which scales the log depth about its median by ``b``.

The reflection measures ``b`` without labels: where the mirror stereo matched
(:mod:`reflectdepth.mirror_stereo`), the slope of ``ln D_stereo`` against ``ln D_network``
(least squares about the medians) is the photo's slope. One photo's estimate is noisy (the
stereo's mismatches, a narrow depth span), a folder's median over its photos is not:
``reflectdepth adapt`` measures it over the user's photos and trains the depth network
towards the prior's shape with that range (``AdaptConfig.prior_slope``).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

#: Matched dry pixels a photo needs for its slope to count.
MIN_SLOPE_PIXELS = 50
#: Photos with a slope a folder needs before its median replaces 1 (the prior's own range).
MIN_SLOPE_PHOTOS = 5
#: The folder slope is clipped to this range (a wider one means a failed measurement).
SLOPE_LIMITS = (0.3, 1.5)


def stereo_log_slope(
    depth: np.ndarray, stereo: np.ndarray, dry: np.ndarray
) -> tuple[float | None, int]:
    """The slope of ``ln stereo`` against ``ln depth`` on the dry pixels both have.

    Args:
        depth: ``(H, W)`` the network's depth (> 0 where defined; any unit).
        stereo: ``(H, W)`` the reflection's stereo depth, 0 = no match (any unit).
        dry: ``bool (H, W)`` the pixels to use (e.g. not water).

    Returns:
        ``(slope, pixels)``: ``Σ x·y / Σ x²`` with ``x``, ``y`` the two log depths minus
        their medians; ``None`` when fewer than :data:`MIN_SLOPE_PIXELS` pixels matched or
        the network's depths there do not vary.
    """
    valid = (np.asarray(stereo) > 0) & (np.asarray(depth) > 0) & np.asarray(dry, bool)
    pixels = int(valid.sum())
    if pixels < MIN_SLOPE_PIXELS:
        return None, pixels
    x = np.log(np.asarray(depth, np.float64)[valid])
    y = np.log(np.asarray(stereo, np.float64)[valid])
    x -= np.median(x)
    y -= np.median(y)
    xx = float(np.dot(x, x))
    if xx <= 1e-9 * pixels:
        return None, pixels
    return float(np.dot(x, y) / xx), pixels


def folder_slope(slopes: Iterable[float | None]) -> float | None:
    """The median of the photos' slopes (``None`` entries ignored), clipped to
    :data:`SLOPE_LIMITS`; ``None`` with fewer than :data:`MIN_SLOPE_PHOTOS` of them."""
    found = [float(s) for s in slopes if s is not None and np.isfinite(s)]
    if len(found) < MIN_SLOPE_PHOTOS:
        return None
    return float(np.clip(np.median(found), *SLOPE_LIMITS))


def photo_slopes(slopes: Iterable[float | None], folder: float, fraction: float) -> list[float]:
    """Each photo's slope moved ``fraction`` of the way from the ``folder`` slope to its
    own (``folder + fraction·(b − folder)``, clipped to :data:`SLOPE_LIMITS`); the folder
    slope for a photo without one (``None``). ``fraction`` 0 = the folder's for all."""
    out = []
    for b in slopes:
        if b is None or not np.isfinite(b):
            out.append(float(folder))
        else:
            out.append(float(np.clip(folder + fraction * (b - folder), *SLOPE_LIMITS)))
    return out


def with_log_slope(depth: np.ndarray, slope: float, where: np.ndarray | None = None) -> np.ndarray:
    """``m·(D/m)^slope`` on the pixels with ``depth > 0`` (``m`` the median over ``where &
    depth > 0``, all of them by default): the log depth scaled by ``slope`` about its
    median, the median kept. Other pixels keep their value. float32, the shape of ``depth``."""
    depth = np.asarray(depth, np.float32)
    positive = depth > 0
    chosen = positive if where is None else positive & np.asarray(where, bool)
    if not chosen.any():
        return depth.copy()
    log_d = np.log(depth[positive].astype(np.float64))
    log_m = float(np.median(log_d[chosen[positive]]))
    out = depth.copy()
    out[positive] = np.exp(log_m + slope * (log_d - log_m)).astype(np.float32)
    return out


__all__ = ["folder_slope", "photo_slopes", "stereo_log_slope", "with_log_slope"]
