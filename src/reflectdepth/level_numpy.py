"""The photometric level of one photo in NumPy: :mod:`reflectdepth.reflection_level` without torch.

The torch-free runtime (:class:`~reflectdepth.lean.LeanPredictor`) gives a photo whose
reflection plane falls back to the pose net the photometric level, a plane sweep through
the mirror pose (:func:`reflectdepth.reflection_level.photometric_level`). Importing torch
for that one step cost 1.5–3 s (a single such photo took 2.9 s against 0.8 s for the
others). This module repeats the sweep's operations for one image in NumPy, in the same
order and in float32:

* the image area-downscaled (torch's ``interpolate(mode="area")``, i.e. adaptive average
  pooling), the mask kept where more than half of a cell is water,
  ``K`` scaled by :func:`~reflectdepth.intrinsics.scale_K`;
* the reflection warp of :func:`reflectdepth.warp.reflection_warp` for every level as a
  constant depth: back-projection, mirror pose ``R = F(I − 2nnᵀ)``, ``t = 2dFn``
  (:func:`reflectdepth.geometry.mirror_pose`), projection with ``z`` clamped to
  :data:`~reflectdepth.constants.Z_EPS`, the flipped row ``v = 2cy − v'``, bilinear sampling
  with border padding (``grid_sample``'s, at integer pixel centres) and the same validity
  tests, and the z-buffer of :func:`reflectdepth.warp.reflection_visibility` when
  ``occlusion``;
* the photometric error of :func:`reflectdepth.losses.photometric_error` (PASSIM + SmoothL1,
  SSIM + L1 or L1; box or Gaussian window, reflection padding, the per-image mean shift);
* the far-depth cap, the truncated cost, the winners, the support and the level (the median
  in log depth, torch's lower median), and the factor of
  :func:`reflectdepth.reflection_level.level_factors`.

The results equal the torch sweep's to float rounding (``tests/test_level_numpy.py``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from reflectdepth.constants import (
    AUTO_PE_CAP_FALLBACK,
    DEFAULT_SIGMA,
    LEVEL_DOWNSCALE,
    LEVEL_HYPOTHESES,
    LEVEL_RANGE,
    PASSIM_EPS,
    PHOTOMETRIC_VARIANTS,
    SQRT_EPS,
    Z_EPS,
)
from reflectdepth.intrinsics import pixel_rays, scale_K

_INSIDE_SLACK = 1e-3  # reflectdepth.warp's: samples this far outside the image still count
_FLIP = np.array([1.0, -1.0, 1.0], np.float32)  # F = diag(1, -1, 1)


class Level(NamedTuple):
    """Result of :func:`photometric_level` for one image."""

    level: float  # depth units of the pose's plane distance 1
    support: np.ndarray  # (h, w) bool at the sweep's resolution: the pixels it used
    fallback: bool  # no supported pixel: the lowest mean cost was taken


def level_grid(low: float, high: float, count: int) -> np.ndarray:
    """``count`` log-spaced depths from ``low`` to ``high`` -> ``(count,)`` float32; the torch
    sweep takes the same grid (:func:`reflectdepth.reflection_level.level_grid`)."""
    if not (0.0 < low < high and math.isfinite(high)) or count < 2:
        raise ValueError(
            f"level grid needs 0 < low < high and count >= 2, got {low}, {high}, {count}"
        )
    return np.logspace(math.log10(low), math.log10(high), count, dtype=np.float64).astype(
        np.float32
    )


def sweep_options(config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Keyword arguments of :func:`photometric_level` from a depth training configuration
    (``DepthConfig`` keys, e.g. an export's ``train_config``): ``level_range``,
    ``level_hypotheses``, ``level_downscale``, ``pe_cap`` (a number is the cap, anything else
    the far-depth cap), ``loss``, ``alpha``, ``kernel``, ``gaussian``, ``occlusion``; absent
    keys keep the defaults. :func:`reflectdepth.reflection_level.sweep_options` is this with
    the grid as a tensor."""
    config = dict(config or {})
    low, high = config.get("level_range", LEVEL_RANGE)
    cap = config.get("pe_cap")
    options: dict[str, Any] = {
        "levels": level_grid(low, high, int(config.get("level_hypotheses", LEVEL_HYPOTHESES))),
        "pe_cap": cap if isinstance(cap, (int, float)) else None,
        "downscale": int(config.get("level_downscale", LEVEL_DOWNSCALE)),
    }
    for key in ("loss", "alpha", "kernel", "gaussian", "occlusion"):
        if key in config:
            options[key] = config[key]
    return options


def area_resize(x: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(C, H, W)`` -> ``(C, height, width)``: torch's ``interpolate(mode="area")`` (each
    output cell the mean of input rows ``floor(i·H/h) .. ceil((i+1)·H/h) − 1``, columns
    likewise), through cumulative sums in float64."""

    def bounds(size: int, out: int) -> tuple[np.ndarray, np.ndarray]:
        i = np.arange(out)
        return (i * size) // out, -((-(i + 1) * size) // out)

    c, h, w = x.shape
    (r0, r1), (c0, c1) = bounds(h, height), bounds(w, width)
    s = np.zeros((c, h + 1, w + 1), np.float64)
    s[:, 1:, 1:] = x.astype(np.float64).cumsum(1).cumsum(2)
    total = s[:, r1][:, :, c1] - s[:, r0][:, :, c1] - s[:, r1][:, :, c0] + s[:, r0][:, :, c0]
    area = (r1 - r0)[:, None] * (c1 - c0)[None, :]
    return (total / area).astype(np.float32)


def mirror_pose(normal: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """``R`` (3, 3), ``t`` (3,) float32 of :func:`reflectdepth.geometry.mirror_pose`."""
    n = np.asarray(normal, np.float32).reshape(3)
    R = _FLIP[:, None] * (np.eye(3, dtype=np.float32) - 2.0 * n[:, None] * n[None, :])
    return R.astype(np.float32), (2.0 * np.float32(distance) * _FLIP * n).astype(np.float32)


def _sample_border(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(C, *u.shape)`` of ``image`` ``(C, H, W)`` at pixel ``(u, v)``,
    coordinates clamped to the image (``grid_sample``'s border padding)."""
    c, h, w = image.shape
    u = np.clip(np.nan_to_num(u, nan=0.0), 0.0, w - 1)  # NaN: an invalid sample anyway
    v = np.clip(np.nan_to_num(v, nan=0.0), 0.0, h - 1)
    u0, v0 = np.floor(u), np.floor(v)
    fu, fv = (u - u0).astype(np.float32)[..., None], (v - v0).astype(np.float32)[..., None]
    u0, v0 = u0.astype(np.intp), v0.astype(np.intp)
    du, dv = (u0 < w - 1).astype(np.intp), (v0 < h - 1).astype(np.intp) * w
    flat = np.ascontiguousarray(image.reshape(c, -1).T)  # (H·W, C): one gather per corner
    i00 = v0 * w + u0
    top = flat[i00] * (1 - fu) + flat[i00 + du] * fu
    bottom = flat[i00 + dv] * (1 - fu) + flat[i00 + dv + du] * fu
    out = top * (1 - fv) + bottom * fv
    return np.moveaxis(out, -1, 0).astype(np.float32)


def _visible(
    u: np.ndarray, v: np.ndarray, z: np.ndarray, cand: np.ndarray, tol: float
) -> np.ndarray:
    """The z-buffer test of :func:`reflectdepth.warp.reflection_visibility` on ``(L, H, W)``
    sample locations, virtual depths and candidates -> ``(L, H, W)`` bool."""
    n, h, w = z.shape
    z = np.where(cand, z, np.float32(np.inf)).reshape(n, -1)
    u = np.clip(np.nan_to_num(u, nan=-1.0), -2.0, w + 1.0).reshape(n, -1)
    v = np.clip(np.nan_to_num(v, nan=-1.0), -2.0, h + 1.0).reshape(n, -1)
    base = np.arange(n)[:, None] * (h * w)
    buffer = np.full(n * h * w, np.inf, np.float32)
    u0, v0 = np.floor(u), np.floor(v)
    for du in (0.0, 1.0):
        for dv in (0.0, 1.0):
            uu, vv = u0 + du, v0 + dv
            inside = (uu >= 0) & (uu <= w - 1) & (vv >= 0) & (vv <= h - 1) & np.isfinite(z)
            index = base + np.clip(vv, 0, h - 1).astype(np.intp) * w
            index = index + np.clip(uu, 0, w - 1).astype(np.intp)
            np.minimum.at(buffer, index[inside], z[inside])
    ur = np.clip(np.round(u), 0, w - 1).astype(np.intp)
    vr = np.clip(np.round(v), 0, h - 1).astype(np.intp)
    nearest = buffer[base + vr * w + ur]
    return (np.isfinite(z) & (z * np.float32(1.0 - tol) <= nearest)).reshape(n, h, w)


def reflection_warp(
    image: np.ndarray,
    depths: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    water: np.ndarray,
    occlusion: bool = False,
    occlusion_tol: float = 0.03,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reflectdepth.warp.reflection_warp` of one image with each of ``depths`` as a
    constant depth.

    Args:
        image: ``(C, H, W)`` float32; water: ``(H, W)`` bool.
        depths: ``(L,)`` depth units; K ``(3, 3)`` pixels; R, t: ``(3, 3)``, ``(3,)``.

    Returns:
        ``warped`` ``(L, C, H, W)`` (0 where invalid), ``valid`` ``(L, H, W)`` bool.
    """
    _, h, w = image.shape
    K = np.asarray(K, np.float32)
    rays = pixel_rays(K, h, w, np.float32).reshape(3, -1)
    d = np.asarray(depths, np.float32).reshape(-1, 1, 1)
    points_v = R.astype(np.float32) @ (rays[None] * d) + t.astype(np.float32)[None, :, None]
    p = K @ points_v  # (L, 3, N)
    z = p[:, 2]
    uv = p[:, :2] / np.maximum(z, np.float32(Z_EPS))[:, None]
    u = uv[:, 0]
    v = np.float32(2.0) * K[1, 2] - uv[:, 1]
    stack = np.concatenate([image, water[None].astype(np.float32)]).astype(np.float32)
    sampled = _sample_border(stack, u, v)  # (C + 1, L, N)
    slack = _INSIDE_SLACK
    valid = (
        (u >= -slack)
        & (u <= w - 1 + slack)
        & (v >= -slack)
        & (v <= h - 1 + slack)
        & (z > Z_EPS)
        & (d[:, :, 0] > 0)
        & (sampled[-1] > 0.5)
    )
    shape = (len(d), h, w)
    if occlusion:
        valid = valid & ~water.reshape(1, -1)
        valid = valid & _visible(
            u.reshape(shape), v.reshape(shape), z.reshape(shape), valid.reshape(shape),
            occlusion_tol,
        ).reshape(valid.shape)  # fmt: skip
    warped = sampled[:-1].transpose(1, 0, 2) * valid[:, None]
    return warped.reshape(len(d), -1, h, w), valid.reshape(shape)


def window_1d(kernel_size: int, gaussian: bool = False, sigma: float | None = None) -> np.ndarray:
    """:func:`reflectdepth.losses.window_1d` in NumPy ``(kernel_size,)`` float32."""
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1:
        raise ValueError(f"kernel_size must be an odd integer >= 1, got {kernel_size!r}")
    if kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be an odd integer >= 1, got {kernel_size}")
    if not gaussian:
        return np.full(kernel_size, 1.0 / kernel_size, np.float32)
    sigma = DEFAULT_SIGMA if sigma is None else float(sigma)
    offsets = np.arange(kernel_size, dtype=np.float64) - kernel_size // 2
    weights = np.exp(-(offsets**2) / (2.0 * sigma**2))
    return (weights / weights.sum()).astype(np.float32)


def _filter(x: np.ndarray, win: np.ndarray) -> np.ndarray:
    """Separable filter of ``(..., H, W)`` with reflection padding (``'reflect'``: the edge
    not repeated), horizontal pass first, as :func:`reflectdepth.losses.local_moments`."""
    r = len(win) // 2
    pad = [(0, 0)] * (x.ndim - 2) + [(r, r), (r, r)]
    x = np.pad(x, pad, mode="reflect")
    h, w = x.shape[-2] - 2 * r, x.shape[-1] - 2 * r
    across = sum(win[k] * x[..., :, k : k + w] for k in range(len(win)))
    return sum(win[k] * across[..., k : k + h, :] for k in range(len(win)))


def _statistics(
    x: np.ndarray, y: np.ndarray, kernel: int, gaussian: bool
) -> tuple[np.ndarray, ...]:
    """``(μx, μy, σx², σy², σxy)`` of ``(N, C, H, W)`` pairs with the per-image, per-channel
    mean shift of :func:`reflectdepth.losses._local_statistics`."""
    shift_x = x.mean(axis=(2, 3), keepdims=True, dtype=np.float32)
    shift_y = y.mean(axis=(2, 3), keepdims=True, dtype=np.float32)
    x, y = x - shift_x, y - shift_y
    moments = _filter(np.stack([x, y, x * x, y * y, x * y]), window_1d(kernel, gaussian))
    mu_x, mu_y, e_xx, e_yy, e_xy = moments
    var_x = np.maximum(e_xx - mu_x * mu_x, 0.0)
    var_y = np.maximum(e_yy - mu_y * mu_y, 0.0)
    cov = e_xy - mu_x * mu_y
    return mu_x + shift_x, mu_y + shift_y, var_x, var_y, cov


def photometric_error(
    target: np.ndarray,
    pred: np.ndarray,
    variant: str = "passim+l1",
    alpha: float = 0.75,
    kernel_size: int = 5,
    gaussian: bool = False,
) -> np.ndarray:
    """:func:`reflectdepth.losses.photometric_error` (SmoothL1's β = 1) of ``(N, C, H, W)``
    float32 pairs -> ``(N, H, W)``, the channel mean."""
    if variant not in PHOTOMETRIC_VARIANTS:
        valid = ", ".join(PHOTOMETRIC_VARIANTS)
        raise ValueError(f"unknown photometric variant {variant!r}; valid: {valid}")
    diff = np.abs(target - pred)
    if variant == "l1":
        return diff.mean(axis=1)
    mu_x, mu_y, var_x, var_y, cov = _statistics(target, pred, kernel_size, gaussian)
    if variant == "ssim+l1":
        c1, c2 = 0.01**2, 0.03**2
        num = (2.0 * mu_x * mu_y + c1) * (2.0 * cov + c2)
        den = (mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)
        error = alpha / 2.0 * (1.0 - num / den) + (1.0 - alpha) * diff
    else:
        bound = var_x * mu_y * mu_y + var_y * mu_x * mu_x
        num = np.minimum(np.maximum(2.0 * mu_x * mu_y * cov, -bound), bound)
        score = (num + PASSIM_EPS) / (bound + PASSIM_EPS)
        structure = np.sqrt(np.maximum(1.0 - score, SQRT_EPS))
        smooth = np.where(diff < 1.0, 0.5 * diff * diff, diff - 0.5)
        error = alpha / 2.0 * structure + (1.0 - alpha) * smooth
    return error.astype(np.float32).mean(axis=1)


def _lower_median(values: np.ndarray) -> float:
    """torch's ``median()``: the lower of the two middle values."""
    return float(np.partition(values, (len(values) - 1) // 2)[(len(values) - 1) // 2])


def photometric_level(
    image: np.ndarray,
    water: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    levels: np.ndarray,
    pe_cap: float | None = None,
    downscale: int = LEVEL_DOWNSCALE,
    loss: str = "passim+l1",
    alpha: float = 0.75,
    kernel: int = 5,
    gaussian: bool = False,
    occlusion: bool = True,
) -> Level:
    """:func:`reflectdepth.reflection_level.photometric_level` of one image through the
    mirror pose of the plane ``normal`` at distance 1.

    Args:
        image: ``(3, H, W)`` float32 in [0, 1]; water: ``(H, W)`` bool; K: ``(3, 3)`` pixels.
        normal: ``(3,)`` unit plane normal; levels: ``(L,)`` increasing depths
            (:func:`level_grid`); the rest as the torch sweep's.
    """
    if downscale < 1:
        raise ValueError(f"downscale must be >= 1, got {downscale}")
    image = np.asarray(image, np.float32)
    mask = np.asarray(water, bool)
    K = np.asarray(K, np.float32)
    if downscale > 1:
        h, w = image.shape[-2] // downscale, image.shape[-1] // downscale
        sx, sy = w / image.shape[-1], h / image.shape[-2]
        image = area_resize(image, h, w)
        mask = area_resize(mask[None].astype(np.float32), h, w)[0] > 0.5
        K = scale_K(K, sx, sy).astype(np.float32)
    levels = np.asarray(levels, np.float32)
    R, t = mirror_pose(normal, 1.0)
    keep = (~mask).astype(np.float32)
    target = (image * keep)[None]
    if pe_cap is None:
        warped, valid = reflection_warp(image, levels[-1:], K, R, t, mask)
        pe = photometric_error(target, warped * keep, loss, alpha, kernel, gaussian)[0]
        sel = valid[0] & ~mask
        cap = np.float32(_lower_median(pe[sel]) if sel.any() else AUTO_PE_CAP_FALLBACK)
    else:
        cap = np.float32(pe_cap)
    warped, valid = reflection_warp(image, levels, K, R, t, mask, occlusion=occlusion)
    target = np.broadcast_to(target, warped.shape)
    pe = photometric_error(target, warped * keep, loss, alpha, kernel, gaussian)
    cost = np.where(valid, np.minimum(pe, cap), cap)  # (L, h, w)
    arg = cost.argmin(axis=0)
    low = np.take_along_axis(cost, arg[None], 0)[0]
    winner = levels[arg]
    support = ~mask & (low < cap) & (winner < 0.5 * levels[-1])
    if support.any():
        return Level(float(np.exp(_lower_median(np.log(winner[support])))), support, False)
    dry = ~mask
    mean_cost = cost[:, dry].mean(axis=1) if dry.any() else cost.mean(axis=(1, 2))
    return Level(float(levels[int(mean_cost.argmin())]), support, True)


def level_factor(
    depth: np.ndarray,
    water: np.ndarray,
    level: float,
    support: np.ndarray | None,
    min_depth: float = 1e-3,
) -> float:
    """:func:`reflectdepth.reflection_level.level_factors` of one image: ``exp(ln level −
    mean log depth)`` over the non-water pixels of ``depth`` ``(H, W)`` in ``support``
    (``(h, w)`` bool, nearest-upsampled; ``None`` or an empty overlap: all non-water)."""
    weights = (~np.asarray(water, bool)).astype(np.float32)
    if support is not None:
        h, w = depth.shape
        rows = (np.arange(h) * support.shape[0]) // h
        cols = (np.arange(w) * support.shape[1]) // w
        up = support[rows][:, cols].astype(np.float32)
        if (weights * up).sum() > 0:
            weights = weights * up
    log_depth = np.log(np.maximum(depth.astype(np.float32), np.float32(min_depth)))
    mean_log = (log_depth * weights).sum(dtype=np.float32) / max(weights.sum(), 1.0)
    return float(np.exp(np.float32(np.log(np.float32(level))) - np.float32(mean_log)))
