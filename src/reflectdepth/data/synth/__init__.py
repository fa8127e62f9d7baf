"""Synthetic water scenes with exact ground truth (DESIGN.md §4, "reflectdepth synth").

A fast, deterministic ray caster in NumPy/OpenCV renders outdoor water scenes — lakes with
wooded hills, town river banks with houses, ponds with rocks, rivers between trees — with
textured surfaces, sun or overcast light, sky and clouds, and a water plane whose colour is
the Fresnel-weighted reflection of the same scene over a dark body colour, optionally rippled.
Ground truth follows DESIGN.md §2 exactly: z-depth in metres (0 = sky), the water mask, ``K``
and the water plane ``(n, d)`` in camera coordinates.

Entry points:

* :func:`render_scene` — one scene from a seed, as a :class:`SynthScene`;
* :func:`write_dataset` — ``N`` scenes in the dataset layout, in parallel processes.

Modules: ``noise`` (band-limited noise via ``cv2.remap``), ``camera``, ``primitives`` and
``terrain`` (ray intersection), ``tracer`` (culling, closest/any hit), ``materials``, ``sky``,
``scenes`` (families and layout), ``structures`` (version 2's canals, bridges and boats),
``render`` (shading, water, tone mapping), ``generate``,
``writer``, ``contact_sheet``, ``check`` (the ground-truth self-check of a scene).
"""

from reflectdepth.data.synth.generate import (
    FAMILIES,
    FAMILIES_V2,
    GENERATOR_VERSIONS,
    SynthScene,
    render_scene,
    scene_seed,
)
from reflectdepth.data.synth.writer import MIN_SIZE, scene_name, split_names, write_dataset

__all__ = [
    "FAMILIES",
    "FAMILIES_V2",
    "GENERATOR_VERSIONS",
    "MIN_SIZE",
    "SynthScene",
    "render_scene",
    "scene_name",
    "scene_seed",
    "split_names",
    "write_dataset",
]
