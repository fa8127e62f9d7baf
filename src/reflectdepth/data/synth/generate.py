"""One synthetic scene from a seed: :func:`render_scene` and its result :class:`SynthScene`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from reflectdepth.data.synth.render import render
from reflectdepth.data.synth.scenes import FAMILIES, FAMILIES_V2, GENERATOR_VERSIONS, build_scene

__all__ = [
    "FAMILIES",
    "FAMILIES_V2",
    "GENERATOR_VERSIONS",
    "OPTIONS",
    "SynthScene",
    "render_scene",
    "scene_seed",
]

OPTIONS = frozenset(
    {
        "family",
        "camera_height",
        "pitch_deg",
        "roll_deg",
        "yaw_deg",
        "hfov_deg",
        "ripple",
        "sunny",
        "coverage",
        "antialias",
        "shadows",
        "blur",
    }
)
"""Keyword options :func:`render_scene` accepts."""


@dataclass
class SynthScene:
    """A rendered scene with exact ground truth (DESIGN.md §2 conventions).

    Attributes:
        rgb: (H, W, 3) uint8 sRGB image.
        depth: (H, W) float32 z-depth in metres (along the optical axis); 0 = sky / invalid
            (beyond 120 m). Water pixels hold the depth of the flat water plane.
        mask: (H, W) bool, True = water.
        reflection_depth: (H, W) float32, for water pixels the z-depth in the *virtual*
            (mirrored) camera of the scene point the reflection shows there (0 = sky or not
            water). Lets a check tell which real pixels are visible in the reflection (the
            reflection warp itself knows nothing about occlusion). Not written to datasets.
        K: (3, 3) float64 intrinsics in pixels (square pixels, cx = (W-1)/2, cy = (H-1)/2).
        plane_normal: (3,) float64 unit normal of the water plane in camera coordinates,
            pointing from the camera towards the water (level camera: (0, 1, 0)).
        plane_distance: camera-to-plane distance ``d`` in metres (= ``camera_height``).
        camera_height: metres above the water.
        pitch_deg: optical-axis elevation; negative = looking down.
        roll_deg: rotation about the optical axis; positive lowers the camera's right side.
        yaw_deg: heading in a world frame (x east, z north); sets the sun's direction.
        hfov_deg: horizontal field of view.
        family: scene family (``FAMILIES``).
        ripple_amplitude: std of the water-normal tilt in radians (0 = calm mirror).
        sunny: direct sunlight (False = overcast).
        seed: the seed the scene was drawn from.
        info: other drawn parameters (sun angles, season, shore distance, water fraction...).
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    reflection_depth: np.ndarray
    K: np.ndarray
    plane_normal: np.ndarray
    plane_distance: float
    camera_height: float
    pitch_deg: float
    roll_deg: float
    yaw_deg: float
    hfov_deg: float
    family: str
    ripple_amplitude: float
    sunny: bool
    seed: int
    info: dict = field(default_factory=dict)

    def camera_entry(self) -> dict[str, Any]:
        """This scene's record for ``cameras.json`` (DESIGN.md §4), JSON-ready."""
        return {
            "K": self.K.tolist(),
            "plane": {
                "normal": [float(v) for v in self.plane_normal],
                "distance": float(self.plane_distance),
            },
            "camera_height": float(self.camera_height),
            "pitch_deg": float(self.pitch_deg),
            "roll_deg": float(self.roll_deg),
            "yaw_deg": float(self.yaw_deg),
            "hfov_deg": float(self.hfov_deg),
            "family": self.family,
            "ripple_amplitude": float(self.ripple_amplitude),
            "sunny": bool(self.sunny),
            "seed": int(self.seed),
            **{k: v for k, v in self.info.items() if isinstance(v, (int, float, str, bool))},
        }


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset generated with ``seed`` (a 63-bit hash of the
    pair, so datasets with different seeds share no scenes)."""
    entropy = [int(seed) % (1 << 64), int(index) % (1 << 64)]
    state = np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def render_scene(
    seed: int, width: int, height: int, generator: int = 1, **options: Any
) -> SynthScene:
    """Draw and render one synthetic water scene; the same arguments give identical arrays.

    Args:
        seed: any non-negative int; fixes every random choice.
        width, height: image size in pixels.
        generator: generator version (``GENERATOR_VERSIONS``): 1 (the default) renders the
            scenes every figure up to December 2026 was measured on, bit-identically; 2 adds
            the ``canal`` family, taller towns, bridges, boats, more trees and mountains.
        **options: override random choices: ``family`` (one of ``FAMILIES``, or
            ``FAMILIES_V2`` for version 2),
            ``camera_height`` (m), ``pitch_deg``, ``roll_deg``, ``yaw_deg``, ``hfov_deg``,
            ``ripple`` (normal tilt std in radians; 0 = calm), ``sunny`` (bool),
            ``coverage`` (target water fraction), and the render switches ``antialias``
            and ``shadows`` (both default True) and ``blur`` (lens blur sigma in pixels,
            default 0.6).

    Returns:
        :class:`SynthScene`.

    Raises:
        ValueError: an unknown option or an impossible value (non-positive size or camera
            height, a field of view outside (0, 180) degrees).
    """
    unknown = set(options) - OPTIONS
    if unknown:
        raise ValueError(
            f"unknown render_scene option(s) {sorted(unknown)}; known: {sorted(OPTIONS)}"
        )
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    if options.get("camera_height") is not None and not options["camera_height"] > 0:
        raise ValueError(f"camera_height must be > 0 m, got {options['camera_height']}")
    if generator not in GENERATOR_VERSIONS:
        raise ValueError(f"generator must be one of {GENERATOR_VERSIONS}, got {generator!r}")
    if options.get("hfov_deg") is not None and not 0 < options["hfov_deg"] < 180:
        raise ValueError(f"hfov_deg must be in (0, 180), got {options['hfov_deg']}")
    options = dict(options)
    antialias = bool(options.pop("antialias", True))
    shadows = bool(options.pop("shadows", True))
    blur = float(options.pop("blur", 0.6))
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    scene = build_scene(rng, width, height, generator, **options)
    rgb, depth, mask, info = render(scene, rng, antialias=antialias, shadows=shadows, blur=blur)
    cam = scene.camera
    info.update(scene.info)
    info.update(
        sun_elevation_deg=scene.light.sun_elevation_deg,
        sun_azimuth_deg=(scene.light.sun_azimuth_deg + scene.yaw_deg) % 360.0,
        shore_distance=scene.shore_distance,
        water_fraction=float(mask.mean()),
        haze_distance=scene.haze_distance,
    )
    return SynthScene(
        rgb=rgb,
        depth=depth,
        mask=mask,
        reflection_depth=info.pop("reflection_depth"),
        K=cam.K.copy(),
        plane_normal=cam.normal.copy(),
        plane_distance=float(cam.height_m),
        camera_height=float(cam.height_m),
        pitch_deg=scene.pitch_deg,
        roll_deg=scene.roll_deg,
        yaw_deg=scene.yaw_deg,
        hfov_deg=scene.hfov_deg,
        family=scene.family,
        ripple_amplitude=scene.water.ripple,
        sunny=scene.light.sunny,
        seed=int(seed),
        info=info,
    )
