"""Camera intrinsics ``K`` for ``predict`` and ``adapt``: from a field of view, a JSON file, EXIF
or the documented default.

:func:`resolve_intrinsics` picks one per image (JSON spec, else ``--fov``, else the EXIF 35 mm
focal length, else the default); all ``K`` are 3×3 float64 in pixels.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from reflectdepth import io
from reflectdepth.errors import UserError

PathLike = str | os.PathLike


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """``K`` (3×3, pixels) for a horizontal field of view in degrees, square pixels, centred.

    ``fx = fy = (W / 2) / tan(fov / 2)`` (the FOV spans the W pixel edges), ``cx = (W-1)/2``,
    ``cy = (H-1)/2``.
    """
    if not (0.0 < fov_deg < 180.0):
        raise UserError(f"--fov must be in (0, 180) degrees, got {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


DEFAULT_FOCAL_FRACTION = 0.58
"""``fx = fy`` of the default intrinsics as a fraction of the width (DESIGN §2; the value of
:data:`reflectdepth.geometry.DEFAULT_FOCAL_FRACTION`, here without importing torch)."""


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """The documented default (DESIGN §2): ``fx = fy = 0.58·W``, centred; 3×3 float64
    (:func:`reflectdepth.geometry.default_intrinsics` in NumPy)."""
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width}, {height}")
    f = DEFAULT_FOCAL_FRACTION * width
    return np.array(
        [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]], np.float64
    )


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` (3×3) of the image resized by ``sx = W'/W``, ``sy = H'/H``: the convention of
    :func:`reflectdepth.geometry.scale_intrinsics` (pixel edges scale: ``fx' = sx·fx``,
    ``cx' = sx·(cx + 0.5) − 0.5``, skew scales by ``sx``), in NumPy float64."""
    K = np.asarray(K, np.float64)
    A = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return A @ K


def pixel_rays(K: np.ndarray, height: int, width: int, dtype: type = np.float64) -> np.ndarray:
    """``K⁻¹ [u, v, 1]ᵀ`` of every pixel, ``(3, H, W)`` with unit z, in ``dtype``: the
    closed form of :func:`reflectdepth.geometry.backproject`'s rays (the same operations, so
    float64 results are identical), in NumPy."""
    K = np.asarray(K, dtype)
    v, u = np.mgrid[0:height, 0:width].astype(dtype)
    fx, skew, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return np.stack([x, y, np.ones_like(x)])


def exif_focal_35mm(path: PathLike) -> float | None:
    """``FocalLengthIn35mmFilm`` (EXIF tag 41989, millimetres) of an image file, or ``None``."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = io.image_exif(im)
            value = exif.get_ifd(0x8769).get(41989) or exif.get(41989)
    except (OSError, ValueError, SyntaxError, EOFError, KeyError, TypeError):
        return None
    try:
        focal = float(value)
    except (TypeError, ValueError):
        return None
    return focal if math.isfinite(focal) and focal > 0 else None


def intrinsics_from_exif(path: PathLike, width: int, height: int) -> np.ndarray | None:
    """``K`` from the EXIF 35 mm-equivalent focal length, or ``None`` when there is none.

    The 35 mm equivalent refers to the 36×24 mm frame's diagonal (43.27 mm), so
    ``f_px = f35 · sqrt(W² + H²) / 43.27`` — for a 3:2 landscape photo exactly
    ``f35 / 36 · W`` — with square pixels and a centred principal point. ``width``/``height``
    are the image's display size (orientation does not change the diagonal).
    """
    focal = exif_focal_35mm(path)
    if focal is None:
        return None
    f = focal * math.hypot(width, height) / math.hypot(36.0, 24.0)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


@dataclasses.dataclass(frozen=True)
class IntrinsicsSpec:
    """Intrinsics read from a JSON file, applicable to any image size.

    ``K`` is for ``size = (W, H)`` when given (rescaled to other sizes with
    :func:`reflectdepth.geometry.scale_intrinsics`); a spec without principal point
    (``cx``/``cy`` missing) centres it on each image; without a size, K is used as is.
    """

    fx: float
    fy: float
    cx: float | None
    cy: float | None
    skew: float = 0.0
    size: tuple[int, int] | None = None
    source: str = "intrinsics-json"

    def for_size(self, width: int, height: int) -> np.ndarray:
        """3×3 float64 ``K`` for an image of ``width × height`` pixels."""
        ref_w, ref_h = self.size if self.size is not None else (width, height)
        cx = (ref_w - 1) / 2.0 if self.cx is None else self.cx
        cy = (ref_h - 1) / 2.0 if self.cy is None else self.cy
        K = np.array([[self.fx, self.skew, cx], [0, self.fy, cy], [0, 0, 1]], np.float64)
        if (ref_w, ref_h) != (width, height):
            K = scale_K(K, width / ref_w, height / ref_h)
        return K


def _number(value: Any, what: str, positive: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(number) or (positive and number <= 0):
        raise UserError(f"{what} must be a {'positive ' if positive else ''}number, got {value!r}")
    return number


def parse_intrinsics(obj: Any, where: str = "intrinsics") -> IntrinsicsSpec:
    """An :class:`IntrinsicsSpec` from parsed JSON: a 3×3 list ``K``, ``{"K": 3×3}``, or
    ``{"fx", "fy", "cx", "cy"}`` (``fy`` defaults to ``fx``, ``cx``/``cy`` to the centre);
    optional ``"width"``/``"height"`` name the image size K is for."""
    size = None
    if isinstance(obj, Mapping) and obj.get("width") is not None:
        w = _number(obj.get("width"), f"{where}: width", positive=True)
        h = _number(obj.get("height"), f"{where}: height", positive=True)
        size = (int(w), int(h))
    if isinstance(obj, Mapping) and "K" in obj:
        obj = obj["K"]
    if isinstance(obj, Mapping):
        if "fx" not in obj:
            raise UserError(
                f"{where}: expected a 3x3 K, {{'K': ...}} or {{'fx', 'fy', 'cx', 'cy'}}"
            )
        fx = _number(obj["fx"], f"{where}: fx", positive=True)
        fy = _number(obj.get("fy", fx), f"{where}: fy", positive=True)
        cx = None if obj.get("cx") is None else _number(obj["cx"], f"{where}: cx")
        cy = None if obj.get("cy") is None else _number(obj["cy"], f"{where}: cy")
        return IntrinsicsSpec(fx, fy, cx, cy, 0.0, size)
    try:
        K = np.asarray(obj, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"{where}: K must be a 3x3 array of numbers") from None
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise UserError(f"{where}: K must be a 3x3 array of finite numbers, got {obj!r}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise UserError(f"{where}: K must be [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    return IntrinsicsSpec(K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], size)


def load_intrinsics(path: PathLike) -> IntrinsicsSpec:
    """Read an intrinsics JSON file (formats of :func:`parse_intrinsics`)."""
    return parse_intrinsics(io.read_json(path), where=str(path))


def resolve_intrinsics(
    path: PathLike | None,
    width: int,
    height: int,
    fov: float | None = None,
    spec: IntrinsicsSpec | None = None,
    use_exif: bool = True,
) -> tuple[np.ndarray, str]:
    """``(K 3×3, source)`` for one image: ``spec`` (JSON), else ``fov``, else the file's EXIF
    35 mm focal length, else the documented default. ``source`` names the choice."""
    if spec is not None:
        return spec.for_size(width, height), spec.source
    if fov is not None:
        return intrinsics_from_fov(width, height, fov), f"fov {fov:g} deg"
    if use_exif and path is not None:
        K = intrinsics_from_exif(path, width, height)
        if K is not None:
            return K, f"exif (35 mm equivalent {exif_focal_35mm(path):g} mm)"
    return default_intrinsics(width, height), "default (fx = fy = 0.58 W, centred)"
