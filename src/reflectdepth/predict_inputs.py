"""A predictor's inputs, checked without torch: images as ``uint8 (H, W, 3)``, ``K``,
camera heights and sizes (shared by :mod:`reflectdepth.predictor` and the torch-free
:mod:`reflectdepth.lean`)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from reflectdepth import io
from reflectdepth.errors import UserError
from reflectdepth.predict_options import MIN_SIDE

PathLike = str | os.PathLike


def check_size(width: int, height: int, where: str) -> None:
    """:class:`UserError` unless both sides are at least :data:`MIN_SIDE` pixels."""
    if width < MIN_SIDE or height < MIN_SIDE:
        raise UserError(
            f"{where}: image is {width}x{height} pixels, too small for the networks "
            f"(at least {MIN_SIDE}x{MIN_SIDE})"
        )


def as_uint8_image(image: Any, where: str) -> np.ndarray:
    """``uint8 (H, W, 3)`` from an array (gray, RGBA and 16-bit accepted)."""
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3, 4):
        raise UserError(f"{where}: expected an H×W×3 image, got shape {arr.shape}")
    arr = arr[:, :, :3] if arr.shape[2] >= 3 else np.repeat(arr, 3, axis=2)
    if arr.dtype == np.uint16:
        arr = np.clip(np.rint(arr / 257.0), 0, 255)
    elif arr.dtype.kind == "f":
        arr = np.clip(np.rint(np.nan_to_num(arr) * 255.0), 0, 255)
    elif arr.dtype != np.uint8:
        raise UserError(f"{where}: unsupported image dtype {arr.dtype}")
    return np.ascontiguousarray(arr.astype(np.uint8))


def check_K(K: Any, where: str) -> np.ndarray:
    """``K`` as a float64 3×3 array; :class:`UserError` unless finite with ``fx, fy > 0``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise UserError(f"{where}: K must be a finite 3x3 matrix with fx, fy > 0")
    return K


def check_heights(heights: Sequence[float | None]) -> None:
    """:class:`UserError` unless every given camera height is a positive number (metres)."""
    for hgt in heights:
        if hgt is not None and not (math.isfinite(hgt) and hgt > 0):
            raise UserError(f"camera height must be a positive number of metres, got {hgt}")


def load_image(image: np.ndarray | PathLike) -> tuple[np.ndarray, str]:
    """``(uint8 (H, W, 3) RGB, where)`` of an image array or file (``where`` names it
    in errors)."""
    if isinstance(image, str | os.PathLike):
        return io.read_image(image), str(image)
    return as_uint8_image(image, "image"), "image"
