"""A synthetic video: ONE scene rendered from a camera whose orientation follows a path.

The world of a scene is built around the camera (heading frame, origin at the camera centre,
:mod:`~reflectdepth.data.synth.camera`), so a sequence keeps the camera's place and height
and changes only its pitch and roll per frame: a boat rocking on the water, or a tripod
standing still. Each frame gets its own :class:`~reflectdepth.data.synth.camera.Camera`
(same ``K`` and height, ``R_hc = rotation_heading_from_camera(pitch, roll)``) and its own
sensor noise; the ripples drift with the wind at the phase speed of gravity waves of their
wavelength, ``c = sqrt(g·λ / 2π)``, so the reflection changes from frame to frame as real
water does. Ground truth per frame follows DESIGN.md §2: z-depth in metres (0 = sky), the
water mask and the plane ``n = R_hcᵀ (0, 1, 0)``, ``d = camera height``.

:func:`boat_path` and :func:`tripod_path` give the two camera paths of
``benchmarks/video_filter.py``; :func:`render_sequence` renders any path.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from reflectdepth.data.synth.camera import Camera, rotation_heading_from_camera
from reflectdepth.data.synth.render import render
from reflectdepth.data.synth.scenes import GENERATOR_VERSIONS, build_scene

GRAVITY = 9.81
"""m/s², for the ripples' phase speed."""


@dataclasses.dataclass
class SynthSequence:
    """``T`` frames of one scene with exact ground truth (``H × W`` pixels each).

    Attributes:
        rgb: ``uint8 (T, H, W, 3)`` sRGB frames.
        depth: ``float32 (T, H, W)`` z-depth in metres; 0 = sky / beyond 120 m.
        mask: ``bool (T, H, W)``, True = water.
        normal: ``float64 (T, 3)`` unit water-plane normal per frame, camera frame, camera →
            water.
        K: ``(3, 3)`` float64 intrinsics, pixels (the same for every frame).
        camera_height: metres above the water (= the plane distance of every frame).
        pitch_deg, roll_deg: ``(T,)`` the path (synthetic convention: negative pitch looks
            down; positive roll lowers the camera's right side).
        fps: frames per second of the path.
        family: scene family.
        seed: the scene's seed.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    normal: np.ndarray
    K: np.ndarray
    camera_height: float
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    fps: float
    family: str
    seed: int

    def __len__(self) -> int:
        return int(self.rgb.shape[0])


def boat_path(
    num_frames: int,
    fps: float,
    pitch0_deg: float = -6.0,
    roll_amp_deg: float = 1.5,
    roll_period_s: float = 4.0,
    pitch_amp_deg: float = 0.8,
    pitch_period_s: float = 5.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A rocking boat: ``roll = A_r sin(2πt / P_r)``, ``pitch = p0 + A_p sin(2πt / P_p)``,
    ``t = frame / fps`` seconds. Returns ``(pitch_deg (T,), roll_deg (T,))``."""
    t = np.arange(int(num_frames)) / float(fps)
    roll = roll_amp_deg * np.sin(2.0 * np.pi * t / roll_period_s)
    pitch = pitch0_deg + pitch_amp_deg * np.sin(2.0 * np.pi * t / pitch_period_s)
    return pitch, roll


def tripod_path(
    num_frames: int, pitch_deg: float = -6.0, roll_deg: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """A steady tripod: the same ``(pitch_deg (T,), roll_deg (T,))`` in every frame."""
    return np.full(int(num_frames), float(pitch_deg)), np.full(int(num_frames), float(roll_deg))


def render_sequence(
    seed: int,
    width: int,
    height: int,
    pitch_deg: Sequence[float],
    roll_deg: Sequence[float],
    fps: float = 12.0,
    generator: int = 1,
    noise: float = 2.0,
    moving_water: bool = True,
    **options: Any,
) -> SynthSequence:
    """Render the scene of ``seed`` once per entry of the camera path; deterministic.

    Args:
        seed: fixes the scene (``build_scene`` with this seed's generator, as
            :func:`~reflectdepth.data.synth.generate.render_scene` draws it) and the noise.
        width, height: frame size in pixels.
        pitch_deg, roll_deg: ``(T,)`` degrees per frame (synthetic convention, see
            :class:`SynthSequence`); the scene is laid out for their mean.
        fps: frames per second (the ripples' drift per frame).
        generator: generator version (``GENERATOR_VERSIONS``).
        noise: std of the Gaussian sensor noise added to each frame, 8-bit levels (0 = none).
        moving_water: let the ripples drift with the wind (else the same water every frame).
        **options: ``build_scene`` options (``family``, ``camera_height``, ``hfov_deg``,
            ``ripple``, ``sunny``, ``coverage``, ``yaw_deg``); not pitch or roll.

    Returns:
        :class:`SynthSequence`.
    """
    pitch = np.asarray(pitch_deg, np.float64).reshape(-1)
    roll = np.asarray(roll_deg, np.float64).reshape(-1)
    if pitch.shape != roll.shape or pitch.size == 0:
        raise ValueError(f"pitch_deg and roll_deg need one entry per frame, got {pitch.shape}, "
                         f"{roll.shape}")  # fmt: skip
    if "pitch_deg" in options or "roll_deg" in options:
        raise ValueError("the path gives pitch and roll; do not pass them as options")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if generator not in GENERATOR_VERSIONS:
        raise ValueError(f"generator must be one of {GENERATOR_VERSIONS}, got {generator!r}")
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    scene = build_scene(
        rng, width, height, generator, pitch_deg=float(pitch.mean()),
        roll_deg=float(roll.mean()), **options,
    )  # fmt: skip
    K, h = scene.camera.K, scene.camera.height_m
    water = scene.water
    speed = math.sqrt(GRAVITY * water.wavelength / (2.0 * math.pi))  # m/s
    frames: dict[str, list[np.ndarray]] = {"rgb": [], "depth": [], "mask": [], "normal": []}
    for i, (p, r) in enumerate(zip(pitch, roll, strict=True)):
        cam = Camera(K, rotation_heading_from_camera(p, r), h, width, height)
        # ripple_normals reads the pattern at (along-wind distance) / (0.6 λ) + seed
        drift = speed * i / fps / (0.6 * water.wavelength) if moving_water else 0.0
        frame_scene = dataclasses.replace(
            scene, camera=cam, pitch_deg=float(p), roll_deg=float(r),
            water=dataclasses.replace(water, seed=water.seed - drift),
        )  # fmt: skip
        frame_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1, i]))
        rgb, depth, mask, _ = render(frame_scene, frame_rng)
        if noise > 0:
            noisy = rgb + frame_rng.normal(0.0, noise, rgb.shape)
            rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        frames["rgb"].append(rgb)
        frames["depth"].append(depth)
        frames["mask"].append(mask)
        frames["normal"].append(cam.normal)
    return SynthSequence(
        rgb=np.stack(frames["rgb"]),
        depth=np.stack(frames["depth"]).astype(np.float32),
        mask=np.stack(frames["mask"]),
        normal=np.stack(frames["normal"]).astype(np.float64),
        K=K.copy(),
        camera_height=float(h),
        pitch_deg=pitch,
        roll_deg=roll,
        fps=float(fps),
        family=scene.family,
        seed=int(seed),
    )
