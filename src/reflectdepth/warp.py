"""The reflection warp: the real view synthesised from the reflection (paper eq. 4), and
which real pixels the reflection actually shows (a z-buffer in the virtual camera).

Conventions as in :mod:`reflectdepth.geometry` (OpenCV camera frame, z-depth ``(B, 1, H, W)``,
``K`` ``(B, 3, 3)`` in pixels, a pose ``(R, t)`` = ``T_virtual_real`` whose image is the
vertically flipped photo); sampling goes through :func:`~reflectdepth.geometry.grid_sample_pixels`.
"""

from __future__ import annotations

import torch

from reflectdepth.geometry import Z_EPS, backproject, check_shape, grid_sample_pixels, project

__all__ = ["reflection_visibility", "reflection_warp"]

_INSIDE_SLACK = 1e-3  # pixels a warp sample may lie outside [0, W-1] x [0, H-1] and count as inside


def reflection_warp(
    image: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    water_mask: torch.Tensor,
    eps: float = Z_EPS,
    occlusion: bool = False,
    occlusion_tol: float = 0.03,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the real view from the reflection (paper eq. 4).

    For each pixel ``p = (u, v)`` with depth ``D(p)``: ``X = D(p)·K⁻¹[u, v, 1]ᵀ``,
    ``X_v = R X + t``, ``p' = (u', v') = π(K X_v)`` in the flipped image, i.e. the ORIGINAL
    image at ``(u', 2·cy - v')``, sampled bilinearly. Valid where that location lies inside
    the image, ``z_v > eps``, ``D(p) > 0`` and the bilinearly sampled water mask is > 0.5.
    Compare ``warped`` with ``image`` on ``valid`` non-water pixels.

    Gradients flow to ``image``, ``depth``, ``K``, ``R`` and ``t``; they are finite
    everywhere (``z_v`` is clamped to ``eps`` before dividing and invalid pixels get zero).

    Args:
        image: ``(B, C, H, W)`` the original (unflipped) photo.
        depth: ``(B, 1, H, W)`` z-depth of the real pixels (``0`` = none).
        K: ``(B, 3, 3)`` pixels, zero skew.
        R, t: ``(B, 3, 3)``, ``(B, 3)`` pose ``T_virtual_real`` (e.g. :func:`mirror_pose`).
        water_mask: ``(B, 1, H, W)`` of ``image``, water = 1 (bool accepted).
        eps: smallest z-depth in front of the virtual camera, depth units.
        occlusion: also mark invalid the pixels whose mirror image is hidden in the reflection
            behind a nearer point of ``depth`` (:func:`reflection_visibility`; beyond the
            paper, off by default). Only non-water pixels take part: the water pixels are the
            mirror, so their ``depth`` never occludes and they come back invalid. The mask
            carries no gradient.
        occlusion_tol: relative ``z_v`` margin of that test.

    Returns:
        ``warped`` ``(B, C, H, W)`` (0 where invalid) and ``valid`` ``(B, 1, H, W)`` in {0, 1},
        both in ``image``'s dtype.
    """
    if isinstance(water_mask, torch.Tensor) and water_mask.dtype == torch.bool:
        water_mask = water_mask.to(image.dtype if image.is_floating_point() else torch.float32)
    sizes: dict[str, int] = {}
    check_shape("image", image, ("B", "C", "H", "W"), sizes)
    check_shape("depth", depth, ("B", 1, "H", "W"), sizes)
    check_shape("K", K, ("B", 3, 3), sizes)
    check_shape("R", R, ("B", 3, 3), sizes)
    check_shape("t", t, ("B", 3), sizes)
    check_shape("water_mask", water_mask, ("B", 1, "H", "W"), sizes)
    b, _, h, w = image.shape

    points = backproject(depth, K).reshape(b, 3, h * w)
    points_v = (R @ points + t[:, :, None]).reshape(b, 3, h, w)
    uv, z_v = project(points_v, K, eps=eps)
    u = uv[:, 0:1]
    v = 2.0 * K[:, 1, 2].reshape(b, 1, 1, 1) - uv[:, 1:2]  # flipped row -> original row
    loc = torch.cat([u, v], 1)

    # Border padding and a small slack keep edge pixels valid when rounding puts their sample a
    # hair outside [0, W-1] (a level camera maps column 0 to u' = -1e-7); further out is invalid.
    sampled = grid_sample_pixels(
        torch.cat([image, water_mask.to(image.dtype)], 1), loc, padding_mode="border"
    )
    warped, mask_at = sampled[:, :-1], sampled[:, -1:]
    slack = _INSIDE_SLACK
    valid = (
        (u >= -slack)
        & (u <= w - 1 + slack)
        & (v >= -slack)
        & (v <= h - 1 + slack)
        & (z_v > eps)
        & (depth > 0)
        & (mask_at > 0.5)
    ).to(image.dtype)
    if occlusion:
        # water pixels are the mirror, not scene points: they neither occlude nor are scored
        valid = valid * (water_mask < 0.5).to(valid.dtype)
        valid = valid * _visible(loc.detach(), z_v.detach(), valid, occlusion_tol).to(valid.dtype)
    return warped * valid, valid


def reflection_visibility(
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    valid: torch.Tensor | None = None,
    rel_tol: float = 0.03,
    eps: float = Z_EPS,
) -> torch.Tensor:
    """Which real pixels the reflection actually shows: a z-buffer in the virtual camera.

    Every candidate pixel ``p`` (``valid``, default ``depth > 0``) lands at ``p'`` in the
    flipped image with virtual depth ``z_v`` (as in :func:`reflection_warp`). Each ``z_v`` is
    splatted to the four pixels around ``p'`` keeping the minimum; ``p`` is visible unless the
    buffer at the pixel nearest ``p'`` holds a point more than ``rel_tol`` nearer — then the
    water there reflects that nearer point instead, and ``p``'s warped sample is a different
    surface. Only points of ``depth`` can occlude (something the real camera does not see but
    the reflection does, e.g. a bridge's underside, is not caught). Splatting to four pixels
    closes the holes of up to one pixel that a magnifying reflection leaves between samples.

    Args:
        depth: ``(B, 1, H, W)`` z-depth of the real pixels (``0`` = none).
        K: ``(B, 3, 3)`` pixels.
        R, t: ``(B, 3, 3)``, ``(B, 3)`` pose ``T_virtual_real``.
        valid: optional ``(B, 1, H, W)`` candidates, float or bool (e.g. the warp's ``valid``);
            points outside it neither occlude nor count as visible.
        rel_tol: a point is occluded when the buffer holds ``z < z_v·(1 - rel_tol)``.
        eps: smallest ``z_v`` in front of the virtual camera.

    Returns:
        ``(B, 1, H, W)`` bool, no gradient.
    """
    sizes: dict[str, int] = {}
    check_shape("depth", depth, ("B", 1, "H", "W"), sizes)
    check_shape("K", K, ("B", 3, 3), sizes)
    check_shape("R", R, ("B", 3, 3), sizes)
    check_shape("t", t, ("B", 3), sizes)
    with torch.no_grad():
        b, _, h, w = depth.shape
        points_v = (R @ backproject(depth, K).reshape(b, 3, h * w) + t[:, :, None]).reshape(
            b, 3, h, w
        )
        uv, z_v = project(points_v, K, eps=eps)
        loc = torch.cat([uv[:, 0:1], 2.0 * K[:, 1, 2].reshape(b, 1, 1, 1) - uv[:, 1:2]], 1)
        cand = (depth > 0) & (z_v > eps)
        if valid is not None:
            if valid.dtype == torch.bool:
                valid = valid.to(depth.dtype)
            check_shape("valid", valid, ("B", 1, "H", "W"), sizes)
            cand = cand & (valid > 0.5)
        return _visible(loc, z_v, cand, rel_tol)


def _visible(
    loc: torch.Tensor, z_v: torch.Tensor, cand: torch.Tensor, rel_tol: float
) -> torch.Tensor:
    """z-buffer test of :func:`reflection_visibility` on precomputed sample locations.

    ``loc`` ``(B, 2, H, W)`` pixel coordinates of each point's reflection in the original
    image, ``z_v`` ``(B, 1, H, W)`` its virtual depth, ``cand`` ``(B, 1, H, W)`` the points that
    take part. Returns ``(B, 1, H, W)`` bool (False outside ``cand``).
    """
    b, _, h, w = z_v.shape
    cand = cand > 0.5 if cand.is_floating_point() else cand.bool()
    z = torch.where(cand, z_v, torch.full_like(z_v, float("inf"))).reshape(b, -1)
    u = torch.nan_to_num(loc[:, 0], nan=-1.0).clamp(-2.0, w + 1.0).reshape(b, -1)
    v = torch.nan_to_num(loc[:, 1], nan=-1.0).clamp(-2.0, h + 1.0).reshape(b, -1)
    base = torch.arange(b, device=z.device)[:, None] * (h * w)
    buffer = torch.full((b * h * w,), float("inf"), dtype=z.dtype, device=z.device)
    u0, v0 = u.floor(), v.floor()
    for du in (0.0, 1.0):
        for dv in (0.0, 1.0):
            uu, vv = u0 + du, v0 + dv
            inside = (uu >= 0) & (uu <= w - 1) & (vv >= 0) & (vv <= h - 1) & torch.isfinite(z)
            index = (base + vv.clamp(0, h - 1).long() * w + uu.clamp(0, w - 1).long())[inside]
            buffer.scatter_reduce_(0, index, z[inside], reduce="amin")
    ur = u.round().clamp(0, w - 1).long()
    vr = v.round().clamp(0, h - 1).long()
    nearest = buffer[(base + vr * w + ur).reshape(-1)].reshape(b, -1)
    visible = torch.isfinite(z) & (z * (1.0 - rel_tol) <= nearest)
    return visible.reshape(b, 1, h, w)
