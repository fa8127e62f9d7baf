"""Inference: one photo → water mask, plane, plane-completed depth and point cloud.

The :class:`Predictor` holds the three trained networks (segmentation, depth, pose) and runs
the paper's inference pipeline (Algorithm 1 without the loss) at a fixed *network size*:

1. the image is resized to the network size (bilinear, antialiased, as in training) and ``K``
   with it (:func:`reflectdepth.geometry.scale_intrinsics`);
2. the segmentation net gives the water probability (threshold 0.5) — or the user's mask;
3. the depth net predicts the depth of ``I_real``; the pose net reads ``(I_real, I_flip)`` and
   gives the mirror pose and the water plane ``n·X = d``;
4. the network depth is resized bilinearly to the INPUT resolution (as in the paper's
   evaluation), and water pixels get the depth of the plane computed at the input resolution
   with the input ``K`` (:func:`reflectdepth.geometry.plane_depth`), clipped to the depth
   net's ``max_depth``.

Units: depth and ``d`` share one scale. With the ``mirror`` pose head and its distance fixed
to 1 the model's unit is the camera height; a known camera height ``h`` (metres) turns the
result into metres with ``scale = h / d``. :class:`Prediction` says which unit it holds.

Optional test-time refinement (``refine_steps``) fine-tunes copies of the depth and pose nets
on the input image itself with the training loss (:meth:`DepthSystem.shared_step
<reflectdepth.training.depth.DepthSystem.shared_step>`; Adam for depth, SGD for pose).

This module also holds what the ``predict`` command needs around the Predictor: intrinsics
from a field of view, a JSON file or EXIF, image discovery in folders, and
:func:`save_prediction`, which writes all outputs of one image or none of them.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib.resources
import logging
import math
import os
import shutil
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth import geometry, io
from reflectdepth.errors import UserError

log = logging.getLogger(__name__)

PathLike = str | os.PathLike

#: Smallest image side (pixels) accepted, for the input and for the network size: the
#: PoseNet's ResNet18 reduces by 32 and the U-Net pads to a multiple of 16.
MIN_SIDE = 32
DEFAULT_THRESHOLD = 0.5
RUNTIMES = ("torch", "onnx")
PRECISIONS = ("fp32", "bf16", "fp16")
PLANE_SOURCES = ("network", "reflection")
LEVEL_SOURCES = ("network", "photometric", "stereo")
REFINE_OBJECTIVES = ("photometric", "stereo")
FUSE_SOURCES = ("none", "stereo")
#: ``precision="auto"``: bf16 where the device has native bf16 (and the torch runtime runs
#: the networks), else fp32 -- :func:`resolve_precision`.
AUTO_PRECISION = "auto"
DEFAULT_WEIGHTS = "weights/default.safetensors"
#: Default DepthNet Adam learning rate of ``--refine``. Measured on the first 20 test scenes
#: from the shipped model (BENCHMARKS.md): 50 steps at 1e-5 lower the entire-image AbsRel
#: 0.169 -> 0.139, while 100 steps at the training lr (2e-4) raise it to 0.424.
REFINE_LR = 1e-5
#: Adam learning rate of ``refine="stereo"`` (the adaptation objective on one photo).
REFINE_STEREO_LR = 1e-4
NO_DEFAULT_MODEL = (
    "no shipped default model found; pass --weights PATH (train one with `make weights`)"
)


# --------------------------------------------------------------------------------------------
# intrinsics


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """``K`` (3×3, pixels) for a horizontal field of view in degrees, square pixels, centred.

    ``fx = fy = (W / 2) / tan(fov / 2)`` (the FOV spans the W pixel edges), ``cx = (W-1)/2``,
    ``cy = (H-1)/2``.
    """
    if not (0.0 < fov_deg < 180.0):
        raise UserError(f"--fov must be in (0, 180) degrees, got {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """The documented default (DESIGN §2): ``fx = fy = 0.58·W``, centred; 3×3 float64."""
    return geometry.default_intrinsics(width, height, dtype=torch.float64)[0].numpy()


def exif_focal_35mm(path: PathLike) -> float | None:
    """``FocalLengthIn35mmFilm`` (EXIF tag 41989, millimetres) of an image file, or ``None``."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.format == "PNG":  # PNG's getexif() decodes all pixels to look past IDAT
                exif = Image.Exif()
                if "exif" in im.info:
                    exif.load(im.info["exif"])
            else:
                exif = im.getexif()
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
            K_t = torch.as_tensor(K)[None]
            K = geometry.scale_intrinsics(K_t, width / ref_w, height / ref_h)[0].numpy()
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


# --------------------------------------------------------------------------------------------
# the result


@dataclasses.dataclass
class Prediction:
    """Result of :meth:`Predictor.predict` for one image of ``H × W`` pixels.

    Attributes:
        depth: ``float32 (H, W)`` plane-completed z-depth in ``unit`` (0 = none).
        mask: ``bool (H, W)`` water mask used (predicted or the user's).
        water_prob: ``float32 (H, W)`` water probability (the user's mask as 0/1 when given).
        network_depth: ``float32 (H, W)`` depth-net output resized to ``(H, W)``, before the
            plane completion, in ``unit``.
        normal: ``(3,)`` unit water-plane normal, camera frame (OpenCV, camera → water).
        distance: camera-to-plane distance in ``unit`` (``= camera_height`` when given).
        K: ``(3, 3)`` intrinsics of the input image, pixels.
        scale: factor applied to the model's output (``camera_height / d_model``, else 1).
        unit: ``"m"`` with a camera height, else ``"relative"``.
        unit_description: what the unit is (e.g. camera heights for the mirror pose with a
            fixed unit distance).
        camera_height: metres, or ``None``.
        mask_source: ``"predicted"`` or ``"user"``.
        network_size: ``(W, H)`` the networks ran at.
        refine_steps: test-time refinement steps run (0 = none).
        info: extras (refinement losses...).
        plane_source: where ``normal`` came from: ``"network"`` (the pose net),
            ``"reflection"`` (:mod:`reflectdepth.reflection_plane`) or ``"given"``.
        plane_checks: what the plausibility check of the plane
            (:func:`~reflectdepth.reflection_plane.check_plane_normal`) found, one line
            each: ``"reflection rejected: REASON"`` (the pose net's normal used instead),
            ``"reflection unavailable: WHY"`` (too few matches) or ``"network implausible:
            REASON"`` (the pose net's normal, used but failing the roll or horizon check);
            empty when nothing failed.
        rejected_normal: the reflection estimate that failed the check (``"normal"``,
            ``"reasons"``, ``"roll_deg"``, ``"above_horizon"``, ``"disagreement_deg"``),
            else ``None``.
        level_source: the dry depth's overall level: ``"network"`` (its own),
            ``"photometric"`` (rescaled to the photo's level,
            :mod:`reflectdepth.reflection_level`) or ``"stereo"`` (rescaled to the median
            of the reflection's stereo depth, :mod:`reflectdepth.mirror_stereo`).
        fused_pixels: dry pixels whose stereo depth corrected the network depth
            (``fuse="stereo"``, :func:`~reflectdepth.mirror_stereo.stereo_correction`);
            0 = no fusion.
    """

    depth: np.ndarray
    mask: np.ndarray
    water_prob: np.ndarray
    network_depth: np.ndarray
    normal: np.ndarray
    distance: float
    K: np.ndarray
    scale: float
    unit: str
    unit_description: str
    camera_height: float | None
    mask_source: str
    network_size: tuple[int, int]
    refine_steps: int = 0
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    plane_source: str = "network"
    level_source: str = "network"
    plane_checks: list[str] = dataclasses.field(default_factory=list)
    rejected_normal: dict[str, Any] | None = None
    fused_pixels: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` of the input image."""
        return int(self.depth.shape[1]), int(self.depth.shape[0])

    def to_json(self) -> dict[str, Any]:
        """JSON-serialisable summary: plane, K, scale and unit, sizes, depth range."""
        valid = self.depth[self.depth > 0]
        return {
            "image_size": list(self.size),
            "network_size": list(self.network_size),
            "K": self.K.tolist(),
            "plane": {
                "normal": [float(v) for v in self.normal],
                "distance": float(self.distance),
                "unit": self.unit,
                "convention": "n.X = d, camera frame x right, y down, z forward",
                "normal_source": self.plane_source,
                "checks": list(self.plane_checks),
                "rejected_normal": self.rejected_normal,
            },
            "scale": float(self.scale),
            "unit": self.unit,
            "unit_description": self.unit_description,
            "camera_height": self.camera_height,
            "mask_source": self.mask_source,
            "water_fraction": float(self.mask.mean()),
            "depth_range": [float(valid.min()), float(valid.max())] if valid.size else None,
            "depth_level": self.level_source,
            "stereo_fusion_pixels": int(self.fused_pixels),
            "refine_steps": self.refine_steps,
            **({"refine": self.info} if self.info else {}),
        }


# --------------------------------------------------------------------------------------------
# the predictor


def _asimage_to_uint8(image: Any, where: str) -> np.ndarray:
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


def _check_size(width: int, height: int, where: str) -> None:
    if width < MIN_SIDE or height < MIN_SIDE:
        raise UserError(
            f"{where}: image is {width}x{height} pixels, too small for the networks "
            f"(at least {MIN_SIDE}x{MIN_SIDE})"
        )


def _check_K(K: Any, where: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise UserError(f"{where}: K must be a finite 3x3 matrix with fx, fy > 0")
    return K


def default_weights_path() -> Path:
    """The shipped default model (``reflectdepth/weights/default.safetensors``)."""
    return Path(str(importlib.resources.files("reflectdepth").joinpath(DEFAULT_WEIGHTS)))


def resolve_device(device: str | torch.device) -> torch.device:
    """``torch.device`` for ``device``; :class:`UserError` when it is unknown or unavailable."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise UserError(f"--device: unknown device {device!r} (use cpu or cuda)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available")
    return dev


def resolve_precision(precision: str, device: str | torch.device, runtime: str = "torch") -> str:
    """The network arithmetic that ``precision`` means on ``device``.

    ``"auto"`` is ``"bf16"`` when the device has native bf16 (:func:`runtime.native_bf16`:
    AVX512-BF16/AMX or Arm BF16 CPUs, bf16-capable GPUs) and the torch runtime runs the
    networks, else ``"fp32"``. bf16 passed the accuracy gate on the shipped model (AbsRel
    +0.18 %, BENCHMARKS.md "bf16 accuracy gate") at half the time. Other values pass through.
    """
    if precision != AUTO_PRECISION:
        return precision
    from reflectdepth.runtime import native_bf16

    return "bf16" if runtime == "torch" and native_bf16(resolve_device(device)) else "fp32"


def _stereo_level_factors(
    depth_n: torch.Tensor,
    size: tuple[int, int],
    stereo: Sequence[np.ndarray | None],
    factors: torch.Tensor,
    levels: list[str],
) -> list[int]:
    """``level="stereo"``: put in ``factors[i]`` (B, 1, 1, 1) the factor that gives the
    network depth ``depth_n`` (B, 1, h, w; resized to ``size`` = (H, W)) the level of the
    image's stereo depth ``stereo[i]`` (H, W) where it has at least 50 matched pixels, and set
    ``levels[i] = "stereo"``. Returns the other images' indices: they take the photometric
    level (``levels[i]`` set so)."""
    from reflectdepth.mirror_stereo import stereo_level_factor

    depth = F.interpolate(depth_n, size=size, mode="bilinear", align_corners=False)
    sweep = []
    for i, found in enumerate(stereo):
        factor = None
        if found is not None:
            factor = stereo_level_factor(depth[i, 0].float().cpu().numpy(), found)
        if factor is None:
            sweep.append(i)
            levels[i] = "photometric"
        else:
            factors[i] = factor
            levels[i] = "stereo"
    return sweep


def _fuse_stereo(depth: torch.Tensor, stereo: Sequence[np.ndarray | None]) -> list[int]:
    """``fuse="stereo"``: correct ``depth`` (B, 1, H, W) in place towards each image's stereo
    depth ``stereo[i]`` (H, W; :func:`~reflectdepth.mirror_stereo.stereo_correction`).
    Returns the matched pixels per image (0 where there is no stereo)."""
    from reflectdepth.mirror_stereo import stereo_correction

    pixels = []
    for i, found in enumerate(stereo):
        if found is None or not (found > 0).any():
            pixels.append(0)
            continue
        corrected = stereo_correction(depth[i, 0].float().cpu().numpy(), found)
        depth[i, 0] = torch.from_numpy(corrected).to(depth)
        pixels.append(int((found > 0).sum()))
    return pixels


class Predictor:
    """Image → :class:`Prediction` with the three networks (see the module docstring).

    Build it with :meth:`from_weights`. The caller picks the device; the networks stay in
    eval mode and run under ``torch.inference_mode()``.

    Args:
        networks: ``{"depth": DepthNet, "pose": PoseNet, "segmentation": SegmentationNet}``;
            without a segmentation net every call needs a user mask.
        network_size: ``(W, H)`` the networks run at; ``None`` = each input's own size.
        threshold: water probability at and above which a pixel is water.
        config: the weights' JSON config (its ``train_config`` gives the refinement loss).
        source: where the weights came from (recorded in outputs).
        device: torch device.
        runtime: ``"torch"`` or ``"onnx"`` (the networks exported in memory and run by
            onnxruntime, :mod:`reflectdepth.runtime`; refinement still uses torch).
        precision: ``"fp32"``, ``"bf16"`` (autocast; CPUs with native bf16, recent GPUs),
            ``"fp16"`` (CUDA autocast) for the network forwards, or ``"auto"``
            (:func:`resolve_precision`); geometry stays float32. ``self.precision`` is the
            resolved value.
        channels_last: run the networks in the channels-last memory format.
        compile: ``torch.compile`` the networks (inductor with freezing; the first call of
            each input size compiles, seconds to minutes).
        plane: where the water plane's normal comes from: ``"network"`` (the pose net, the
            paper) or ``"reflection"`` (:mod:`reflectdepth.reflection_plane`: the epipole of
            the photo and its reflection, from SIFT matches; the pose net's normal where
            fewer than 4 matches agree, or where the estimate fails
            :func:`~reflectdepth.reflection_plane.check_plane_normal`: a horizon rolled
            beyond 10°, water above its horizon, or too far from the pose net's normal —
            recorded in :attr:`Prediction.plane_checks`). The pose net's normal, when used,
            is checked too (roll, horizon) and flagged, not replaced. The distance (the
            scale) is the pose net's either way; a ``plane_normal`` given to
            :meth:`predict` overrides both (and is not checked).
        level: the dry depth's overall level: ``"network"`` (the depth net's own),
            ``"photometric"`` (each photo's level from a plane sweep of its reflection,
            :mod:`reflectdepth.reflection_level`) or ``"stereo"`` (the median of the
            reflection's stereo depth of the dry pixels, :mod:`reflectdepth.mirror_stereo`,
            where the normal is the reflection's or given and 50 pixels match; the
            photometric level elsewhere).
        refine: the objective of test-time refinement: ``"photometric"`` (the paper's loop,
            the training loss of :class:`~reflectdepth.training.depth.DepthSystem`) or
            ``"stereo"`` (:func:`~reflectdepth.training.adapt_objective.refine_depth_net`:
            the photo's reflection stereo depth, the network's own shape kept elsewhere).
        fuse: ``"stereo"`` corrects the dry depth towards the reflection's stereo depth
            where it has matches (:func:`~reflectdepth.mirror_stereo.stereo_correction`, a
            smooth factor; photos whose normal is the pose net's are left alone), after the
            level; ``"none"`` leaves the network's depth as it is.

    The defaults of precision, channels-last and compile are the measured winners of
    ``reflectdepth bench`` on CPU (BENCHMARKS.md, "Performance" sections).
    """

    def __init__(
        self,
        networks: Mapping[str, torch.nn.Module],
        network_size: tuple[int, int] | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        config: Mapping[str, Any] | None = None,
        source: Sequence[str] = (),
        device: str | torch.device = "cpu",
        *,
        runtime: str = "torch",
        precision: str = "fp32",
        channels_last: bool = False,
        compile: bool = False,
        plane: str = "network",
        level: str = "network",
        refine: str = "photometric",
        fuse: str = "none",
    ) -> None:
        missing = [name for name in ("depth", "pose") if name not in networks]
        if missing:
            raise UserError(
                f"{', '.join(source) or 'weights'}: no {' or '.join(missing)} network in the "
                "weights (a predictor needs depth + pose, and segmentation unless --mask is given)"
            )
        if network_size is not None:
            network_size = (int(network_size[0]), int(network_size[1]))
            _check_size(*network_size, "network size")
        if not 0.0 < threshold < 1.0:
            raise UserError(f"threshold must be in (0, 1), got {threshold}")
        self.device = resolve_device(device)
        self.depth_net = networks["depth"].to(self.device).eval()
        self.pose_net = networks["pose"].to(self.device).eval()
        seg = networks.get("segmentation")
        self.seg_net = None if seg is None else seg.to(self.device).eval()
        self.network_size = network_size
        self.threshold = float(threshold)
        self.config = dict(config or {})
        self.source = [str(s) for s in source]
        if runtime not in RUNTIMES:
            raise UserError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
        precision = resolve_precision(precision, self.device, runtime)
        if precision not in PRECISIONS or (precision == "fp16" and self.device.type != "cuda"):
            raise UserError(
                f"precision must be one of {', '.join(PRECISIONS)} or {AUTO_PRECISION} "
                f"(fp16 on CUDA only), got {precision!r} on {self.device}"
            )
        self.runtime, self.precision = runtime, precision
        if plane not in PLANE_SOURCES:
            raise UserError(f"plane must be one of {', '.join(PLANE_SOURCES)}, got {plane!r}")
        self.plane = plane
        if level not in LEVEL_SOURCES:
            raise UserError(f"level must be one of {', '.join(LEVEL_SOURCES)}, got {level!r}")
        self.level = level
        if refine not in REFINE_OBJECTIVES:
            raise UserError(f"refine must be one of {', '.join(REFINE_OBJECTIVES)}, got {refine!r}")
        self.refine = refine
        if fuse not in FUSE_SOURCES:
            raise UserError(f"fuse must be one of {', '.join(FUSE_SOURCES)}, got {fuse!r}")
        self.fuse = fuse
        self.channels_last, self.compile = bool(channels_last), bool(compile)
        self._infer = self._inference_networks()

    @classmethod
    def from_weights(
        cls,
        path: PathLike | Sequence[PathLike] | None = None,
        device: str | torch.device = "cpu",
        network_size: tuple[int, int] | None = None,
        threshold: float | None = None,
        **options: Any,
    ) -> Predictor:
        """Load a predictor from exported weights (``NAME.safetensors`` + ``NAME.json``).

        ``path``: one export holding segmentation + depth + pose, or several exports whose
        networks are merged (e.g. a segmentation run and a depth run; later ones win);
        ``None`` = the shipped default model. Weights load strictly (a mismatch or a corrupt
        file raises :class:`UserError` naming the file). ``network_size`` overrides the size
        the depth network was trained at (the export's ``input_size``). ``options``:
        ``runtime``, ``precision``, ``channels_last``, ``compile`` of :class:`Predictor`.
        """
        from reflectdepth.training.export import load_merged

        if path is None:
            default = default_weights_path()
            if not default.is_file():
                raise UserError(NO_DEFAULT_MODEL)
            paths: list[PathLike] = [default]
        elif isinstance(path, str | os.PathLike):
            paths = [path]
        else:
            paths = list(path)
        networks, config = load_merged(paths)
        size = network_size
        if size is None and config.get("input_size"):
            size = tuple(int(v) for v in config["input_size"])
        train = config.get("train_config") or {}
        if threshold is None:
            threshold = float(train.get("seg_threshold", train.get("threshold", DEFAULT_THRESHOLD)))
        # defaults: the bundle's "predict" entry, else what the model was trained with (a
        # model trained on the reflection plane or the photometric level uses it)
        defaults = config.get("predict") or {}
        if options.get("plane") is None:
            trained_on = train.get("pose_source") == "reflection"
            options["plane"] = defaults.get("plane", "reflection" if trained_on else "network")
        if options.get("level") is None:
            options["level"] = str(defaults.get("level", train.get("depth_level", "network")))
        if options.get("refine") is None:
            options["refine"] = str(defaults.get("refine", "photometric"))
        if options.get("fuse") is None:
            options["fuse"] = str(defaults.get("fuse", "none"))
        return cls(networks, size, threshold, config, [str(p) for p in paths], device, **options)

    # ------------------------------------------------------------------ description

    @property
    def unit_description(self) -> str:
        """What a relative depth of this model measures."""
        pose = getattr(self.pose_net, "config", {})
        if pose.get("head") == "mirror" and pose.get("distance") == "fixed":
            return "camera heights (mirror pose, plane distance fixed to 1)"
        return (
            "model units (depth and plane distance share one scale; depth / distance is "
            "in camera heights)"
        )

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable description of the model (recorded next to outputs)."""
        return {
            "weights": self.source,
            "network_size": list(self.network_size) if self.network_size else None,
            "threshold": self.threshold,
            "networks": {
                name: dict(getattr(net, "config", {}))
                for name, net in (
                    ("segmentation", self.seg_net),
                    ("depth", self.depth_net),
                    ("pose", self.pose_net),
                )
                if net is not None
            },
            "device": str(self.device),
            "runtime": self.runtime,
            "precision": self.precision,
            "plane": self.plane,
            "level": self.level,
            "fuse": self.fuse,
        }

    # ------------------------------------------------------------------ prediction

    def predict(
        self,
        image: np.ndarray | PathLike,
        K: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        camera_height: float | None = None,
        refine_steps: int = 0,
        *,
        plane_normal: Sequence[float] | None = None,
        refine_lr: float | None = None,
        progress: bool = False,
    ) -> Prediction:
        """Depth, mask and plane of one image (module docstring for the steps).

        Args:
            image: ``uint8 (H, W, 3)`` RGB (gray, RGBA, 16-bit accepted) or an image file.
            K: ``(3, 3)`` intrinsics of the image at its own resolution, pixels;
                ``None`` = :func:`default_intrinsics`.
            mask: ``bool (H, W)`` water mask overriding the segmentation net.
            camera_height: metres above the water: metric output, ``scale = h / d``.
            refine_steps: test-time refinement steps on this image (0 = none).
            plane_normal: ``(3,)`` a known plane normal (e.g. from an IMU) replacing the
                pose net's; the distance stays the model's.
            refine_lr: Adam learning rate of the refinement (default :data:`REFINE_LR`).
            progress: tqdm bar over the refinement steps.
        """
        if refine_steps < 0:
            raise UserError(f"refine steps must be >= 0, got {refine_steps}")
        _check_heights([camera_height])
        if refine_steps == 0:
            return self.predict_batch(
                [image],
                None if K is None else [K],
                None if mask is None else [mask],
                [camera_height],
                None if plane_normal is None else [plane_normal],
            )[0]
        rgb, where = self._load(image)
        x, K_in, user_mask = self._inputs([rgb], [K], [mask], where)
        x_n, K_n, user_mask_n = self._to_network(x, K_in.float(), user_mask)
        with torch.inference_mode():
            prob_n = self._segment(x_n, user_mask_n)
        mask_n = (prob_n >= self.threshold).float().clone()  # a normal (non-inference) tensor
        if self.refine == "stereo":
            first = self._predict_tensors(x, K_in, user_mask, [None], [plane_normal])[0]
            depth_net, info = self._refine_stereo(
                rgb, first, x_n, mask_n, refine_steps, refine_lr, progress
            )
            pose_net = self._infer["pose"]
        else:
            depth_net, pose_net, info = self._refine(
                x_n, K_n, mask_n, refine_steps, refine_lr, progress
            )
        pred = self._predict_tensors(
            x, K_in, user_mask, [camera_height], [plane_normal], depth_net, pose_net
        )[0]
        pred.refine_steps, pred.info = refine_steps, info
        return pred

    def predict_batch(
        self,
        images: Sequence[np.ndarray | PathLike],
        Ks: Sequence[np.ndarray | None] | None = None,
        masks: Sequence[np.ndarray | None] | None = None,
        camera_heights: Sequence[float | None] | None = None,
        plane_normals: Sequence[Sequence[float] | None] | None = None,
    ) -> list[Prediction]:
        """:meth:`predict` (without refinement) for several images of ONE size, batched.

        Each list has one entry per image (``None`` entries: the defaults of :meth:`predict`).
        """
        if len(images) == 0:
            raise UserError("no images to predict")
        if camera_heights is not None:
            _check_heights(camera_heights)
        loaded = [self._load(im) for im in images]
        rgbs = [rgb for rgb, _ in loaded]
        where = loaded[0][1] if len(loaded) == 1 else "images"
        if len({r.shape for r in rgbs}) > 1:
            raise UserError("predict_batch: all images must have the same size")
        x, K_in, user_mask = self._inputs(rgbs, Ks, masks, where)
        n = len(rgbs)
        heights = list(camera_heights) if camera_heights is not None else [None] * n
        normals = list(plane_normals) if plane_normals is not None else [None] * n
        return self._predict_tensors(x, K_in, user_mask, heights, normals)

    # ------------------------------------------------------------------ internals

    def _load(self, image: np.ndarray | PathLike) -> tuple[np.ndarray, str]:
        if isinstance(image, str | os.PathLike):
            return io.read_image(image), str(image)
        return _asimage_to_uint8(image, "image"), "image"

    def _inputs(
        self,
        rgbs: Sequence[np.ndarray],
        Ks: Sequence[np.ndarray | None] | None,
        masks: Sequence[np.ndarray | None] | None,
        where: str,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Batched input tensors at the input resolution: image ``(B, 3, H, W)`` in [0, 1],
        ``K`` ``(B, 3, 3)``, user mask ``(B, 1, H, W)`` (or ``None``)."""
        n = len(rgbs)
        if n == 0:
            raise UserError("no images to predict")
        h, w = rgbs[0].shape[:2]
        _check_size(w, h, where)
        Ks = list(Ks) if Ks is not None else [None] * n
        masks = list(masks) if masks is not None else [None] * n
        if len(Ks) != n or len(masks) != n:
            raise ValueError("one K and one mask entry (or None) per image")
        K_list = [default_intrinsics(w, h) if K is None else _check_K(K, where) for K in Ks]
        x = torch.from_numpy(np.stack(rgbs)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
        K_t = torch.as_tensor(np.stack(K_list), dtype=torch.float64, device=self.device)
        if all(m is None for m in masks):
            if self.seg_net is None:
                raise UserError(
                    f"{', '.join(self.source) or 'weights'}: no segmentation network; "
                    "pass a water mask (--mask PATH)"
                )
            return x, K_t, None
        if any(m is None for m in masks):
            raise ValueError("give a mask for every image of a batch or for none")
        stacked = []
        for m in masks:
            m = np.asarray(m)
            if m.shape != (h, w):
                size = f"{m.shape[1]}x{m.shape[0]}" if m.ndim == 2 else str(m.shape)
                raise UserError(f"mask of size {size} does not match the image ({where}, {w}x{h})")
            stacked.append(m != 0)
        user = torch.from_numpy(np.stack(stacked)[:, None]).to(self.device).float()
        return x, K_t, user

    def _net_size(self, width: int, height: int) -> tuple[int, int]:
        return self.network_size if self.network_size is not None else (width, height)

    def _to_network(
        self, x: torch.Tensor, K: torch.Tensor, user_mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Resize image (bilinear, antialiased, as training does), K and mask (nearest) to the
        network size."""
        h, w = x.shape[-2:]
        net_w, net_h = self._net_size(w, h)
        if (net_w, net_h) == (w, h):
            return x, K, user_mask
        x_n = F.interpolate(
            x, size=(net_h, net_w), mode="bilinear", align_corners=False, antialias=True
        ).clamp(0.0, 1.0)
        K_n = geometry.scale_intrinsics(K, net_w / w, net_h / h)
        mask_n = None
        if user_mask is not None:
            mask_n = F.interpolate(user_mask, size=(net_h, net_w), mode="nearest-exact")
        return x_n, K_n, mask_n

    def _inference_networks(self) -> dict[str, Any]:
        """The callables that run the networks for :meth:`predict` (runtime, format, compile)."""
        nets = {"segmentation": self.seg_net, "depth": self.depth_net, "pose": self.pose_net}
        nets = {k: v for k, v in nets.items() if v is not None}
        if self.runtime == "onnx":
            from reflectdepth.export import onnx_runtime_networks

            return onnx_runtime_networks(nets, self.device)
        if self.channels_last:
            for net in nets.values():
                net.to(memory_format=torch.channels_last)
        if self.compile:
            return {k: torch.compile(v, options={"freezing": True}) for k, v in nets.items()}
        return nets

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "fp32" or self.runtime == "onnx":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float16
        return torch.autocast(self.device.type, dtype=dtype)

    def _format(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def _segment(self, x_n: torch.Tensor, user_mask_n: torch.Tensor | None) -> torch.Tensor:
        if user_mask_n is not None:
            return user_mask_n
        with self._autocast():
            return self._infer["segmentation"](self._format(x_n)).prob.float()

    def _networks_forward(
        self,
        depth_net: torch.nn.Module,
        pose_net: torch.nn.Module,
        x_n: torch.Tensor,
        K_n: torch.Tensor,
        mask_n: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Network depth ``(B, 1, h, w)`` and the pose dict, as in training."""
        x_n, mask_n = self._format(x_n), self._format(mask_n)
        with self._autocast():
            depth = depth_net(x_n, mask_n).depth.float()
            real = x_n * (1.0 - mask_n)
            virtual = geometry.flip_vertical(x_n, K_n)
            return depth, pose_net(real, virtual)

    def _predict_tensors(
        self,
        x: torch.Tensor,
        K: torch.Tensor,
        user_mask: torch.Tensor | None,
        camera_heights: Sequence[float | None],
        plane_normals: Sequence[Sequence[float] | None],
        depth_net: torch.nn.Module | None = None,
        pose_net: torch.nn.Module | None = None,
    ) -> list[Prediction]:
        depth_net = self._infer["depth"] if depth_net is None else depth_net
        pose_net = self._infer["pose"] if pose_net is None else pose_net
        b, _, h, w = x.shape
        with torch.inference_mode():
            x_n, K_n, user_mask_n = self._to_network(x, K.float(), user_mask)
            prob_n = self._segment(x_n, user_mask_n)
            mask_n = (prob_n >= self.threshold).float()
            depth_n, pose = self._networks_forward(depth_net, pose_net, x_n, K_n, mask_n)
            normal, distance = pose["normal"].float(), pose["distance"].float()
            if any(n is not None for n in plane_normals):
                normal = normal.clone()
                for i, n in enumerate(plane_normals):
                    if n is not None:
                        normal[i] = _unit_normal(n).to(normal)
            if user_mask is not None:
                prob, mask = user_mask, user_mask > 0.5
            else:
                prob = F.interpolate(prob_n, size=(h, w), mode="bilinear", align_corners=False)
                mask = prob >= self.threshold
            sources = ["given" if n is not None else "network" for n in plane_normals]
            checks: list[list[str]] = [[] for _ in range(b)]
            rejected: list[dict[str, Any] | None] = [None] * b
            if self.plane == "reflection":
                normal = normal.clone()
                for i, given in enumerate(plane_normals):
                    if given is None:
                        sources[i], checks[i], rejected[i] = self._reflection_normal(
                            x[i], mask[i, 0], K[i], normal, i
                        )
            for i, source in enumerate(sources):
                if source == "network":
                    checks[i] += _network_checks(normal[i], mask[i, 0], K[i])
            levels = [self.level] * b
            stereo: list[np.ndarray | None] = [None] * b
            if self.level == "stereo" or self.fuse == "stereo":
                stereo = self._stereo_maps(x, mask, K, normal, distance, sources)
            if self.level in ("photometric", "stereo"):
                factors = torch.ones_like(depth_n[:, :1, :1, :1])
                sweep = list(range(b))  # the images that take the photometric level
                if self.level == "stereo":
                    sweep = _stereo_level_factors(depth_n, (h, w), stereo, factors, levels)
                if sweep:
                    mask_small = F.interpolate(mask.float(), size=x_n.shape[-2:], mode="area")
                    factors[sweep] = self._level_factors(
                        x_n[sweep], mask_small[sweep] > 0.5, K_n[sweep], normal[sweep],
                        distance[sweep], depth_n[sweep],
                    )  # fmt: skip
                depth_n = depth_n * factors
            depth = F.interpolate(depth_n, size=(h, w), mode="bilinear", align_corners=False)
            fused = [0] * b
            if self.fuse == "stereo":
                fused = _fuse_stereo(depth, stereo)
            completed = geometry.complete_with_plane(
                depth, mask, normal, distance, K.float(),
                float(getattr(depth_net, "max_depth", math.inf)),
            )  # fmt: skip

        out = []
        for i in range(b):
            hgt = camera_heights[i]
            d = float(distance[i])
            scale = 1.0 if hgt is None else float(hgt) / d
            out.append(
                Prediction(
                    depth=(completed[i, 0].cpu().numpy() * scale).astype(np.float32),
                    mask=mask[i, 0].cpu().numpy().astype(bool),
                    water_prob=prob[i, 0].float().cpu().numpy().astype(np.float32),
                    network_depth=(depth[i, 0].cpu().numpy() * scale).astype(np.float32),
                    normal=normal[i].double().cpu().numpy(),
                    distance=d * scale,
                    K=K[i].double().cpu().numpy(),
                    scale=scale,
                    unit="relative" if hgt is None else "m",
                    unit_description=(
                        self.unit_description
                        if hgt is None
                        else f"metres (scale = camera height {hgt:g} m / plane distance)"
                    ),
                    camera_height=None if hgt is None else float(hgt),
                    mask_source="predicted" if user_mask is None else "user",
                    network_size=(int(x_n.shape[-1]), int(x_n.shape[-2])),
                    plane_source=sources[i],
                    level_source=levels[i],
                    plane_checks=checks[i],
                    rejected_normal=rejected[i],
                    fused_pixels=fused[i],
                )
            )
        return out

    def _stereo_maps(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        K: torch.Tensor,
        normal: torch.Tensor,
        distance: torch.Tensor,
        sources: Sequence[str],
    ) -> list[np.ndarray | None]:
        """The reflection's stereo depth (H, W; 0 = no match; in plane distances times
        ``distance``) of each image ``x`` (B, 3, H, W) with ``mask`` (B, 1, H, W) and ``K``,
        through the plane ``normal`` at ``distance``
        (:func:`~reflectdepth.mirror_stereo.mirror_stereo_depth`), where the normal came
        from the reflection or was given; ``None`` for the others."""
        from reflectdepth.mirror_stereo import mirror_stereo_depth

        maps: list[np.ndarray | None] = []
        for i, source in enumerate(sources):
            if source not in ("reflection", "given"):
                maps.append(None)
                continue
            maps.append(
                mirror_stereo_depth(
                    image_to_uint8(x[i]), mask[i, 0].cpu().numpy(), K[i].double().cpu().numpy(),
                    normal[i].double().cpu().numpy(), distance=float(distance[i]),
                ).depth
            )  # fmt: skip
        return maps

    def _reflection_normal(
        self, x: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, normal: torch.Tensor, i: int
    ) -> tuple[str, list[str], dict[str, Any] | None]:
        """Put the reflection estimate of image ``x`` (3, H, W; water ``mask`` (H, W), ``K``
        (3, 3)) in ``normal[i]`` when it passes the plausibility check against the mask and
        the pose net's ``normal[i]``. Returns which normal image ``i`` got (``"reflection"``
        or ``"network"``), the :attr:`Prediction.plane_checks` lines and the rejected
        estimate (:attr:`Prediction.rejected_normal`)."""
        from reflectdepth.reflection_plane import check_plane_normal, estimate_plane_normal

        rgb = image_to_uint8(x)
        mask_np, K_np = mask.cpu().numpy(), K.double().cpu().numpy()
        estimate = estimate_plane_normal(rgb, mask_np, K_np)
        if estimate.normal is None:
            why = f"{estimate.inliers} of {estimate.matches} reflection matches agree (need 4)"
            return "network", [f"reflection unavailable: {why}"], None
        check = check_plane_normal(estimate.normal, mask_np, K_np, normal[i].double().cpu().numpy())
        if not check.passed:
            rejected = {
                "normal": [float(v) for v in estimate.normal],
                "reasons": list(check.reasons),
                "roll_deg": check.roll_deg,
                "above_horizon": check.above_horizon,
                "disagreement_deg": check.disagreement_deg,
            }
            return "network", [f"reflection rejected: {r}" for r in check.reasons], rejected
        normal[i] = torch.from_numpy(estimate.normal).to(normal)
        return "reflection", [], None

    def _level_factors(
        self,
        x_n: torch.Tensor,
        mask_n: torch.Tensor,
        K_n: torch.Tensor,
        normal: torch.Tensor,
        distance: torch.Tensor,
        depth_n: torch.Tensor,
    ) -> torch.Tensor:
        """``level="photometric"``: per image the factor ``(B, 1, 1, 1)`` that gives the
        network depth ``depth_n`` (B, 1, h, w) its photo's photometric level through the plane
        ``normal`` (B, 3) at ``distance`` (B,), at network size, with the sweep the model was
        trained with (:func:`~reflectdepth.reflection_level.photometric_level`)."""
        from reflectdepth.reflection_level import level_factors, photometric_level, sweep_options

        R, t = geometry.mirror_pose(normal.float(), torch.ones_like(normal[:, 0]).float())
        train = self.config.get("train_config") or {}
        found = photometric_level(
            x_n.float(), mask_n.float(), K_n.float(), R, t, **sweep_options(train)
        )
        level = found.level * distance.float()
        factors = level_factors(depth_n.float(), mask_n.float(), level, found.supports())
        return factors[:, None, None, None].to(depth_n)

    # ------------------------------------------------------------------ refinement

    def _refine_config(self) -> Any:
        """The training config of the depth model, set up for refinement on one image."""
        from reflectdepth.training.config import config_keys, load_config

        train = dict(self.config.get("train_config") or {})
        keys = set(config_keys("depth"))
        values = {k: v for k, v in train.items() if k in keys}
        depth_cfg = getattr(self.depth_net, "config", {})
        pose_cfg = getattr(self.pose_net, "config", {})
        values.update(
            supervision="self",
            pose_supervision="self",  # no GT plane at test time
            mask_source="gt",  # the mask is given in the batch (predicted or the user's)
            seg_weights=None,
            pretrained_path=None,
            width=depth_cfg.get("width", values.get("width", 64)),
            min_depth=depth_cfg.get("min_depth", values.get("min_depth", 0.1)),
            max_depth=depth_cfg.get("max_depth", values.get("max_depth", 100.0)),
            init_depth=None,
            pose=pose_cfg.get("head", values.get("pose", "mirror")),
            pose_distance=pose_cfg.get("distance", values.get("pose_distance", "fixed")),
        )
        return load_config("depth", overrides=values)

    def _refine_stereo(
        self,
        rgb: np.ndarray,
        first: Prediction,
        x_n: torch.Tensor,
        mask_n: torch.Tensor,
        steps: int,
        lr: float | None,
        progress: bool,
    ) -> tuple[torch.nn.Module, dict[str, Any]]:
        """``refine="stereo"``: a copy of the depth net fine-tuned on one photo with the
        adaptation objective (:func:`~reflectdepth.training.adapt_objective.refine_depth_net`):
        the stereo depth of the photo ``rgb`` (H, W, 3) through the plane of its unrefined
        prediction ``first`` (none when that plane is the pose net's: a doubtful plane gives
        confidently wrong matches), at the network size of ``x_n`` / ``mask_n``."""
        from reflectdepth.mirror_stereo import mirror_stereo_depth
        from reflectdepth.training.adapt_data import stereo_to_network
        from reflectdepth.training.adapt_objective import refine_depth_net
        from reflectdepth.training.config import load_config

        net_h, net_w = x_n.shape[-2:]
        stereo = np.zeros((net_h, net_w), np.float32)
        if first.plane_source != "network":
            found = mirror_stereo_depth(
                rgb, first.mask, first.K, first.normal, distance=first.distance
            )
            stereo = stereo_to_network(found.depth, (net_w, net_h))
        stereo_t = torch.from_numpy(stereo)[None, None].to(x_n) * (1.0 - mask_n)
        adapt_cfg = dict((self.config.get("adapt") or {}).get("config") or {})
        keys = ("stereo_weight", "stereo_level_weight", "prior_weight", "smoothness")
        cfg = load_config("adapt", overrides={k: adapt_cfg[k] for k in keys if k in adapt_cfg})
        batch = {"image": x_n.clone(), "mask": mask_n, "stereo": stereo_t}
        lr = lr or REFINE_STEREO_LR
        try:
            net, info = refine_depth_net(self.depth_net, batch, cfg, steps, lr, progress)
        except FloatingPointError as exc:
            raise UserError(f"refinement diverged: {exc}; use a lower --refine-lr") from None
        info["stereo_pixels"] = int((stereo > 0).sum())
        return net, info

    def _refine(
        self,
        x_n: torch.Tensor,
        K_n: torch.Tensor,
        mask_n: torch.Tensor,
        steps: int,
        lr: float | None,
        progress: bool,
    ) -> tuple[torch.nn.Module, torch.nn.Module, dict[str, Any]]:
        """Copies of the depth and pose nets fine-tuned on one image (paper Algorithm 1).

        The loss is the training loss (``DepthSystem.shared_step``). The copies stay in eval
        mode: BatchNorm keeps its training statistics (one image gives poor batch statistics)
        and the refined function is exactly the one used for the final prediction.
        """
        from reflectdepth.training.adapt_objective import step_range
        from reflectdepth.training.depth import DepthSystem

        cfg = self._refine_config()
        system = DepthSystem(cfg)
        system.depth_net = copy.deepcopy(self.depth_net)
        system.pose_net = copy.deepcopy(self.pose_net)
        system.to(self.device).eval()
        lr = lr or REFINE_LR
        depth_opt = torch.optim.Adam(system.depth_net.parameters(), lr=lr, foreach=True)
        pose_opt = torch.optim.SGD(
            system.pose_net.parameters(), lr=cfg.pose_lr, momentum=cfg.pose_momentum, foreach=True
        )
        batch = {"image": x_n.clone(), "K": K_n.clone(), "mask": mask_n.clone()}
        losses: list[float] = []
        with torch.inference_mode(False), torch.enable_grad():
            for step in step_range(steps, progress):
                try:
                    loss = system.shared_step(batch)["loss"]
                except FloatingPointError as exc:
                    raise UserError(f"refinement diverged at step {step}: {exc}") from None
                if not bool(torch.isfinite(loss)):
                    raise UserError(
                        f"refinement diverged at step {step} (loss {loss.item()}); "
                        "use fewer steps or a lower learning rate"
                    )
                depth_opt.zero_grad(set_to_none=True)
                pose_opt.zero_grad(set_to_none=True)
                loss.backward()
                depth_opt.step()
                pose_opt.step()
                losses.append(float(loss.detach()))
        info = {"loss_first": losses[0], "loss_last": losses[-1], "lr": lr}
        return system.depth_net.eval(), system.pose_net.eval(), info


def _check_heights(heights: Sequence[float | None]) -> None:
    for hgt in heights:
        if hgt is not None and not (math.isfinite(hgt) and hgt > 0):
            raise UserError(f"camera height must be a positive number of metres, got {hgt}")


def image_to_uint8(image: torch.Tensor) -> np.ndarray:
    """Image ``(3, H, W)`` in [0, 1] (any device) → ``uint8 (H, W, 3)`` (exact for 8-bit
    files)."""
    arr = image.detach().permute(1, 2, 0).float().cpu().numpy() * 255.0
    return np.clip(np.rint(arr), 0, 255).astype(np.uint8)


def _network_checks(normal: torch.Tensor, mask: torch.Tensor, K: torch.Tensor) -> list[str]:
    """:attr:`Prediction.plane_checks` lines for the pose net's ``normal`` (3,) of a photo
    with water ``mask`` (H, W) and ``K`` (3, 3): its roll and horizon checks (it is used
    all the same: there is no better normal to fall back to)."""
    from reflectdepth.reflection_plane import check_plane_normal

    check = check_plane_normal(
        normal.double().cpu().numpy(), mask.cpu().numpy(), K.double().cpu().numpy()
    )
    return [f"network implausible: {r}" for r in check.reasons]


def _unit_normal(normal: Sequence[float]) -> torch.Tensor:
    n = torch.as_tensor(np.asarray(normal, dtype=np.float64).reshape(-1))
    if n.numel() != 3 or not torch.isfinite(n).all() or float(n.norm()) < 1e-9:
        raise UserError(f"plane normal must be 3 finite numbers, not all zero, got {normal!r}")
    return (n / n.norm()).float()


# --------------------------------------------------------------------------------------------
# files in, files out


def find_images(inputs: Sequence[PathLike]) -> list[Path]:
    """Image files named by ``inputs`` (files, or folders whose image files are taken, sorted).

    Raises :class:`UserError` for a missing path, a folder without images, or two inputs
    whose outputs would collide (same file name stem).
    """
    files: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            found = sorted(
                p
                for p in path.iterdir()
                if p.is_file()
                and not p.name.startswith(".")
                and p.suffix.lower() in io.IMAGE_SUFFIXES
            )
            if not found:
                raise UserError(
                    f"{path}: no images in this folder ({', '.join(io.IMAGE_SUFFIXES)})"
                )
            files.extend(found)
        elif path.is_file():
            files.append(path)
        elif path.exists():
            raise UserError(f"{path}: not a file or folder")
        else:
            raise UserError(f"{path}: file not found")
    if not files:
        raise UserError("no input images")
    seen: dict[str, Path] = {}
    for f in files:
        if f.stem in seen and seen[f.stem] != f:
            raise UserError(f"{f} and {seen[f.stem]} would write the same outputs ({f.stem}_*)")
        seen[f.stem] = f
    return list(dict.fromkeys(files))


OUTPUT_SUFFIXES = {
    "depth_npy": "_depth.npy",
    "depth_png": "_depth.png",
    "mask_png": "_mask.png",
    "ply": ".ply",
    "json": ".json",
    "figure": "_figure.png",
}


def output_paths(out_dir: PathLike, name: str) -> dict[str, Path]:
    """The files :func:`save_prediction` writes for image ``name`` in ``out_dir``."""
    return {key: Path(out_dir) / f"{name}{suffix}" for key, suffix in OUTPUT_SUFFIXES.items()}


def save_prediction(
    out_dir: PathLike,
    name: str,
    image: np.ndarray,
    pred: Prediction,
    meta: Mapping[str, Any] | None = None,
    ply_stride: int = 1,
    gt_depth: np.ndarray | None = None,
) -> dict[str, Path]:
    """Write every output of one image, or none of them.

    Files (see :func:`output_paths`): ``NAME_depth.npy`` (float32 ``H×W``, ``pred.unit``),
    ``NAME_depth.png`` (colourised depth at the input resolution with a colour bar),
    ``NAME_mask.png`` (0/255), ``NAME.ply`` (binary coloured point cloud), ``NAME.json``
    (:meth:`Prediction.to_json` + ``meta`` + the file names), ``NAME_figure.png``
    (image | mask | depth, + GT depth when given). All are written into a hidden staging
    folder inside ``out_dir`` and moved into place only when every file is complete; on any
    error the staging folder is removed and nothing is left behind.
    """
    from reflectdepth import pointcloud, viz

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise UserError(f"{out_dir}: output folder does not exist")
    final = output_paths(out_dir, name)
    stage = out_dir / f".{name}.partial-{uuid.uuid4().hex[:8]}"
    stage.mkdir()
    try:
        staged = output_paths(stage, name)
        io.write_npy(staged["depth_npy"], pred.depth.astype(np.float32))
        viz.save_depth_colorbar_png(staged["depth_png"], pred.depth, unit=_unit_label(pred))
        io.write_mask_png(staged["mask_png"], pred.mask)
        pointcloud.save_point_cloud(
            staged["ply"], pred.depth, pred.K, image, stride=ply_stride, mask=pred.mask
        )
        record = {**pred.to_json(), **dict(meta or {})}
        record["outputs"] = {key: path.name for key, path in final.items()}
        io.write_json(staged["json"], record)
        viz.save_side_by_side(
            staged["figure"], image, pred.mask, pred.depth, unit=_unit_label(pred),
            gt_depth=gt_depth,
        )  # fmt: skip
        for key, path in staged.items():
            os.replace(path, final[key])
    except BaseException:
        for path in final.values():  # a failure half-way through the renames
            if path.exists() and not (stage / path.name).exists():
                with contextlib.suppress(OSError):
                    path.unlink()
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return final


def _unit_label(pred: Prediction) -> str:
    if pred.unit == "m":
        return "m"
    return "camera heights" if pred.unit_description.startswith("camera heights") else "relative"


def load_mask_for(
    mask: PathLike | None, image_path: PathLike, width: int, height: int
) -> np.ndarray | None:
    """The user's mask for one image: ``mask`` a file (used for every image) or a folder
    (``mask/NAME.*``); :class:`UserError` when it is missing or not ``width × height``."""
    if mask is None:
        return None
    mask = Path(mask)
    if mask.is_dir():
        stem = Path(image_path).stem
        candidates = [mask / f"{stem}{s}" for s in io.MASK_SUFFIXES]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise UserError(f"{mask}: no mask {stem}.png (or {', '.join(io.MASK_SUFFIXES)})")
        mask = found
    arr = io.read_mask(mask)
    if arr.shape != (height, width):
        raise UserError(
            f"{mask}: mask is {arr.shape[1]}x{arr.shape[0]} but the image {image_path} is "
            f"{width}x{height}"
        )
    return arr


def predict_files(
    predictor: Predictor,
    files: Sequence[PathLike],
    out_dir: PathLike,
    *,
    mask: PathLike | None = None,
    camera_height: float | None = None,
    fov: float | None = None,
    intrinsics: IntrinsicsSpec | None = None,
    use_exif: bool = True,
    refine_steps: int = 0,
    refine_lr: float | None = None,
    ply_stride: int = 1,
    progress: bool = False,
    refine_progress: bool = False,
    skip_bad: bool = False,
    on_skip: Callable[[Path, str], None] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> tuple[list[dict[str, Path]], list[tuple[Path, str]]]:
    """Predict every file and write its outputs (:func:`save_prediction`) into ``out_dir``.

    ``progress`` shows a bar over the files, ``refine_progress`` one over each image's
    refinement steps. ``out_dir`` is created when missing (and removed again when nothing
    could be written into it).

    A bad image (unreadable, too small, mask of the wrong size) raises :class:`UserError`
    — or, with ``skip_bad``, is skipped (``on_skip(path, message)`` is called) and reported
    in the returned failures. Returns ``(outputs per written image, failures)``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: exists and is not a folder")
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[dict[str, Path]] = []
    failures: list[tuple[Path, str]] = []
    try:
        _predict_into(
            predictor, [Path(f) for f in files], out_dir, written, failures, mask=mask,
            camera_height=camera_height, fov=fov, intrinsics=intrinsics, use_exif=use_exif,
            refine_steps=refine_steps, refine_lr=refine_lr, ply_stride=ply_stride,
            progress=progress, refine_progress=refine_progress, skip_bad=skip_bad,
            on_skip=on_skip, meta=meta,
        )  # fmt: skip
    finally:
        if created and not written:  # leave no empty output folder behind
            with contextlib.suppress(OSError):
                out_dir.rmdir()
    return written, failures


def _predict_into(
    predictor: Predictor,
    paths: list[Path],
    out_dir: Path,
    written: list[dict[str, Path]],
    failures: list[tuple[Path, str]],
    *,
    mask: PathLike | None,
    camera_height: float | None,
    fov: float | None,
    intrinsics: IntrinsicsSpec | None,
    use_exif: bool,
    refine_steps: int,
    refine_lr: float | None,
    ply_stride: int,
    progress: bool,
    refine_progress: bool,
    skip_bad: bool,
    on_skip: Callable[[Path, str], None] | None,
    meta: Mapping[str, Any] | None,
) -> None:
    iterator: Any = paths
    if progress:
        from tqdm import tqdm

        iterator = tqdm(paths, desc="predict", unit="image")
    for path in iterator:
        try:
            image = io.read_image(path)
            height, width = image.shape[:2]
            _check_size(width, height, str(path))
            user_mask = load_mask_for(mask, path, width, height)
            K, k_source = resolve_intrinsics(path, width, height, fov, intrinsics, use_exif)
            pred = predictor.predict(
                image, K=K, mask=user_mask, camera_height=camera_height,
                refine_steps=refine_steps, refine_lr=refine_lr,
                progress=refine_progress,
            )  # fmt: skip
            record = {
                "image": str(path),
                "intrinsics_source": k_source,
                "model": predictor.describe(),
                **dict(meta or {}),
            }
            written.append(save_prediction(out_dir, path.stem, image, pred, record, ply_stride))
        except UserError as exc:
            if not skip_bad:
                raise
            failures.append((path, str(exc)))
            if on_skip is not None:
                on_skip(path, str(exc))
