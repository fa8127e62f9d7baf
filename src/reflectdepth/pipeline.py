"""Inference for ``predict``, by job; this module re-exports the public names of all of them.

* :mod:`reflectdepth.predictor`: :class:`Predictor` (one photo → water mask, plane,
  plane-completed depth; the paper's inference steps), :func:`default_weights_path`;
* :mod:`reflectdepth.predict_steps`: the Predictor's per-photo steps around its core flow
  (input checks, the reflection's plane normal, stereo, level, fusion, test-time
  refinement) and :func:`image_to_uint8`;
* :mod:`reflectdepth.predict_options`: the options' values and defaults
  (:data:`RUNTIMES`, :data:`REFINE_LR`...), :func:`resolve_device`, :func:`resolve_precision`;
* :mod:`reflectdepth.prediction`: the result, :class:`Prediction`;
* :mod:`reflectdepth.intrinsics`: ``K`` from a field of view, a JSON file, EXIF or the
  default (:func:`resolve_intrinsics`);
* :mod:`reflectdepth.outputs`: image discovery in folders, user masks,
  :func:`save_prediction` (all outputs of one image or none) and :func:`predict_files`.

``from reflectdepth.pipeline import Predictor`` (and every other name below) keeps working.
"""

from reflectdepth.intrinsics import (
    IntrinsicsSpec,
    PathLike,
    default_intrinsics,
    exif_focal_35mm,
    intrinsics_from_exif,
    intrinsics_from_fov,
    load_intrinsics,
    parse_intrinsics,
    resolve_intrinsics,
)
from reflectdepth.outputs import (
    OUTPUT_SUFFIXES,
    find_images,
    load_mask_for,
    output_paths,
    predict_files,
    save_prediction,
)
from reflectdepth.predict_options import (
    AUTO_PRECISION,
    DEFAULT_THRESHOLD,
    DEFAULT_WEIGHTS,
    FUSE_SOURCES,
    LEVEL_SOURCES,
    MIN_SIDE,
    NO_DEFAULT_MODEL,
    PLANE_SOURCES,
    PRECISIONS,
    REFINE_LR,
    REFINE_OBJECTIVES,
    REFINE_STEREO_LR,
    RUNTIMES,
    resolve_device,
    resolve_precision,
)
from reflectdepth.predict_steps import image_to_uint8
from reflectdepth.prediction import Prediction
from reflectdepth.predictor import Predictor, default_weights_path

__all__ = [
    "AUTO_PRECISION",
    "DEFAULT_THRESHOLD",
    "DEFAULT_WEIGHTS",
    "FUSE_SOURCES",
    "LEVEL_SOURCES",
    "MIN_SIDE",
    "NO_DEFAULT_MODEL",
    "OUTPUT_SUFFIXES",
    "PLANE_SOURCES",
    "PRECISIONS",
    "REFINE_LR",
    "REFINE_OBJECTIVES",
    "REFINE_STEREO_LR",
    "RUNTIMES",
    "IntrinsicsSpec",
    "PathLike",
    "Prediction",
    "Predictor",
    "default_intrinsics",
    "default_weights_path",
    "exif_focal_35mm",
    "find_images",
    "image_to_uint8",
    "intrinsics_from_exif",
    "intrinsics_from_fov",
    "load_intrinsics",
    "load_mask_for",
    "output_paths",
    "parse_intrinsics",
    "predict_files",
    "resolve_device",
    "resolve_intrinsics",
    "resolve_precision",
    "save_prediction",
]
