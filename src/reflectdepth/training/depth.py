"""Reflection-supervised depth training system (paper Algorithm 1), and a GT-supervised reference.

Per batch (``supervision="self"``):

1. water mask ``M``: the GT mask, or a frozen segmentation net's prediction;
2. ``I_real = I·(1 − M)``, ``I_virtual = flip_vertical(I)`` (the flipped photo, water kept);
3. ``depth = DepthNet(I_real or I, M)``, ``(R, t) = PoseNet(I_real, I_virtual)``;
4. ``warped, valid = reflection_warp(I, depth, K, R, t, M)`` — the real view synthesised from
   the reflection;
5. ``L = masked_mean(pe(I_real, warped·(1 − M)), valid·(1 − M)) + w·smoothness`` (per scale,
   averaged over scales when ``multiscale``); warped water pixels are zeroed like ``I_real``'s
   so SSIM/PASSIM windows that straddle the water line compare zeros with zeros. With
   ``pe_cap = τ`` the photometric term is instead the mean over all non-water pixels of
   ``min(pe, τ)`` (valid) or ``τ`` (no sample), see :func:`photometric_term`; ``pe_cap: auto``
   takes τ per batch from the far-depth warp (:meth:`DepthSystem._auto_pe_cap`). With
   ``depth_level: photometric`` (and ``pose_source: reflection``) every depth in steps 4–5
   is first rescaled per image to the photo's photometric level
   (:mod:`reflectdepth.reflection_level`): the network learns the shape, the sweep the level;
6. one backward pass, then Adam steps the depth net and SGD the pose net (manual
   optimisation, two optimisers).

``supervision="gt"`` trains the same DepthNet with the scale-invariant log loss on valid
non-water GT pixels (the upper-bound reference); GT depth is divided by the GT plane distance
when known so both modes predict camera-height units. ``pose_supervision="gt"`` adds a PoseNet
that regresses the GT water plane (:meth:`DepthSystem._pose_terms`): with ``supervision="gt"``
this is the fully synthetic-supervised model (depth and plane from the generator's ground
truth), whose validation completes the water from the *predicted* plane.

Validation logs, per epoch, the median-scaled depth metrics (DESIGN §8) for the entire image
with plane completion (water pixels get the depth of the predicted plane; in ``gt`` mode the
GT plane — an oracle), for the non-reflective region (network depth, GT mask = 0) and for the
water region (the completed map scaled by the entire image's median factor, so the plane is
judged at the scale of the scene), plus the plane-normal error against the GT plane.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth import geometry
from reflectdepth.errors import UserError
from reflectdepth.geometry import complete_with_plane
from reflectdepth.losses import (
    edge_aware_smoothness,
    photometric_error,
    photometric_term,
)
from reflectdepth.metrics import DepthMetricAccumulator
from reflectdepth.networks import DepthNet, PoseNet, networks_from_bundle
from reflectdepth.reflection_level import (
    far_depth_cap,
    level_factors,
    photometric_level,
    sweep_options,
)
from reflectdepth.training.common import (
    check_finite,
    load_init_weights,
    log_images,
    network_input,
    reduce_depth_accumulator,
)
from reflectdepth.training.config import DepthConfig, config_to_dict, load_config

REGIONS = ("entire", "non_reflective", "water")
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


def _normal_error_deg(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    cos = (pred * gt).sum(dim=1) / (pred.norm(dim=1) * gt.norm(dim=1)).clamp_min(1e-12)
    return torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))


def load_segmentation_net(path: str) -> torch.nn.Module:
    """A frozen :class:`SegmentationNet` from a weights file exported by ``train_segmentation``."""
    from reflectdepth.io import load_weights

    state, config = load_weights(path)
    if "segmentation" not in config.get("networks", {}):
        raise UserError(f"seg_weights: {path} holds no segmentation network")
    net = networks_from_bundle(state, config["networks"], names=["segmentation"])["segmentation"]
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval()


class DepthSystem(pl.LightningModule):
    """Trains DepthNet (Adam) and PoseNet (SGD) on the reflection (module docstring).

    Args:
        config: a :class:`~reflectdepth.training.config.DepthConfig` or its dict (as saved in
            the checkpoint's hyper-parameters).

    Logged every step: ``train/loss``, ``train/photometric`` (scale 0; ``train/photometric_s{k}``
    per scale when multi-scale), ``train/smoothness``, ``train/valid_frac`` (non-water pixels
    with a valid reflection sample), ``train/plane_distance``, ``train/plane_tilt_deg``;
    with ``pe_cap`` set ``train/capped_frac`` (non-water pixels costing τ, scale 0), and for
    ``pe_cap: auto`` ``train/pe_cap`` (the batch's τ);
    in ``gt`` mode ``train/silog``. Every validation epoch: ``val/loss`` and the same terms,
    ``val/<region>/<metric>`` for regions entire, non_reflective, water and the seven metrics,
    ``val/normal_error_deg``. ``val/entire/abs_rel`` is the checkpoint monitor.
    """

    def __init__(self, config: DepthConfig | Mapping[str, Any]) -> None:
        super().__init__()
        if not isinstance(config, DepthConfig):
            config = load_config("depth", overrides=dict(config))
        self.cfg = config
        self.save_hyperparameters({"config": config_to_dict(config)})
        self.automatic_optimization = False
        self.depth_net = DepthNet(
            width=config.width,
            up_mode=config.up_mode,
            num_scales=4 if config.multiscale else 1,
            min_depth=config.min_depth,
            max_depth=config.max_depth,
            input_mode=config.depth_input,
            init_depth=config.init_depth,
        )
        self.pose_net: PoseNet | None = None
        if config.supervision == "self" or config.pose_supervision == "gt":
            self.pose_net = PoseNet(
                head=config.pose,
                output_scale=config.pose_output_scale,
                max_angle_deg=config.pose_max_angle_deg,
                distance=config.pose_distance,
                pretrained_path=config.pretrained_path,
            )
        if config.init_weights:
            load_init_weights(
                str(config.init_weights), {"depth": self.depth_net, "pose": self.pose_net}, "depth"
            )
        self.seg_net = None
        if config.mask_source == "predicted":
            self.seg_net = load_segmentation_net(str(config.seg_weights))
        # pose_source="reflection": plane normal (or None) per image content
        self._reflection_normals: dict[bytes, np.ndarray | None] = {}
        # depth_level="photometric": per image (its level, the support mask or None)
        self._levels: dict[bytes, tuple[float, torch.Tensor | None]] = {}
        self.val_metrics = {
            r: DepthMetricAccumulator(median_scaling=True, max_depth=config.max_eval_depth)
            for r in REGIONS
        }

    # ------------------------------------------------------------------ model

    def train(self, mode: bool = True) -> DepthSystem:
        super().train(mode)
        if self.seg_net is not None:
            self.seg_net.eval()  # frozen: BatchNorm keeps its statistics
        return self

    def water_mask(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """The mask the model uses, ``(B, 1, H, W)`` in {0, 1}: GT or predicted."""
        if self.seg_net is None:
            return (batch["mask"] > 0.5).to(batch["image"].dtype)
        with torch.no_grad():
            prob = self.seg_net(network_input(batch)).prob
        return (prob >= self.cfg.seg_threshold).to(batch["image"].dtype)

    def forward(self, image: torch.Tensor, water_mask: torch.Tensor) -> torch.Tensor:
        """Network depth ``(B, 1, H, W)`` (model units) of images ``(B, 3, H, W)``."""
        return self.depth_net(image, water_mask).depth

    def _check_pose(self, pose: Mapping[str, torch.Tensor]) -> None:
        hint = (
            f"the pose network diverged; lower pose_lr (now {self.cfg.pose_lr}) or "
            f"pose_output_scale (now {self.cfg.pose_output_scale})"
        )
        for key in ("R", "t", "normal", "distance"):
            check_finite(pose[key], f"PoseNet output {key}", self.global_step, hint)
        if bool((pose["distance"] < MIN_PLANE_DISTANCE).any()):
            raise FloatingPointError(
                f"degenerate pose at step {self.global_step}: the virtual camera coincides "
                f"with the real one (plane distance {pose['distance'].min().item():.2e}); {hint}"
            )

    def shared_step(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Forward pass and loss terms of one batch (train and validation alike)."""
        image, K = batch["image"], batch["K"]
        seen = network_input(batch)  # the networks' input; the loss below uses the clean image
        mask = self.water_mask(batch)
        out = self.depth_net(seen, mask)
        result: dict[str, Any] = {"mask": mask, "depth": out.depth.float()}
        if self.pose_net is None:
            return {**result, **self._gt_terms(batch, out.depth_scales)}
        real = image * (1.0 - mask)  # the loss's I_real: always the clean photo
        seen_real = real if seen is image else seen * (1.0 - mask)
        pose = self.pose_net(seen_real, geometry.flip_vertical(seen, K))
        self._check_pose(pose)
        keys = self._image_keys(image, mask, K) if self.cfg.pose_source == "reflection" else []
        if keys:
            pose = self._reflection_pose(image, mask, K, pose, keys)
        depths = out.depth_scales
        if self.cfg.depth_level == "photometric":
            factor = self._level_factors(image, mask, K, pose, depths[0], keys)
            depths = [d * factor[:, None, None, None].to(d) for d in depths]
            result.update(depth=depths[0].float(), level_factor=factor.detach())
        result.update(pose=pose, real=real)
        pose_terms: dict[str, torch.Tensor] = {}
        if self.cfg.pose_supervision == "gt":
            pose_terms = self._pose_terms(batch, pose)
        if self.cfg.supervision == "gt":
            gt_terms = self._gt_terms(batch, out.depth_scales)
            loss = gt_terms["loss"] + self.cfg.pose_weight * pose_terms["pose_loss"]
            return {**result, **gt_terms, **pose_terms, "loss": loss}
        # Geometry and photometric terms in float32, also under mixed precision.
        with torch.autocast(image.device.type, enabled=False):
            image32, real32, keep = image.float(), real.float(), 1.0 - mask.float()
            cfg = self.cfg
            cap = cfg.pe_cap
            if cap == "auto":
                cap = self._auto_pe_cap(image32, K.float(), pose, mask.float())
                result.update(pe_cap=cap)
            photos = []
            for s, depth in enumerate(depths):
                warped, valid = geometry.reflection_warp(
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
            if self.cfg.smoothness > 0:
                for s, disp in enumerate(out.disp_scales):
                    small = F.interpolate(image32, size=disp.shape[-2:], mode="area")
                    smooth = smooth + edge_aware_smoothness(disp.float(), small) / 2**s
                smooth = smooth / len(out.disp_scales)
            photometric = torch.stack(photos).mean()
            loss = photometric + self.cfg.smoothness * smooth
            if pose_terms:
                loss = loss + self.cfg.pose_weight * pose_terms["pose_loss"]
        result.update(loss=loss, photometric=photometric, smoothness=smooth, photos=photos)
        return {**result, **pose_terms}

    @staticmethod
    def _image_keys(image: torch.Tensor, mask: torch.Tensor, K: torch.Tensor) -> list[bytes]:
        """Content keys of a batch (the clean image as uint8, the mask, K): the caches of the
        reflection plane and the level are per photo, which recurs every epoch."""
        rgbs = (image.detach().permute(0, 2, 3, 1).float().cpu().numpy() * 255.0).round()
        masks = mask.detach()[:, 0].cpu().numpy() > 0.5
        Ks = K.detach().double().cpu().numpy()
        return [
            hashlib.sha1(rgbs[i].astype(np.uint8).tobytes() + masks[i].tobytes() + Ks[i].tobytes())
            .digest()
            for i in range(len(rgbs))
        ]  # fmt: skip

    def _reflection_pose(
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
        Estimates are cached by ``keys`` (:meth:`_image_keys`)."""
        from reflectdepth.reflection_plane import estimate_plane_normal

        normal = pose["normal"].detach().float().clone()
        for i, key in enumerate(keys):
            if key not in self._reflection_normals:
                rgb = (image[i].detach().permute(1, 2, 0).float().cpu().numpy() * 255.0).round()
                found = estimate_plane_normal(
                    rgb.astype(np.uint8),
                    mask[i, 0].cpu().numpy() > 0.5,
                    K[i].double().cpu().numpy(),
                ).normal
                self._reflection_normals[key] = found
            found = self._reflection_normals[key]
            if found is not None:
                normal[i] = torch.from_numpy(found).to(normal)
        distance = torch.ones_like(normal[:, 0])
        R, t = geometry.mirror_pose(normal, distance)
        return {**pose, "normal": normal, "distance": distance, "R": R, "t": t}

    def _level_factors(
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
        todo = [i for i, key in enumerate(keys) if key not in self._levels]
        if todo:
            found = photometric_level(
                image[todo], mask[todo], K[todo], pose["R"][todo], pose["t"][todo],
                **sweep_options(config_to_dict(cfg)),
            )  # fmt: skip
            for i, level, support in zip(todo, found.level, found.supports(), strict=True):
                self._levels[keys[i]] = (float(level), None if support is None else support.cpu())
        target = depth.new_tensor([self._levels[key][0] for key in keys]).float()
        supports = [self._levels[key][1] for key in keys]
        return level_factors(depth.float(), mask.float(), target, supports, cfg.min_depth)

    def _pose_terms(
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

    def _auto_pe_cap(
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

    def _gt_terms(self, batch: Mapping[str, Any], depths: list[torch.Tensor]) -> dict[str, Any]:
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

    # ------------------------------------------------------------------ training

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        out = self.shared_step(batch)
        check_finite(out["loss"], "depth training loss", self.global_step)
        optimizers = self.optimizers()
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        for opt in optimizers:
            opt.zero_grad()
        self.manual_backward(out["loss"])
        optimizers[0].step()
        if len(optimizers) > 1:
            # Step the pose optimiser through the strategy (precision plugin, AMP scaler)
            # but not through its LightningOptimizer, which would count a second "global
            # step" per batch (Lightning issue #17958): global_step and max_steps count batches.
            self.trainer.strategy.optimizer_step(optimizers[1].optimizer, closure=_no_closure)
        self._log_terms("train", out, len(batch["image"]), on_step=True)
        return out["loss"].detach()

    def on_train_epoch_end(self) -> None:
        schedulers = self.lr_schedulers()
        if schedulers is None:
            return
        for sched in schedulers if isinstance(schedulers, list) else [schedulers]:
            sched.step()

    def _log_terms(
        self, stage: str, out: Mapping[str, Any], batch_size: int, on_step: bool
    ) -> None:
        values: dict[str, torch.Tensor] = {}
        if "silog" in out:
            values["silog"] = out["silog"]
        if "pose_loss" in out:
            values["pose_loss"] = out["pose_loss"]
        if "level_factor" in out:
            values["level_log_factor"] = out["level_factor"].log().abs().mean()
        if "pose" in out:
            normal = out["pose"]["normal"]
            values.update(
                plane_distance=out["pose"]["distance"].mean(),
                plane_tilt_deg=_normal_error_deg(
                    normal, normal.new_tensor([[0.0, 1.0, 0.0]])
                ).mean(),
            )
        if "photos" in out:
            values.update(
                photometric=out["photos"][0],
                smoothness=out["smoothness"],
                valid_frac=out["valid_frac"],
            )
            if "capped_frac" in out:
                values["capped_frac"] = out["capped_frac"]
            if "pe_cap" in out:
                values["pe_cap"] = out["pe_cap"]
            if len(out["photos"]) > 1:
                values.update({f"photometric_s{s}": p for s, p in enumerate(out["photos"])})
        kwargs = {"on_step": on_step, "on_epoch": not on_step, "batch_size": batch_size}
        self.log(
            f"{stage}/loss", out["loss"].detach(), prog_bar=True, sync_dist=not on_step, **kwargs
        )
        self.log_dict(
            {f"{stage}/{k}": v.detach().float() for k, v in values.items()},
            sync_dist=not on_step,
            **kwargs,
        )

    def configure_optimizers(self) -> Any:
        cfg = self.cfg
        opts: list[torch.optim.Optimizer] = [
            torch.optim.Adam(self.depth_net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        ]
        if self.pose_net is not None and cfg.pose_optimizer == "adam":
            opts.append(torch.optim.Adam(self.pose_net.parameters(), lr=cfg.pose_lr))
        elif self.pose_net is not None:
            opts.append(
                torch.optim.SGD(
                    self.pose_net.parameters(), lr=cfg.pose_lr, momentum=cfg.pose_momentum
                )
            )
        if cfg.lr_step_epochs > 0:
            scheds = [
                torch.optim.lr_scheduler.StepLR(o, cfg.lr_step_epochs, gamma=cfg.lr_gamma)
                for o in opts
            ]
            return opts, scheds
        return opts

    # ------------------------------------------------------------------ validation

    def completed_depth(self, batch: Mapping[str, Any], out: Mapping[str, Any]) -> torch.Tensor:
        """Network depth with the water pixels completed from the plane (see module doc)."""
        depth, mask, K = out["depth"], out["mask"], batch["K"]
        if "pose" in out:
            normal, distance = out["pose"]["normal"], out["pose"]["distance"]
            return complete_with_plane(depth, mask, normal, distance, K, self.cfg.max_depth)
        # gt mode: the oracle GT plane, at unit distance like the training target
        has = batch["has_plane"].bool()
        normal = torch.where(has[:, None], batch["plane_normal"], depth.new_tensor([0.0, 1.0, 0.0]))
        completed = complete_with_plane(
            depth, mask, normal.float(), torch.ones_like(normal[:, 0]), K, self.cfg.max_depth
        )
        return torch.where(has[:, None, None, None], completed, depth)

    def on_validation_epoch_start(self) -> None:
        for acc in self.val_metrics.values():
            acc.reset()

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        out = self.shared_step(batch)
        batch_size = len(batch["image"])
        self._log_terms("val", out, batch_size, on_step=False)
        gt, gt_water = batch["depth"].float(), batch["mask"] > 0.5
        completed = self.completed_depth(batch, out)
        entire = self.val_metrics["entire"].update(completed, gt)
        self.val_metrics["non_reflective"].update(out["depth"], gt, ~gt_water)
        self.val_metrics["water"].update(completed, gt, gt_water, scale=entire["scale"])
        if "pose" in out and bool(batch["has_plane"].any()):
            has = batch["has_plane"].bool()
            err = _normal_error_deg(out["pose"]["normal"][has], batch["plane_normal"][has].float())
            n_plane = int(has.sum())
            self.log("val/normal_error_deg", err.mean(), sync_dist=True, batch_size=n_plane)
        if batch_idx == 0 and self.cfg.num_log_images > 0:
            n = self.cfg.num_log_images
            maps = {"image": batch["image"][:n], "water_mask": out["mask"][:n]}
            if "warped" in out:
                maps.update(warped=out["warped"][:n], valid=out["valid"][:n])
            maps.update(depth=out["depth"][:n], completed_depth=completed[:n], gt_depth=gt[:n])
            log_images(self, "val/examples", maps)

    def on_validation_epoch_end(self) -> None:
        logged = {}
        for region, acc in self.val_metrics.items():
            metrics = reduce_depth_accumulator(self, acc).compute()
            logged.update({f"val/{region}/{k}": v for k, v in metrics.items()})
        # A region without any GT (e.g. no water in the split) is NaN.
        self.log_dict(logged)


def _no_closure() -> None:
    return None
