"""The depth objective, free of Lightning: training and test-time refinement call it.

:class:`DepthObjective` is :class:`~reflectdepth.training.depth.DepthSystem`'s shared step
(train and validation) and the loss that :func:`~reflectdepth.predict_steps.refine_photometric`
fine-tunes copies of a predictor's networks with; it holds the config and the per-photo caches,
the caller holds the networks. Per batch (``supervision="self"``), with the water mask ``M``
(B, 1, H, W) in {0, 1} given by the caller (the GT ``batch["mask"]`` by default):

1. ``I_real = I·(1 − M)``, ``I_virtual = flip_vertical(I)`` (the flipped photo, water kept);
2. ``depth = DepthNet(I_real or I, M)``, ``(R, t) = PoseNet(I_real, I_virtual)``;
3. ``warped, valid = reflection_warp(I, depth, K, R, t, M)`` — the real view synthesised from
   the reflection;
4. ``L = masked_mean(pe(I_real, warped·(1 − M)), valid·(1 − M)) + w·smoothness`` (per scale,
   averaged over scales when ``multiscale``); warped water pixels are zeroed like ``I_real``'s
   so SSIM/PASSIM windows that straddle the water line compare zeros with zeros. With
   ``pe_cap = τ`` the photometric term is instead the mean over all non-water pixels of
   ``min(pe, τ)`` (valid) or ``τ`` (no sample), see :func:`photometric_term`; ``pe_cap: auto``
   takes τ per batch from the far-depth warp (:meth:`DepthObjective.auto_pe_cap`). With
   ``depth_level: photometric`` (and ``pose_source: reflection``) every depth in steps 3–4
   is first rescaled per image to the photo's photometric level
   (:mod:`reflectdepth.reflection_level`): the network learns the shape, the sweep the level.

The networks' input is ``batch["image_aug"]`` when present, the loss always compares the clean
``batch["image"]``. ``supervision="gt"`` scores the depth with :func:`silog_loss` on valid
non-water GT pixels (GT depth divided by the GT plane distance when known, so both modes are in
camera heights); ``pose_supervision="gt"`` adds the regression of the GT water plane
(:meth:`DepthObjective.pose_terms`). Depths are in model units (camera heights for the mirror
pose at unit distance); geometry and photometric terms run in float32, also under autocast.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth import geometry, warp
from reflectdepth.losses import edge_aware_smoothness, photometric_error, photometric_term
from reflectdepth.reflection_level import (
    far_depth_cap,
    level_factors,
    photometric_level,
    sweep_options,
)
from reflectdepth.training.common import check_finite, network_input
from reflectdepth.training.config import DepthConfig, config_to_dict, load_config

#: Plane distances below this (depth units) mean the virtual camera sits on the real one.
MIN_PLANE_DISTANCE = 1e-3


def silog_loss(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, lam: float = 0.85
) -> torch.Tensor:
    """Scale-invariant log loss (Eigen et al.), per image then averaged -> scalar.

    ``g = ln pred − ln gt`` over ``valid`` pixels; ``sqrt(mean g² − λ·(mean g)²)``. ``λ = 1``
    is fully scale invariant, ``λ = 0`` the RMS log error. Images without a valid pixel are
    left out (0, attached to the graph, if none has one).
    """
    valid = valid.bool()
    n = valid.sum(dim=(1, 2, 3))
    g = torch.where(valid, pred.clamp_min(1e-6).log() - gt.clamp_min(1e-6).log(), 0.0)
    mean = g.sum(dim=(1, 2, 3)) / n.clamp_min(1)
    mean_sq = g.square().sum(dim=(1, 2, 3)) / n.clamp_min(1)
    per_image = (mean_sq - lam * mean.square()).clamp_min(1e-8).sqrt()
    has = n > 0
    return per_image[has].mean() if bool(has.any()) else (pred * 0.0).sum()


def gt_water_mask(batch: Mapping[str, Any]) -> torch.Tensor:
    """The batch's own water mask ``(B, 1, H, W)`` in {0, 1}, in the image's dtype."""
    return (batch["mask"] > 0.5).to(batch["image"].dtype)


def image_keys(image: torch.Tensor, mask: torch.Tensor, K: torch.Tensor) -> list[bytes]:
    """Content keys of a batch (the clean ``image`` (B, 3, H, W) as uint8, the ``mask``
    (B, 1, H, W), ``K`` (B, 3, 3)): the caches of the reflection plane and the level are per
    photo, which recurs every epoch (and every refinement step)."""
    rgbs = (image.detach().permute(0, 2, 3, 1).float().cpu().numpy() * 255.0).round()
    masks = mask.detach()[:, 0].cpu().numpy() > 0.5
    Ks = K.detach().double().cpu().numpy()
    return [
        hashlib.sha1(rgbs[i].astype(np.uint8).tobytes() + masks[i].tobytes() + Ks[i].tobytes())
        .digest()
        for i in range(len(rgbs))
    ]  # fmt: skip


class DepthObjective:
    """The loss of one batch and its terms (module docstring), for networks the caller holds.

    Args:
        config: a :class:`~reflectdepth.training.config.DepthConfig` or its dict.

    Attributes:
        reflection_normals: ``pose_source="reflection"``: per photo (:func:`image_keys`) the
            reflection's plane normal ``(3,)``, or ``None`` where too few matches agree.
        levels: ``depth_level="photometric"``: per photo its level and the support mask
            (``(h, w)`` bool, CPU) or ``None``.

    The caches only memoise functions of the photo: a call gives the same result with or
    without them. One objective per run (training) or per photo (refinement).
    """

    def __init__(self, config: DepthConfig | Mapping[str, Any]) -> None:
        if not isinstance(config, DepthConfig):
            config = load_config("depth", overrides=dict(config))
        self.cfg = config
        self.reflection_normals: dict[bytes, np.ndarray | None] = {}
        self.levels: dict[bytes, tuple[float, torch.Tensor | None]] = {}

    def __call__(
        self,
        depth_net: torch.nn.Module,
        pose_net: torch.nn.Module | None,
        batch: Mapping[str, Any],
        mask: torch.Tensor | None = None,
        step: int = 0,
    ) -> dict[str, Any]:
        """Forward pass and loss terms of ``batch`` (train, validation and refinement alike).

        Args:
            depth_net: a :class:`~reflectdepth.networks.DepthNet` (or one with its output).
            pose_net: a :class:`~reflectdepth.networks.PoseNet`; ``None`` for ``gt``
                supervision without a pose (the SILog terms only).
            batch: ``image`` (B, 3, H, W) in [0, 1], ``K`` (B, 3, 3) at that size, ``mask``
                (B, 1, H, W); optionally ``image_aug`` (the networks' input); for ``gt``
                supervision or pose ``depth``, ``has_plane``, ``plane_normal``,
                ``plane_distance``.
            mask: the water mask (B, 1, H, W) in {0, 1} to use (e.g. a segmentation net's);
                default :func:`gt_water_mask`.
            step: the step named in a diverged pose's error.

        Returns:
            ``loss`` (scalar), ``mask``, ``depth`` (B, 1, H, W, float32; level-rescaled with
            ``depth_level: photometric``); with a pose ``pose`` (``R``, ``t``, ``normal``,
            ``distance``) and ``real``; self-supervised ``photometric`` (mean over scales),
            ``photos`` (per scale), ``smoothness``, ``warped``, ``valid``, ``valid_frac``
            (scale 0) and as configured ``capped_frac``, ``pe_cap``, ``level_factor``
            (B,); ``gt`` supervision ``silog``; pose supervision ``pose_loss``.
        """
        image, K = batch["image"], batch["K"]
        seen = network_input(batch)  # the networks' input; the loss below uses the clean image
        mask = gt_water_mask(batch) if mask is None else mask
        out = depth_net(seen, mask)
        result: dict[str, Any] = {"mask": mask, "depth": out.depth.float()}
        if pose_net is None:
            return {**result, **self.gt_terms(batch, out.depth_scales)}
        real = image * (1.0 - mask)  # the loss's I_real: always the clean photo
        seen_real = real if seen is image else seen * (1.0 - mask)
        pose = pose_net(seen_real, geometry.flip_vertical(seen, K))
        self.check_pose(pose, step)
        keys = image_keys(image, mask, K) if self.cfg.pose_source == "reflection" else []
        if keys:
            pose = self.reflection_pose(image, mask, K, pose, keys)
        depths = out.depth_scales
        if self.cfg.depth_level == "photometric":
            factor = self.level_factors(image, mask, K, pose, depths[0], keys)
            depths = [d * factor[:, None, None, None].to(d) for d in depths]
            result.update(depth=depths[0].float(), level_factor=factor.detach())
        result.update(pose=pose, real=real)
        pose_terms: dict[str, torch.Tensor] = {}
        if self.cfg.pose_supervision == "gt":
            pose_terms = self.pose_terms(batch, pose)
        if self.cfg.supervision == "gt":
            gt_terms = self.gt_terms(batch, out.depth_scales)
            loss = gt_terms["loss"] + self.cfg.pose_weight * pose_terms["pose_loss"]
            return {**result, **gt_terms, **pose_terms, "loss": loss}
        # Geometry and photometric terms in float32, also under mixed precision.
        with torch.autocast(image.device.type, enabled=False):
            image32, real32, keep = image.float(), real.float(), 1.0 - mask.float()
            cfg = self.cfg
            cap = cfg.pe_cap
            if cap == "auto":
                cap = self.auto_pe_cap(image32, K.float(), pose, mask.float())
                result.update(pe_cap=cap)
            photos = []
            for s, depth in enumerate(depths):
                warped, valid = warp.reflection_warp(
                    image32,
                    depth.float(),
                    K.float(),
                    pose["R"],
                    pose["t"],
                    mask.float(),
                    occlusion=cfg.occlusion,
                )
                pe = photometric_error(
                    real32, warped * keep, cfg.loss, cfg.alpha, cfg.kernel, cfg.gaussian
                )
                photo, capped = photometric_term(pe, valid, keep, cap)
                photos.append(photo)
                if s == 0:
                    frac = (valid * keep).sum() / keep.sum().clamp_min(1.0)
                    result.update(warped=warped, valid=valid, valid_frac=frac)
                    if capped is not None:
                        result.update(capped_frac=capped)
            smooth = image32.new_zeros(())
            if cfg.smoothness > 0:
                for s, disp in enumerate(out.disp_scales):
                    small = F.interpolate(image32, size=disp.shape[-2:], mode="area")
                    smooth = smooth + edge_aware_smoothness(disp.float(), small) / 2**s
                smooth = smooth / len(out.disp_scales)
            photometric = torch.stack(photos).mean()
            loss = photometric + cfg.smoothness * smooth
            if pose_terms:
                loss = loss + cfg.pose_weight * pose_terms["pose_loss"]
        result.update(loss=loss, photometric=photometric, smoothness=smooth, photos=photos)
        return {**result, **pose_terms}

    def check_pose(self, pose: Mapping[str, torch.Tensor], step: int) -> None:
        """Raise ``FloatingPointError`` (with a hint) for a non-finite pose or a plane closer
        than :data:`MIN_PLANE_DISTANCE`."""
        hint = (
            f"the pose network diverged; lower pose_lr (now {self.cfg.pose_lr}) or "
            f"pose_output_scale (now {self.cfg.pose_output_scale})"
        )
        for key in ("R", "t", "normal", "distance"):
            check_finite(pose[key], f"PoseNet output {key}", step, hint)
        if bool((pose["distance"] < MIN_PLANE_DISTANCE).any()):
            raise FloatingPointError(
                f"degenerate pose at step {step}: the virtual camera coincides "
                f"with the real one (plane distance {pose['distance'].min().item():.2e}); {hint}"
            )

    def reflection_pose(
        self,
        image: torch.Tensor,
        mask: torch.Tensor,
        K: torch.Tensor,
        pose: Mapping[str, torch.Tensor],
        keys: list[bytes],
    ) -> dict[str, torch.Tensor]:
        """``pose_source="reflection"``: the mirror pose of each image's plane as its
        reflection gives it (:func:`~reflectdepth.reflection_plane.estimate_plane_normal` on
        the clean ``image`` (B, 3, H, W) with ``mask`` (B, 1, H, W) and ``K`` (B, 3, 3)), at
        unit distance, without gradient; the pose net's normal where too few matches agree.
        Estimates are cached by ``keys`` (:func:`image_keys`)."""
        from reflectdepth.reflection_plane import estimate_plane_normal

        normal = pose["normal"].detach().float().clone()
        for i, key in enumerate(keys):
            if key not in self.reflection_normals:
                rgb = (image[i].detach().permute(1, 2, 0).float().cpu().numpy() * 255.0).round()
                found = estimate_plane_normal(
                    rgb.astype(np.uint8),
                    mask[i, 0].cpu().numpy() > 0.5,
                    K[i].double().cpu().numpy(),
                ).normal
                self.reflection_normals[key] = found
            found = self.reflection_normals[key]
            if found is not None:
                normal[i] = torch.from_numpy(found).to(normal)
        distance = torch.ones_like(normal[:, 0])
        R, t = geometry.mirror_pose(normal, distance)
        return {**pose, "normal": normal, "distance": distance, "R": R, "t": t}

    def level_factors(
        self,
        image: torch.Tensor,
        mask: torch.Tensor,
        K: torch.Tensor,
        pose: Mapping[str, torch.Tensor],
        depth: torch.Tensor,
        keys: list[bytes],
    ) -> torch.Tensor:
        """``depth_level="photometric"``: per image the factor ``(B,)`` that brings the mean
        log of ``depth`` (B, 1, H, W) over the pixels supporting the photo's photometric
        level ``c`` (:func:`~reflectdepth.reflection_level.photometric_level` through the
        fixed reflection pose; all non-water pixels where none does) to ``ln c``. The factor
        carries the gradient of that mean, so the scaled depth — and every loss on it — does
        not depend on the network's own level. ``c`` and its support are cached by ``keys``."""
        cfg = self.cfg
        todo = [i for i, key in enumerate(keys) if key not in self.levels]
        if todo:
            found = photometric_level(
                image[todo], mask[todo], K[todo], pose["R"][todo], pose["t"][todo],
                **sweep_options(config_to_dict(cfg)),
            )  # fmt: skip
            for i, level, support in zip(todo, found.level, found.supports(), strict=True):
                self.levels[keys[i]] = (float(level), None if support is None else support.cpu())
        target = depth.new_tensor([self.levels[key][0] for key in keys]).float()
        supports = [self.levels[key][1] for key in keys]
        return level_factors(depth.float(), mask.float(), target, supports, cfg.min_depth)

    def pose_terms(
        self, batch: Mapping[str, Any], pose: Mapping[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """``pose_supervision="gt"``: regression of the GT water plane -> ``{"pose_loss"}``.

        Per image with a known plane: the chord ``||n − n_gt||`` (≈ the angle in radians for
        small errors, with a gradient that does not vanish at 0) plus ``|ln d|`` (the target
        distance is 1: depth is in camera heights; 0 for the fixed-distance mirror head).
        Mean over those images; 0 (attached) when none has a plane.
        """
        normal, distance = pose["normal"].float(), pose["distance"].float()
        has = batch["has_plane"].bool()
        per_image = (normal - batch["plane_normal"].float()).norm(dim=1)
        per_image = per_image + distance.clamp_min(MIN_PLANE_DISTANCE).log().abs()
        loss = per_image[has].mean() if bool(has.any()) else (normal * 0.0).sum()
        return {"pose_loss": loss}

    def auto_pe_cap(
        self,
        image: torch.Tensor,
        K: torch.Tensor,
        pose: Mapping[str, torch.Tensor],
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """``pe_cap: auto``: the batch's "no correspondence" error level, detached -> scalar
        (:func:`~reflectdepth.reflection_level.far_depth_cap` at ``max_depth``)."""
        cfg = self.cfg
        return far_depth_cap(
            image, mask, K, pose["R"], pose["t"], cfg.max_depth,
            cfg.loss, cfg.alpha, cfg.kernel, cfg.gaussian,
        )  # fmt: skip

    def gt_terms(self, batch: Mapping[str, Any], depths: list[torch.Tensor]) -> dict[str, Any]:
        """``supervision="gt"``: :func:`silog_loss` of each depth scale (B, 1, H, W) against
        the GT depth in plane distances, on valid non-water pixels up to ``max_eval_depth``,
        averaged over scales -> ``{"loss", "silog"}``."""
        gt = batch["depth"].float()
        scale = torch.where(
            batch["has_plane"].bool(),
            batch["plane_distance"].float(),
            torch.ones_like(gt[:, 0, 0, 0]),
        ).clamp_min(MIN_PLANE_DISTANCE)
        target = gt / scale[:, None, None, None]
        valid = (gt > 0) & (gt <= self.cfg.max_eval_depth) & (batch["mask"] < 0.5)
        with torch.autocast(gt.device.type, enabled=False):
            terms = [silog_loss(d.float(), target, valid, self.cfg.silog_lambda) for d in depths]
            loss = torch.stack(terms).mean()
        return {"loss": loss, "silog": loss}
