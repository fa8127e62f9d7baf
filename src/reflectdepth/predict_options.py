"""The :class:`~reflectdepth.predictor.Predictor`'s options: the values each accepts, the
defaults (threshold, refinement learning rates, the shipped weights) and how the device and
``precision="auto"`` resolve."""

from __future__ import annotations

import importlib.resources
from collections.abc import Mapping, MutableMapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from reflectdepth.errors import UserError

if TYPE_CHECKING:  # torch is imported when a device is resolved (the onnx path needs none)
    import torch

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
#: Test-time augmentation of the depth net: ``"flip"`` averages its output with the
#: un-flipped output on the left-right flipped photo (findings section 20).
TTA_MODES = ("none", "flip")
#: ``tta`` of a bundle that names none: chosen on our scenes (findings section 20: on 2 x 60
#: fresh scenes the dry AbsRel 0.1359 -> 0.1330, entire 0.1007 -> 0.0981).
DEFAULT_TTA = "flip"
#: ``shoreline="on"``: the plane's depth at the waterline (:mod:`reflectdepth.shoreline`)
#: gives the dry depth's level before the stereo depth and the photometric sweep, and joins
#: the stereo depth of the fusion (findings section 23: on our scenes x 3 inputs the mean
#: water AbsRel 0.0957 -> 0.0720, entire 0.1196 -> 0.1096).
SHORELINE_MODES = ("off", "on")
#: ``shoreline`` of a bundle that names none.
DEFAULT_SHORELINE = "on"
#: ``mask_fill="reflection"``: land below the horizon that the reflection's SIFT matches
#: show to be a reflection becomes water (:mod:`reflectdepth.reflection_mask`); the choices
#: are the mask as the segmentation gives it and that.
MASK_FILLS = ("off", "reflection")
#: ``mask_fill`` of a bundle that names none.
DEFAULT_MASK_FILL = "reflection"
#: ``precision="auto"``: bf16 where the device has native bf16 (and the torch runtime runs
#: the networks), else fp32 -- :func:`resolve_precision`.
AUTO_PRECISION = "auto"
DEFAULT_WEIGHTS = "weights/default.safetensors"
#: Default DepthNet Adam learning rate of ``--refine``. Measured on the first 20 test scenes
#: from the shipped model (BENCHMARKS.md): 50 steps at 1e-5 lower the entire-image AbsRel
#: 0.169 -> 0.139, while 100 steps at the training lr (2e-4) raise it to 0.424.
REFINE_LR = 1e-5
#: Adam learning rate of ``refine="stereo"`` (the adaptation objective on one photo). Chosen
#: by a rule on our scenes (findings §29): a model adapted on one folder, 20 steps on each of
#: 120 other scenes, mean entire AbsRel 0.1051 unrefined, 0.1088 at 1e-4 (the value before),
#: 0.1055 at 3e-5, 0.1043 at 1e-5.
REFINE_STEREO_LR = 1e-5
NO_DEFAULT_MODEL = (
    "no shipped default model found; pass --weights PATH (train one with `make weights`)"
)


def default_weights_path() -> Path:
    """The shipped default model (``reflectdepth/weights/default.safetensors``)."""
    return Path(str(importlib.resources.files("reflectdepth").joinpath(DEFAULT_WEIGHTS)))


def bundle_defaults(config: Mapping[str, Any], options: MutableMapping[str, Any]) -> float | None:
    """Fill the ``plane``, ``level``, ``refine``, ``fuse``, ``depth_slope``, ``tta``,
    ``shoreline`` and ``mask_fill`` entries of ``options`` that are ``None`` or missing from
    a weights bundle's JSON ``config``: its ``"predict"`` entry, else what the model was
    trained with (a model trained on the reflection plane or the photometric level uses it;
    ``depth_slope`` 1, ``tta`` :data:`DEFAULT_TTA`, ``shoreline`` :data:`DEFAULT_SHORELINE`,
    ``mask_fill`` :data:`DEFAULT_MASK_FILL`). Returns the bundle's water threshold
    (``None`` = default)."""
    train = config.get("train_config") or {}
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
    if options.get("depth_slope") is None:
        options["depth_slope"] = float(defaults.get("depth_slope", 1.0))
    if options.get("tta") is None:
        options["tta"] = str(defaults.get("tta", DEFAULT_TTA))
    if options.get("shoreline") is None:
        options["shoreline"] = str(defaults.get("shoreline", DEFAULT_SHORELINE))
    if options.get("mask_fill") is None:
        options["mask_fill"] = str(defaults.get("mask_fill", DEFAULT_MASK_FILL))
    threshold = train.get("seg_threshold", train.get("threshold"))
    return None if threshold is None else float(threshold)


def one_of(name: str, value: str, choices: tuple[str, ...]) -> str:
    """``value`` when it is one of ``choices``, else a :class:`UserError` naming the option."""
    if value not in choices:
        raise UserError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def check_threshold(threshold: float) -> float:
    """The water threshold as a float; :class:`UserError` unless it is in (0, 1)."""
    if not 0.0 < threshold < 1.0:
        raise UserError(f"threshold must be in (0, 1), got {threshold}")
    return float(threshold)


def check_depth_slope(slope: Any) -> float:
    """``depth_slope`` as a float; :class:`UserError` unless it is finite and in (0, 3]."""
    try:
        value = float(slope)
    except (TypeError, ValueError):
        raise UserError(f"depth slope must be a number, got {slope!r}") from None
    if not 0.0 < value <= 3.0:  # also rejects NaN
        raise UserError(f"depth slope must be in (0, 3], got {slope!r}")
    return value


def unit_description(pose_config: Mapping[str, Any]) -> str:
    """What a relative depth of a model whose pose net has ``pose_config`` measures."""
    if pose_config.get("head") == "mirror" and pose_config.get("distance") == "fixed":
        return "camera heights (mirror pose, plane distance fixed to 1)"
    return (
        "model units (depth and plane distance share one scale; depth / distance is "
        "in camera heights)"
    )


def output_unit(camera_height: float | None, distance: float, relative: str) -> dict[str, Any]:
    """The unit fields of a :class:`~reflectdepth.prediction.Prediction` whose plane lies at
    ``distance`` model units: ``scale`` (``camera_height / distance``, else 1), ``unit``
    (``"m"`` or ``"relative"``), ``unit_description`` (``relative`` describes the model's
    own unit) and ``camera_height``."""
    if camera_height is None:
        return {"scale": 1.0, "unit": "relative", "unit_description": relative,
                "camera_height": None}  # fmt: skip
    hgt = float(camera_height)
    return {
        "scale": hgt / distance,
        "unit": "m",
        "unit_description": f"metres (scale = camera height {hgt:g} m / plane distance)",
        "camera_height": hgt,
    }


def model_description(
    predictor: Any, networks: Mapping[str, Mapping[str, Any]], device: str
) -> dict[str, Any]:
    """The JSON description of a predictor recorded next to outputs: its ``source``,
    ``network_size``, ``threshold``, ``runtime``, ``precision``, ``plane``, ``level``,
    ``fuse``, ``depth_slope``, ``tta``, ``shoreline`` and ``mask_fill`` attributes, the
    ``networks``' configs and the ``device``."""
    size = predictor.network_size
    return {
        "weights": predictor.source,
        "network_size": list(size) if size else None,
        "threshold": predictor.threshold,
        "networks": {name: dict(config) for name, config in networks.items()},
        "device": device,
        **{key: getattr(predictor, key) for key in ("runtime", "precision", "plane", "level")},
        "fuse": predictor.fuse,
        "depth_slope": predictor.depth_slope,
        "tta": predictor.tta,
        "shoreline": predictor.shoreline,
        "mask_fill": predictor.mask_fill,
    }


def resolve_device(device: str | torch.device) -> torch.device:
    """``torch.device`` for ``device``; :class:`UserError` when it is unknown or unavailable."""
    import torch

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
