"""The result of one prediction: :class:`Prediction` (depth, mask, plane, unit and checks)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass
class Prediction:
    """Result of :meth:`~reflectdepth.predictor.Predictor.predict` for one image of
    ``H × W`` pixels.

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
            :mod:`reflectdepth.reflection_level`), ``"stereo"`` (rescaled to the median
            of the reflection's stereo depth, :mod:`reflectdepth.mirror_stereo`, with the
            shoreline's pixels where it has no match) or ``"shoreline"`` (rescaled to the
            plane's depth at the waterline, :mod:`reflectdepth.shoreline`).
        level_factor: the factor that step applied to the depth net's output (1 for
            ``"network"``; ``network_depth`` includes it).
        fused_pixels: dry pixels whose stereo (or shoreline) depth corrected the network
            depth (``fuse="stereo"``, :func:`~reflectdepth.mirror_stereo.stereo_correction`);
            0 = no fusion.
        mask_filled: land pixels the reflection showed to be water and ``mask`` now counts
            as water (``mask_fill="reflection"``, :mod:`reflectdepth.reflection_mask`).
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
    level_factor: float = 1.0
    mask_filled: int = 0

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
            "depth_level_factor": float(self.level_factor),
            "stereo_fusion_pixels": int(self.fused_pixels),
            "mask_filled_pixels": int(self.mask_filled),
            "refine_steps": self.refine_steps,
            **({"refine": self.info} if self.info else {}),
        }
