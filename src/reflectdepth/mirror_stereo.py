"""Dense depth of the dry pixels from the reflection: classical stereo between a photo and
its mirror image, rectified with the water plane.

The flipped photo is a pinhole image taken by the virtual camera ``X_v = R_v·X + t_v``
(``R_v = F(I − 2nnᵀ)``, ``t_v = 2d·F·n``, DESIGN.md §2), whose centre ``2d·n`` lies on the
water normal through the real one. Rotating both cameras to a common frame whose y axis is
``n`` (the rectifying rotation ``R_rect``; the virtual camera's is ``R_rect·R_vᵀ``) makes the
pair a *vertical* stereo rig with baseline ``2d``: a scene point at rectified depth ``z_r``
appears ``disparity = 2d·fy / z_r`` rows lower in the rectified real view than in the
rectified virtual one. OpenCV's semi-global matcher (which searches along rows) runs on the
transposed pair; a match counts only where its real pixel is dry, its virtual pixel shows
water, and the left-right check agrees. Depth is z-depth of the photo's own camera, in the
units of ``d`` (camera heights for ``d = 1``); ``0`` where there is no trusted match.

No labels and no network: the photo, its water mask, ``K`` and a plane normal (e.g. from
:func:`reflectdepth.reflection_plane.estimate_plane_normal`). Where the reflection shows a
dry pixel, this is the most direct depth evidence the photo holds; it is what
``reflectdepth adapt`` distils into the depth network.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = [
    "FUSE_CONFIDENCE",
    "FUSE_SIGMA_FRACTION",
    "StereoDepth",
    "mirror_stereo_depth",
    "rectifying_rotation",
    "stereo_correction",
    "stereo_level_factor",
]

FUSE_SIGMA_FRACTION = 1 / 64
""":func:`stereo_correction`'s reach: Gaussian sigma as a fraction of the image width
(8 px at 512 wide). Chosen on 116 synthetic scenes (BENCHMARKS.md, "Stereo fusion")."""
FUSE_CONFIDENCE = 0.3
""":func:`stereo_correction`'s ``k``: the local share of matched pixels at which the
correction reaches half its strength (chosen with ``FUSE_SIGMA_FRACTION``)."""

SGBM_MODES = {
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
}
SGBM_MODE = "3way"
""":func:`mirror_stereo_depth`'s default SGBM mode: OpenCV's three-way, multi-threaded
variant of semi-global matching. Chosen on 120 held-out synthetic scenes (60 each of
generators 1 and 2, ``reflectdepth synth --seed 7``) with the shipped model's defaults:
``evaluate`` AbsRel non-reflective 0.1199 / 0.1448 and water 0.0498 / 0.0938 against the full
eight-path ``"hh"`` mode's 0.1194 / 0.1453 and 0.0502 / 0.0945, at a seventh of its time
(47 against 323 ms for a 512×512 pair with 256 disparities on two cores; BENCHMARKS.md)."""


@dataclasses.dataclass
class StereoDepth:
    """Result of :func:`mirror_stereo_depth`.

    Attributes:
        depth: ``float32 (H, W)`` z-depth in units of the plane distance; 0 = no match.
        coverage: fraction of the dry pixels with a depth.
    """

    depth: np.ndarray
    coverage: float


def rectifying_rotation(normal: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation whose rows are the rectified axes in camera coordinates.

    y' = ``normal`` (camera → water), z' = the optical axis made orthogonal to it, x' = y' × z'
    (right-handed). ``X_rect = R_rect @ X``.
    """
    y = np.asarray(normal, np.float64)
    y = y / np.linalg.norm(y)
    z = np.array([0.0, 0.0, 1.0]) - y[2] * y
    z = z / np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z])


def _remap_maps(K: np.ndarray, rotation: np.ndarray, height: int, width: int) -> np.ndarray:
    """Source pixel ``(H, W, 2)`` float32 of each rectified pixel, for the camera whose
    rectified frame is ``rotation @ camera frame`` (same ``K``); ``-1e6`` where the
    rectified ray points behind the camera.

    OpenCV's ``initUndistortRectifyMap`` computes the same map (without distortion) ten
    times faster: equal to 1e-14 px, and the stereo depth of 260 scenes bit-identical
    (``mirror_stereo_depth`` with their GT planes and masks: 220 of our 512x256 scenes and
    the 40 of the foreign ``dev/``).
    It cannot mark rays behind the camera, so it is used when none is: the ray's depth is
    affine in the pixel, so positive at the four corners means positive everywhere.
    Otherwise :func:`_remap_maps_numpy`."""
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1],
                        [width - 1, height - 1, 1]], np.float64)  # fmt: skip
    if ((corners @ np.linalg.inv(K).T @ rotation)[:, 2] > 0).all():
        maps = cv2.initUndistortRectifyMap(K, None, rotation, K, (width, height), cv2.CV_32FC1)
        return np.stack(maps, -1)
    return _remap_maps_numpy(K, rotation, height, width)


def _remap_maps_numpy(K: np.ndarray, rotation: np.ndarray, height: int, width: int) -> np.ndarray:
    """:func:`_remap_maps` in NumPy, rays behind the camera marked ``-1e6``."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # rectified rays
    src = pix @ rotation @ K.T  # K · rotationᵀ · ray, row-vector form
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = src[..., :2] / src[..., 2:3]
    uv[~(src[..., 2] > 0)] = -1e6
    return uv.astype(np.float32)


@dataclasses.dataclass
class _Matches:
    """The rectified matches of :func:`_match`: ``disp`` (H, W) rectified disparity (pixels)
    of each rectified real pixel, ``good`` (H, W) the trusted ones, ``virt_map`` (H, W, 2)
    the photo pixel each rectified virtual pixel samples, ``r_rect`` the rectifying rotation."""

    disp: np.ndarray
    good: np.ndarray
    virt_map: np.ndarray
    r_rect: np.ndarray


def _match(
    gray: np.ndarray,
    dry: np.ndarray,
    water: np.ndarray,
    K: np.ndarray,
    n: np.ndarray,
    *,
    block_size: int,
    max_depth: float,
    uniqueness: int,
    mode: str | None,
) -> _Matches:
    """SGBM between the ``dry`` pixels of the photo and the ``water`` pixels of its mirror
    image, rectified with the unit normal ``n`` (module docstring)."""
    height, width = gray.shape
    r_rect = rectifying_rotation(n)
    F = np.diag([1.0, -1.0, 1.0])
    r_virtual = F @ (np.eye(3) - 2.0 * np.outer(n, n))
    # the flipped photo is the virtual camera's image; sample it through the unflip
    flip_rows = 2.0 * K[1, 2]
    real_map = _remap_maps(K, r_rect, height, width)
    virt_map = _remap_maps(K, r_rect @ r_virtual.T, height, width)
    virt_map[..., 1] = np.where(virt_map[..., 1] > -1e5, flip_rows - virt_map[..., 1], -1e6)
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4))
    eq = clahe.apply(gray)

    def rectify(img: np.ndarray, maps: np.ndarray, interp: int) -> np.ndarray:
        return cv2.remap(img, maps[..., 0], maps[..., 1], interp, borderValue=0)

    real = rectify(np.where(dry, eq, 0).astype(np.uint8), real_map, cv2.INTER_LINEAR)
    real_dry = rectify(dry.astype(np.uint8), real_map, cv2.INTER_NEAREST) > 0
    virt_water = rectify(water.astype(np.uint8), virt_map, cv2.INTER_NEAREST) > 0
    # the reflection is dim: equalise it on its own so both views span the same range
    water_eq = clahe.apply(np.where(water, gray, 0).astype(np.uint8))
    virt = rectify(np.where(water, water_eq, 0).astype(np.uint8), virt_map, cv2.INTER_LINEAR)

    fy = K[1, 1]
    num_disp = int(np.ceil(height / 16.0)) * 16
    min_disp = 2.0 * fy / max_depth
    pad = num_disp  # SGBM leaves its left border (the top rows here) unmatched
    left = cv2.copyMakeBorder(np.ascontiguousarray(real.T), 0, 0, pad, 0, cv2.BORDER_CONSTANT)
    right = cv2.copyMakeBorder(np.ascontiguousarray(virt.T), 0, 0, pad, 0, cv2.BORDER_CONSTANT)
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=block_size,
        P1=8 * block_size**2,
        P2=32 * block_size**2,
        disp12MaxDiff=1,
        uniquenessRatio=uniqueness,
        speckleWindowSize=100,
        speckleRange=2,
        mode=SGBM_MODES[SGBM_MODE if mode is None else mode],
    )
    disp = sgbm.compute(left, right).astype(np.float32)[:, pad:].T / 16.0  # (H, W) rectified
    rows = np.arange(height, dtype=np.float32)[:, None] - disp
    cols = np.broadcast_to(np.arange(width, dtype=np.float32)[None, :], disp.shape)
    hit = cv2.remap(
        virt_water.astype(np.uint8), cols.astype(np.float32), rows.astype(np.float32),
        cv2.INTER_NEAREST, borderValue=0,
    ) > 0  # fmt: skip
    good = (disp >= max(min_disp, 1.0)) & real_dry & hit
    return _Matches(disp, good, virt_map, r_rect)


def mirror_stereo_depth(
    image: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    normal: np.ndarray,
    *,
    distance: float = 1.0,
    block_size: int = 5,
    max_depth: float = 50.0,
    uniqueness: int = 20,
    mode: str | None = None,
) -> StereoDepth:
    """Depth of the dry pixels of one photo from its reflection (module docstring).

    Args:
        image: ``uint8 (H, W, 3)`` RGB (or ``(H, W)`` gray).
        mask: ``bool (H, W)`` water.
        K: ``(3, 3)`` intrinsics, pixels (DESIGN.md §2 conventions).
        normal: ``(3,)`` unit plane normal, camera → water.
        distance: the plane distance ``d`` (depth comes out in its units).
        block_size: SGBM matching window (odd, pixels).
        max_depth: matches farther than this many plane distances (small disparities, where
            sky and far background match whatever their depth) are dropped.
        uniqueness: SGBM's uniqueness ratio (percent margin of the best cost); 20 was
            chosen on 80 of our synthetic scenes (median-scaled AbsRel of the matches 0.090
            at 22 % coverage with the true plane, against 0.113 at 26 % for 10).
        mode: SGBM's cost aggregation, a key of ``SGBM_MODES`` (default ``SGBM_MODE``).

    Returns:
        :class:`StereoDepth` with the photo's z-depth per pixel (0 = none).
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    mask = np.asarray(mask, bool)
    height, width = gray.shape
    K = np.asarray(K, np.float64)
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    dry = ~mask
    empty = StereoDepth(np.zeros((height, width), np.float32), 0.0)
    if not mask.any() or not dry.any():
        return empty
    found = _match(
        gray, dry, mask, K, n,
        block_size=block_size, max_depth=max_depth, uniqueness=uniqueness, mode=mode,
    )  # fmt: skip
    fy = K[1, 1]
    disp, r_rect = found.disp, found.r_rect
    z_rect = np.where(found.good, 2.0 * distance * fy / np.maximum(disp, 1e-6), 0.0).astype(
        np.float32
    )
    # back to the photo's pixels: sample the rectified depth (nearest: no blending across
    # holes), then rectified depth -> z-depth along the photo's own ray
    back = _remap_maps(K, r_rect.T, height, width)  # rectified pixel of each photo pixel
    z_photo_rect = cv2.remap(z_rect, back[..., 0], back[..., 1], cv2.INTER_NEAREST, borderValue=0)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    ray_rect_z = rays @ r_rect[2]
    depth = np.where(
        (z_photo_rect > 0) & dry & (ray_rect_z > 0),
        z_photo_rect / np.maximum(ray_rect_z, 1e-9),
        0.0,
    ).astype(np.float32)
    depth[depth > max_depth * distance] = 0.0
    return StereoDepth(depth, float((depth > 0).sum() / dry.sum()))


def stereo_level_factor(
    depth: np.ndarray, stereo: np.ndarray, min_pixels: int = 50
) -> float | None:
    """The factor that gives ``depth`` (H, W) the level of the stereo depth ``stereo`` (H, W,
    0 = none): ``exp(median(ln stereo − ln depth))`` over the pixels both have, or ``None``
    with fewer than ``min_pixels`` such pixels. Both in the same unit (plane distances)."""
    sel = (stereo > 0) & (depth > 0)
    if int(sel.sum()) < min_pixels:
        return None
    return float(np.exp(np.median(np.log(stereo[sel]) - np.log(depth[sel]))))


def stereo_correction(
    depth: np.ndarray,
    stereo: np.ndarray,
    sigma: float | None = None,
    k: float = FUSE_CONFIDENCE,
) -> np.ndarray:
    """Pull ``depth`` (H, W, > 0 where defined) towards the sparse ``stereo`` depth (H, W,
    0 = no match; the same unit) with a smooth multiplicative correction.

    The log ratio ``r = ln stereo − ln depth`` at the matched pixels is spread by normalised
    convolution (Gaussian of ``sigma`` pixels, default ``FUSE_SIGMA_FRACTION`` of the width):
    ``r̄ = G*(r·v) / G*v`` with ``v`` the matched pixels, and applied with the weight
    ``w = G*v / (G*v + k)``: near dense matches (``G*v → 1``) the depth moves by a fraction
    ``1/(1+k)`` of the way to the stereo depth in log space, where matches are sparse it
    moves less, far from any match not at all. The network's shape between matches is kept
    (a smooth factor), and there are no seams. Returns float32 (H, W); pixels with
    ``depth <= 0`` keep their value.
    """
    depth = np.asarray(depth, np.float32)
    stereo = np.asarray(stereo, np.float32)
    valid = (stereo > 0) & (depth > 0)
    if not valid.any():
        return depth.copy()
    if sigma is None:
        sigma = FUSE_SIGMA_FRACTION * depth.shape[1]
    ratio = np.zeros_like(depth)
    ratio[valid] = np.log(stereo[valid]) - np.log(depth[valid])
    v = valid.astype(np.float32)
    num = cv2.GaussianBlur(ratio * v, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    den = cv2.GaussianBlur(v, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    spread = num / np.maximum(den, 1e-6)
    weight = den / (den + k)
    out = depth * np.exp(weight * spread)
    return np.where(depth > 0, out, depth).astype(np.float32)
