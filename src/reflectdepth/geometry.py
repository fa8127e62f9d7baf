"""Camera geometry for the specular reflection prior (DESIGN.md §2).

Pinhole maths (intrinsics, back-projection, projection), the vertical flip that turns the
reflection into the virtual camera's image, the mirror pose across the water plane and its
inverse and the depth of the water plane itself (the reflection warp that synthesises the
real view from the reflection is :mod:`reflectdepth.warp`, still reachable here as
``geometry.reflection_warp`` / ``geometry.reflection_visibility``). Every function is
batched, differentiable, device-agnostic and follows the dtype of its inputs (float32 by
contract; float64 works for gradcheck).

Conventions (used everywhere in this package):

* Camera frame OpenCV: x right, y down, z forward. Pixel ``(u, v)`` = (column, row), pixel
  centres at integer coordinates. ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels,
  shape ``(B, 3, 3)``, last row ``(0, 0, 1)`` (not read); the flip and the warp assume zero
  skew ``s`` (true for real cameras).
* Depth is z-depth (along the optical axis), ``(B, 1, H, W)``; ``0`` means no depth.
* Water plane ``{X : n·X = d}`` in camera coordinates: ``n`` ``(B, 3)`` unit normal from the
  camera towards the water, ``d`` ``(B,)`` > 0 the camera's distance to the plane.
* A pose ``(R, t)`` is ``T_virtual_real``: ``X_v = R X + t`` maps real-camera points into the
  virtual camera, whose image is the vertically flipped photo ``I_flip(u, v) = I(u, 2 cy - v)``.
* Sampling goes through :func:`grid_sample_pixels` only, which takes pixel coordinates and
  passes ``align_corners`` explicitly (see there for why it is ``False``).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from reflectdepth.constants import Z_EPS  # noqa: F401 - re-exported: geometry.Z_EPS

__all__ = [
    "backproject",
    "crop_intrinsics",
    "default_intrinsics",
    "flip_vertical",
    "grid_sample_pixels",
    "metric_scale",
    "mirror_pose",
    "pixel_grid",
    "plane_depth",
    "plane_from_pose",
    "pose_from_axis_angle",
    "project",
    "scale_intrinsics",
]

DEFAULT_FOCAL_FRACTION = 0.58
"""Default ``fx = fy`` as a fraction of the image width (KITTI's normalised focal length)."""


RAY_EPS = 1e-6
"""Smallest ``n·r`` (``r = K⁻¹[u, v, 1]``, unit z) for which a ray counts as meeting the plane."""

_FLIP = (1.0, -1.0, 1.0)  # diagonal of F = diag(1, -1, 1), the flip y -> -y


def check_shape(name: str, x: object, spec: tuple[int | str, ...], sizes: dict[str, int]) -> None:
    """Raise a readable ``ValueError`` unless ``x`` is a float tensor of shape ``spec``.

    ``spec`` holds ints (exact sizes) and names (``"B"``, ``"H"``...); a name is bound by the
    first argument that uses it (in ``sizes``, shared between the calls of one function) and
    every later argument must agree with it.
    """
    want = "(" + ", ".join(str(s) for s in spec) + ")"
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {want}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.ndim != len(spec):
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    for s, actual in zip(spec, x.shape, strict=True):
        if isinstance(s, int):
            if actual != s:
                raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
        elif sizes.setdefault(s, actual) != actual:
            raise ValueError(
                f"{name} has {s}={actual} (shape {tuple(x.shape)}) but an earlier argument "
                f"has {s}={sizes[s]}; expected {want}"
            )


# ----------------------------------------------------------------------------- intrinsics


def default_intrinsics(
    width: int,
    height: int,
    batch: int = 1,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Intrinsics to use when none are known: ``fx = fy = 0.58·W``, ``cx = (W-1)/2``,
    ``cy = (H-1)/2`` (KITTI's normalised horizontal focal, square pixels, centred).

    Returns ``K`` of shape ``(batch, 3, 3)`` in pixels.
    """
    if width < 1 or height < 1 or batch < 1:
        raise ValueError(f"width, height and batch must be >= 1, got {width}, {height}, {batch}")
    f = DEFAULT_FOCAL_FRACTION * width
    K = torch.tensor(
        [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        device=device,
        dtype=dtype,
    )
    return K.expand(batch, 3, 3).clone()


def scale_intrinsics(
    K: torch.Tensor, sx: float | torch.Tensor, sy: float | torch.Tensor
) -> torch.Tensor:
    """Intrinsics of the image resized by ``sx = W'/W`` horizontally and ``sy = H'/H``
    vertically.

    Convention (that of ``torch.nn.functional.interpolate(..., align_corners=False)`` and of
    OpenCV's resize): pixel edges scale, so a location moves as ``u' = sx·(u + 0.5) - 0.5``
    and ``v' = sy·(v + 0.5) - 0.5``; hence ``fx' = sx·fx``, ``cx' = sx·(cx + 0.5) - 0.5`` (and
    the skew scales by ``sx``). A centred principal point ``(W-1)/2`` stays centred.

    Args:
        K: ``(B, 3, 3)`` pixels.
        sx, sy: floats or ``(B,)`` tensors.

    Returns:
        ``(B, 3, 3)``.
    """
    check_shape("K", K, ("B", 3, 3), {})
    sx = torch.as_tensor(sx, dtype=K.dtype, device=K.device).expand(K.shape[0])
    sy = torch.as_tensor(sy, dtype=K.dtype, device=K.device).expand(K.shape[0])
    zero, one = torch.zeros_like(sx), torch.ones_like(sx)
    A = torch.stack(
        [
            torch.stack([sx, zero, 0.5 * sx - 0.5], -1),
            torch.stack([zero, sy, 0.5 * sy - 0.5], -1),
            torch.stack([zero, zero, one], -1),
        ],
        -2,
    )
    return A @ K


def crop_intrinsics(
    K: torch.Tensor, left: float | torch.Tensor, top: float | torch.Tensor
) -> torch.Tensor:
    """Intrinsics of ``image[..., top:, left:]`` (a crop whose corner pixel is (left, top)):
    ``cx' = cx - left``, ``cy' = cy - top``; focal lengths unchanged.

    Args:
        K: ``(B, 3, 3)`` pixels.
        left, top: pixels, floats or ``(B,)`` tensors.
    """
    check_shape("K", K, ("B", 3, 3), {})
    shift = torch.zeros_like(K)
    shift[:, 0, 2] = torch.as_tensor(left, dtype=K.dtype, device=K.device)
    shift[:, 1, 2] = torch.as_tensor(top, dtype=K.dtype, device=K.device)
    return K - shift


# ----------------------------------------------------------------------------- pixels


@functools.lru_cache(maxsize=16)
def _pixel_grid_cached(
    height: int, width: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    # Built outside inference mode and autograd: a grid first made under
    # torch.inference_mode() must still be usable (saved for backward) in a later training step.
    with torch.inference_mode(False), torch.no_grad():
        v, u = torch.meshgrid(
            torch.arange(height, device=device, dtype=dtype),
            torch.arange(width, device=device, dtype=dtype),
            indexing="ij",
        )
        return torch.stack([u, v, torch.ones_like(u)], 0)


def pixel_grid(
    height: int,
    width: int,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Homogeneous pixel coordinates ``(3, H, W)``: rows ``u`` (column), ``v`` (row), ``1``.

    The grid is built once per (shape, device, dtype) and cached; this returns a copy, so the
    caller may modify it.
    """
    return _pixel_grid_cached(height, width, torch.device(device or "cpu"), dtype).clone()


def _rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``K⁻¹ [u, v, 1]ᵀ`` for every pixel, ``(B, 3, H·W)``, unit z.

    Inverted in closed form for ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``: exact, and with
    no ``torch.linalg.inv`` (whose singularity check synchronises a GPU).
    """
    grid = _pixel_grid_cached(height, width, K.device, K.dtype).reshape(3, -1)
    fx, skew, cx = K[:, 0, 0:1], K[:, 0, 1:2], K[:, 0, 2:3]
    fy, cy = K[:, 1, 1:2], K[:, 1, 2:3]
    y = (grid[1] - cy) / fy
    x = (grid[0] - cx - skew * y) / fx
    return torch.stack([x, y, torch.ones_like(x)], 1)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """3-D points of a z-depth map: ``X = D(u, v)·K⁻¹[u, v, 1]ᵀ``.

    Args:
        depth: ``(B, 1, H, W)`` z-depth (any unit; ``0`` gives the camera centre).
        K: ``(B, 3, 3)`` pixels.

    Returns:
        Points ``(B, 3, H, W)`` in the camera frame, in the unit of ``depth``.
    """
    sizes: dict[str, int] = {}
    check_shape("depth", depth, ("B", 1, "H", "W"), sizes)
    check_shape("K", K, ("B", 3, 3), sizes)
    b, _, h, w = depth.shape
    return (_rays(K, h, w) * depth.reshape(b, 1, h * w)).reshape(b, 3, h, w)


def project(
    points: torch.Tensor, K: torch.Tensor, eps: float = Z_EPS
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection ``uv = (K X)_{xy} / z``.

    Args:
        points: ``(B, 3, H, W)`` camera-frame points.
        K: ``(B, 3, 3)`` pixels.
        eps: ``z`` is clamped to at least ``eps`` before dividing, so ``uv`` stays finite (and
            its gradient bounded) for points at or behind the camera; such points are not
            real projections — check ``z > eps``.

    Returns:
        ``uv`` ``(B, 2, H, W)`` pixel coordinates (u, v) and the unclamped ``z`` ``(B, 1, H, W)``.
    """
    sizes: dict[str, int] = {}
    check_shape("points", points, ("B", 3, "H", "W"), sizes)
    check_shape("K", K, ("B", 3, 3), sizes)
    b, _, h, w = points.shape
    p = K @ points.reshape(b, 3, h * w)
    z = p[:, 2:3]
    uv = p[:, :2] / z.clamp(min=eps)
    return uv.reshape(b, 2, h, w), z.reshape(b, 1, h, w)


def grid_sample_pixels(
    image: torch.Tensor,
    uv: torch.Tensor,
    mode: str = "bilinear",
    padding_mode: str = "zeros",
) -> torch.Tensor:
    """Sample ``image`` at pixel coordinates — the package's one call to ``F.grid_sample``.

    Pixel centres are at integer ``(u, v)``. The coordinates are normalised as
    ``(2u + 1)/W - 1`` with ``align_corners=False``, which grid_sample maps back to exactly
    pixel ``u``: the same sampling as ``2u/(W - 1) - 1`` with ``align_corners=True`` (DESIGN
    §2), but also correct for ``W = 1`` or ``H = 1``, where that formula divides by zero and
    ``align_corners=True`` collapses the axis onto its single pixel. Normalised coordinates
    are clamped to ``[-2, 2]`` (well outside the image), so infinite coordinates (a division by
    ``z = 0`` upstream) sample like any far-away point instead of giving NaN; no result changes
    for ``zeros``/``border`` padding.

    Args:
        image: ``(B, C, H, W)``.
        uv: ``(B, 2, H_out, W_out)`` pixel coordinates (u = column, v = row) in ``image``.
        mode: ``"bilinear"`` or ``"nearest"``.
        padding_mode: ``"zeros"`` or ``"border"`` (``"reflection"`` would depend on the
            align_corners convention, so it is refused).

    Returns:
        ``(B, C, H_out, W_out)``.
    """
    sizes: dict[str, int] = {}
    check_shape("image", image, ("B", "C", "H", "W"), sizes)
    check_shape("uv", uv, ("B", 2, "H_out", "W_out"), sizes)
    if padding_mode not in ("zeros", "border"):
        raise ValueError(f"padding_mode must be 'zeros' or 'border', got {padding_mode!r}")
    h, w = image.shape[-2:]
    x = (2.0 * uv[:, 0] + 1.0) / w - 1.0
    y = (2.0 * uv[:, 1] + 1.0) / h - 1.0
    grid = torch.stack([x, y], -1).clamp(-2.0, 2.0)
    return F.grid_sample(image, grid, mode=mode, padding_mode=padding_mode, align_corners=False)


def flip_vertical(image: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """The virtual camera's image: ``I_flip(u, v) = I(u, 2·cy - v)`` (same ``K``).

    When every ``cy`` is the centre row ``(H-1)/2`` this is an exact row flip
    (``torch.flip``); otherwise it is sampled bilinearly, with zeros where ``2·cy - v`` falls
    outside the image.

    Args:
        image: ``(B, C, H, W)`` (an image, a mask, a depth map...).
        K: ``(B, 3, 3)`` pixels.

    Returns:
        ``(B, C, H, W)``.
    """
    sizes: dict[str, int] = {}
    check_shape("image", image, ("B", "C", "H", "W"), sizes)
    check_shape("K", K, ("B", 3, 3), sizes)
    b, _, h, w = image.shape
    cy = K[:, 1, 2]
    if bool(((cy - (h - 1) / 2.0).abs() <= 1e-4).all()):
        return torch.flip(image, dims=[2])
    grid = _pixel_grid_cached(h, w, image.device, image.dtype)[:2]
    u = grid[0].expand(b, h, w)
    v_src = 2.0 * cy.to(image.dtype).reshape(b, 1, 1) - grid[1]
    return grid_sample_pixels(image, torch.stack([u, v_src], 1))


# ----------------------------------------------------------------------------- poses, planes


def mirror_pose(normal: torch.Tensor, distance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose ``T_virtual_real`` of the camera mirrored across the water plane ``{n·X = d}``.

    ``R = F(I - 2 n nᵀ)`` (a proper rotation, det +1), ``t = 2 d F n`` with
    ``F = diag(1, -1, 1)``; the virtual centre is ``-Rᵀt = 2 d n``. For a level camera
    (``n = (0, 1, 0)``) this is ``R = I``, ``t = (0, -2d, 0)``.

    Args:
        normal: ``(B, 3)`` unit normal, camera → water (not renormalised here).
        distance: ``(B,)`` camera-to-plane distance, depth units.

    Returns:
        ``R`` ``(B, 3, 3)``, ``t`` ``(B, 3)``.
    """
    sizes: dict[str, int] = {}
    check_shape("normal", normal, ("B", 3), sizes)
    check_shape("distance", distance, ("B",), sizes)
    flip = normal.new_tensor(_FLIP)
    eye = torch.eye(3, dtype=normal.dtype, device=normal.device)
    householder = eye - 2.0 * normal[:, :, None] * normal[:, None, :]
    R = flip[:, None] * householder
    t = 2.0 * distance[:, None] * flip * normal
    return R, t


def normal_from_pitch_roll(pitch: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """Unit water-plane normal from the camera's pitch and roll (radians) -> ``(B, 3)``.

    ``n = (-sin roll, cos roll · cos pitch, cos roll · sin pitch)``: the level normal
    ``(0, 1, 0)`` rotated by ``roll`` about z, then by ``pitch`` about x. Positive pitch =
    camera looking down (the normal tilts forward, +z), the PoseNet ``mirror`` head's
    convention.

    Args:
        pitch, roll: ``(B,)`` radians.
    """
    sizes: dict[str, int] = {}
    check_shape("pitch", pitch, ("B",), sizes)
    check_shape("roll", roll, ("B",), sizes)
    return torch.stack(
        [-torch.sin(roll), torch.cos(roll) * torch.cos(pitch), torch.cos(roll) * torch.sin(pitch)],
        dim=1,
    )


def plane_from_pose(R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Water plane of a (free) pose ``T_virtual_real``: the perpendicular bisector of the real
    and virtual camera centres.

    ``C_v = -Rᵀ t``, ``n = C_v / |C_v|``, ``d = |C_v| / 2``. Inverse of :func:`mirror_pose`.

    Args:
        R: ``(B, 3, 3)``.
        t: ``(B, 3)``.

    Returns:
        ``normal`` ``(B, 3)`` (unit), ``distance`` ``(B,)`` in the unit of ``t``.
    """
    sizes: dict[str, int] = {}
    check_shape("R", R, ("B", 3, 3), sizes)
    check_shape("t", t, ("B", 3), sizes)
    centre = -(R.transpose(1, 2) @ t[:, :, None])[:, :, 0]
    length = centre.norm(dim=1).clamp(min=torch.finfo(centre.dtype).tiny ** 0.5)
    return centre / length[:, None], 0.5 * length


def pose_from_axis_angle(
    axis_angle: torch.Tensor, translation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Free 6-DoF pose ``T_virtual_real`` from a PoseNet output (the paper's ``free`` pose).

    Args:
        axis_angle: ``(B, 3)`` rotation vector (unit axis × angle in radians, right-hand rule).
        translation: ``(B, 3)`` depth units.

    Returns:
        ``R`` ``(B, 3, 3)`` (kornia's Rodrigues formula), ``t`` ``(B, 3)`` (= ``translation``).
    """
    sizes: dict[str, int] = {}
    check_shape("axis_angle", axis_angle, ("B", 3), sizes)
    check_shape("translation", translation, ("B", 3), sizes)
    return axis_angle_to_rotation_matrix(axis_angle), translation


def plane_depth(
    normal: torch.Tensor, distance: torch.Tensor, K: torch.Tensor, height: int, width: int
) -> torch.Tensor:
    """Z-depth of the water plane ``{n·X = d}`` at every pixel.

    With ``r = K⁻¹[u, v, 1]ᵀ`` (unit z), ``z = d / (n·r)`` where ``n·r > RAY_EPS``; rays at or
    above the horizon never meet the plane and get ``0``. Rays just below the horizon get very
    large depths: clip to the range you need.

    Args:
        normal: ``(B, 3)`` unit normal, camera → water.
        distance: ``(B,)`` depth units.
        K: ``(B, 3, 3)`` pixels.
        height, width: output size in pixels.

    Returns:
        ``(B, 1, H, W)`` z-depth in the unit of ``distance``; ``0`` = no hit.
    """
    sizes: dict[str, int] = {}
    check_shape("normal", normal, ("B", 3), sizes)
    check_shape("distance", distance, ("B",), sizes)
    check_shape("K", K, ("B", 3, 3), sizes)
    if height < 1 or width < 1:
        raise ValueError(f"height and width must be >= 1, got {height}, {width}")
    denom = (normal[:, None, :] @ _rays(K, height, width))[:, 0]  # (B, H·W)
    hits = denom > RAY_EPS
    depth = torch.where(hits, distance[:, None] / denom.clamp(min=RAY_EPS), 0.0)
    return depth.reshape(-1, 1, height, width)


def complete_with_plane(
    depth: torch.Tensor,
    water_mask: torch.Tensor,
    normal: torch.Tensor,
    distance: torch.Tensor,
    K: torch.Tensor,
    max_depth: float | None = None,
) -> torch.Tensor:
    """Plane depth completion (paper §III-C): water pixels get the water plane's depth.

    Args:
        depth: ``(B, 1, H, W)`` network z-depth.
        water_mask: ``(B, 1, H, W)`` water = 1 (> 0.5; bool accepted).
        normal, distance: ``(B, 3)``, ``(B,)`` the plane ``n·X = d`` in depth units.
        K: ``(B, 3, 3)`` pixels.
        max_depth: clip for rays that meet the plane just below the horizon.

    Returns:
        ``(B, 1, H, W)``: plane depth on water pixels whose ray meets the plane, the
        network's depth elsewhere (also on water pixels at or above the horizon).
    """
    h, w = depth.shape[-2:]
    plane = plane_depth(normal.to(depth.dtype), distance.to(depth.dtype), K.to(depth.dtype), h, w)
    if max_depth is not None:
        plane = plane.clamp(max=max_depth)
    use_plane = (water_mask > 0.5) & (plane > 0)
    return torch.where(use_plane, plane, depth)


def metric_scale(distance: torch.Tensor, camera_height: float | torch.Tensor) -> torch.Tensor:
    """Factor from relative to metric depth: ``metric depth = depth · h / d``.

    Depth and the plane distance ``d`` share one unknown scale; a known camera height ``h``
    (metres above the water) fixes it.

    Args:
        distance: ``(B,)`` plane distance in the depth's units.
        camera_height: metres, a float or ``(B,)`` (NaN where unknown gives NaN).

    Returns:
        ``(B,)`` scale; multiply a ``(B, 1, H, W)`` depth by ``scale[:, None, None, None]``.
    """
    check_shape("distance", distance, ("B",), {})
    h = torch.as_tensor(camera_height, dtype=distance.dtype, device=distance.device)
    return h / distance


def __getattr__(name: str) -> object:
    """``geometry.reflection_warp`` / ``reflection_visibility`` (DESIGN.md §7's contract) live in
    :mod:`reflectdepth.warp`, imported on first use (it imports this module)."""
    if name in ("reflection_warp", "reflection_visibility"):
        from reflectdepth import warp

        return getattr(warp, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
