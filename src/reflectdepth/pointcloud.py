"""Coloured point clouds from depth maps, as binary PLY files (via ``plyfile``).

:func:`depth_to_points` back-projects a z-depth map with ``K`` (``X = D(u, v)·K⁻¹[u, v, 1]ᵀ``
as :func:`reflectdepth.geometry.backproject`, in NumPy; OpenCV camera frame x right, y down,
z forward, in the depth's unit) and keeps the pixels with valid depth
(finite, > 0). :func:`write_ply` writes vertices ``x, y, z`` (float32), ``red, green, blue``
(uint8) and optionally ``water`` (uint8, 1 = water pixel) atomically; :func:`read_ply` reads
them back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from reflectdepth import io
from reflectdepth.intrinsics import pixel_rays

PathLike = str | os.PathLike


def depth_to_points(
    depth: np.ndarray,
    K: np.ndarray,
    image: np.ndarray | None = None,
    stride: int = 1,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Points of the valid pixels of ``depth``, taking every ``stride``-th row and column.

    Args:
        depth: ``(H, W)`` z-depth (0, NaN, inf = invalid).
        K: ``(3, 3)`` intrinsics of ``depth``, pixels.
        image: optional ``uint8 (H, W, 3)`` colours.
        stride: keep pixels ``(u, v)`` with ``u % stride == 0`` and ``v % stride == 0``.
        mask: optional ``bool (H, W)`` water mask, returned per point.

    Returns:
        ``points`` float32 ``(N, 3)``, ``colors`` uint8 ``(N, 3)`` or ``None``, ``water``
        bool ``(N,)`` or ``None``; rows in image order (row-major over the kept pixels).
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    h, w = depth.shape
    for name, arr, shape in (("image", image, (h, w, 3)), ("mask", mask, (h, w))):
        if arr is not None and np.asarray(arr).shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {np.asarray(arr).shape}")
    clean = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
    pts = (pixel_rays(K, h, w) * clean.astype(np.float64)).transpose(1, 2, 0)  # (H, W, 3)
    keep = np.zeros((h, w), bool)
    keep[::stride, ::stride] = True
    keep &= clean > 0
    points = pts[keep].astype(np.float32)
    colors = None if image is None else np.asarray(image, dtype=np.uint8)[keep]
    water = None if mask is None else np.asarray(mask, dtype=bool)[keep]
    return points, colors, water


def write_ply(
    path: PathLike,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    water: np.ndarray | None = None,
    comments: tuple[str, ...] = (),
) -> Path:
    """Write a binary little-endian PLY of ``points`` ``(N, 3)`` (+ colours, water flag).

    Atomic (:func:`reflectdepth.io.atomic_path`): a failed write leaves nothing behind.
    """
    from plyfile import PlyData, PlyElement

    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if water is not None:
        fields += [("water", "u1")]
    vertex = np.empty(len(points), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = points.T
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        vertex["red"], vertex["green"], vertex["blue"] = colors.T
    if water is not None:
        vertex["water"] = np.asarray(water).reshape(-1).astype(np.uint8)
    data = PlyData(
        [PlyElement.describe(vertex, "vertex")], text=False, byte_order="<", comments=list(comments)
    )
    with io.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            data.write(fh)
    return Path(path)


def save_point_cloud(
    path: PathLike,
    depth: np.ndarray,
    K: np.ndarray,
    image: np.ndarray | None = None,
    stride: int = 1,
    mask: np.ndarray | None = None,
) -> int:
    """Back-project ``depth`` (see :func:`depth_to_points`) and write it as PLY; returns the
    number of points."""
    points, colors, water = depth_to_points(depth, K, image, stride, mask)
    comments = ("reflectdepth point cloud: camera frame x right, y down, z forward",)
    write_ply(path, points, colors, water, comments)
    return len(points)


def read_ply(path: PathLike) -> dict[str, np.ndarray]:
    """Read the vertices of a PLY file: ``{"points": (N, 3) float32, "colors": (N, 3) uint8
    (when present), "water": (N,) bool (when present)}``."""
    from plyfile import PlyData

    data = PlyData.read(str(path))
    vertex = data["vertex"].data
    names = vertex.dtype.names
    out = {"points": np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float32)}
    if {"red", "green", "blue"} <= set(names):
        out["colors"] = np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1)
    if "water" in names:
        out["water"] = vertex["water"].astype(bool)
    return out
