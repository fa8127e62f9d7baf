"""Ground-truth self-check of a rendered scene: does its reflection obey DESIGN.md §2?

Warps the reflection with the scene's GT depth and the GT mirror pose
(:func:`reflectdepth.warp.reflection_warp`) and scores the result against the real pixels
with PASSIM (:func:`reflectdepth.losses.passim`, box window). Three pixel sets are scored:

* ``valid`` — the paper's warp: the reflection sample exists (inside the image, in front of
  the virtual camera, on water). It ignores occlusion, so a real pixel whose mirror image is
  hidden behind something nearer in the reflection samples that nearer thing.
* ``aware`` — the warp with ``occlusion=True``: a z-buffer of the GT depth in the virtual
  camera also drops those hidden pixels (uses the depth map only, like a trained model could).
* ``visible`` — the generator's exact visibility: the virtual-camera depth of what each water
  pixel reflects (``SynthScene.reflection_depth``) matches the point's own (3 %).

Used by ``tests/test_synth.py`` and ``benchmarks/reflection_consistency.py``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from reflectdepth.data.synth.generate import SynthScene
from reflectdepth.geometry import backproject, grid_sample_pixels, mirror_pose
from reflectdepth.losses import passim
from reflectdepth.warp import reflection_warp

__all__ = ["reflection_scores", "scene_tensors"]


def scene_tensors(scene: SynthScene) -> tuple[torch.Tensor, ...]:
    """``image (1, 3, H, W)`` in [0, 1], ``depth (1, 1, H, W)`` m, ``mask (1, 1, H, W)`` float,
    ``K (1, 3, 3)``, ``n (1, 3)`` of a scene, float32."""
    img = torch.from_numpy(scene.rgb).permute(2, 0, 1)[None].float() / 255.0
    depth = torch.from_numpy(scene.depth)[None, None]
    mask = torch.from_numpy(scene.mask)[None, None].float()
    K = torch.from_numpy(scene.K)[None].float()
    n = torch.from_numpy(scene.plane_normal)[None].float()
    return img, depth, mask, K, n


def _erode(m: torch.Tensor, k: int) -> torch.Tensor:
    return (-F.max_pool2d(-m, k, 1, k // 2)) > 0.5


def reflection_scores(
    scene: SynthScene, distance_factor: float = 1.0, kernel: int = 5
) -> dict[str, float]:
    """PASSIM of the real pixels against their warped reflection, GT depth, plane
    ``(n, distance_factor·d)``.

    Returns ``passim_valid`` / ``passim_aware`` / ``passim_visible``: mean PASSIM over the
    ``kernel`` windows lying fully inside each pixel set (module docstring);
    ``found_fraction`` / ``aware_fraction`` / ``visible_fraction``: each set's share of the
    non-water pixels with GT depth; ``aware_precision`` / ``aware_recall``: the z-buffer's
    set against the exact visibility.
    """
    img, depth, mask, K, n = scene_tensors(scene)
    h, w = scene.depth.shape
    d = torch.tensor([scene.plane_distance * distance_factor], dtype=torch.float32)
    R, t = mirror_pose(n, d)
    real_depth = depth * (1 - mask)  # warp the real (non-water) pixels only
    warped, valid = reflection_warp(img, real_depth, K, R, t, mask)
    _, aware = reflection_warp(img, real_depth, K, R, t, mask, occlusion=True)
    # exact visibility: the point's virtual depth must match what the reflection shows there
    Xv = R @ backproject(real_depth, K).reshape(1, 3, -1) + t[:, :, None]
    z_v = Xv[:, 2].reshape(1, 1, h, w)
    uv = K @ Xv
    loc = torch.stack([uv[:, 0] / uv[:, 2], 2 * K[0, 1, 2] - uv[:, 1] / uv[:, 2]], 1)
    z_refl = grid_sample_pixels(
        torch.from_numpy(scene.reflection_depth)[None, None], loc.reshape(1, 2, h, w), "nearest"
    )
    visible = valid * ((z_refl - z_v).abs() < 0.03 * z_v).float()
    score = passim(img, warped, kernel_size=kernel).mean(1, keepdim=True)
    real = float(((mask == 0) & (depth > 0)).sum())

    def mean_in(m: torch.Tensor) -> float:
        inside = _erode(m, kernel)
        return float(score[inside].mean()) if inside.any() else float("nan")

    return {
        "passim_valid": mean_in(valid),
        "passim_aware": mean_in(aware),
        "passim_visible": mean_in(visible),
        "found_fraction": float(valid.sum()) / real,
        "aware_fraction": float(aware.sum()) / real,
        "visible_fraction": float(visible.sum()) / real,
        "aware_precision": float((aware * visible).sum() / aware.sum().clamp_min(1.0)),
        "aware_recall": float((aware * visible).sum() / visible.sum().clamp_min(1.0)),
    }
