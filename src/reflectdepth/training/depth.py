"""Reflection-supervised depth training system (paper Algorithm 1), and a GT-supervised reference.

Per batch (``supervision="self"``):

1. water mask ``M``: the GT mask, or a frozen segmentation net's prediction;
2. the loss of :class:`~reflectdepth.training.objective.DepthObjective`, which holds the
   computation without Lightning (test-time refinement calls it too): ``depth =
   DepthNet(I_real or I, M)``, ``(R, t) = PoseNet(I_real, I_virtual)``, the real view
   synthesised from the reflection through the mirror pose, the photometric error of the dry
   pixels plus the edge-aware smoothness (``pe_cap``, ``occlusion``, ``pose_source:
   reflection`` and ``depth_level: photometric`` as :mod:`~reflectdepth.training.objective`
   describes them);
3. one backward pass, then Adam steps the depth net and SGD the pose net (manual
   optimisation, two optimisers).

``supervision="gt"`` trains the same DepthNet with the scale-invariant log loss on valid
non-water GT pixels (the upper-bound reference); GT depth is divided by the GT plane distance
when known so both modes predict camera-height units. ``pose_supervision="gt"`` adds a PoseNet
that regresses the GT water plane (:meth:`DepthObjective.pose_terms
<reflectdepth.training.objective.DepthObjective.pose_terms>`): with ``supervision="gt"``
this is the fully synthetic-supervised model (depth and plane from the generator's ground
truth), whose validation completes the water from the *predicted* plane.

Validation logs, per epoch, the median-scaled depth metrics (DESIGN §8) for the entire image
with plane completion (water pixels get the depth of the predicted plane; in ``gt`` mode the
GT plane — an oracle), for the non-reflective region (network depth, GT mask = 0) and for the
water region (the completed map scaled by the entire image's median factor, so the plane is
judged at the scale of the scene), plus the plane-normal error against the GT plane.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch

from reflectdepth.errors import UserError
from reflectdepth.geometry import complete_with_plane
from reflectdepth.metrics import DepthMetricAccumulator
from reflectdepth.networks import DepthNet, PoseNet, networks_from_bundle
from reflectdepth.training.common import (
    check_finite,
    load_init_weights,
    log_images,
    network_input,
    reduce_depth_accumulator,
)
from reflectdepth.training.config import DepthConfig, config_to_dict, load_config
from reflectdepth.training.objective import DepthObjective, gt_water_mask

REGIONS = ("entire", "non_reflective", "water")


def _normal_error_deg(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    cos = (pred * gt).sum(dim=1) / (pred.norm(dim=1) * gt.norm(dim=1)).clamp_min(1e-12)
    return torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))


def load_segmentation_net(path: str) -> torch.nn.Module:
    """A frozen :class:`SegmentationNet` from a weights file exported by ``train_segmentation``."""
    from reflectdepth.checkpoints import load_weights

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
        # the loss, and its per-photo caches (reflection plane, level)
        self.objective = DepthObjective(config)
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
            return gt_water_mask(batch)
        with torch.no_grad():
            prob = self.seg_net(network_input(batch)).prob
        return (prob >= self.cfg.seg_threshold).to(batch["image"].dtype)

    def forward(self, image: torch.Tensor, water_mask: torch.Tensor) -> torch.Tensor:
        """Network depth ``(B, 1, H, W)`` (model units) of images ``(B, 3, H, W)``."""
        return self.depth_net(image, water_mask).depth

    def shared_step(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Forward pass and loss terms of one batch (train and validation alike): the
        :class:`~reflectdepth.training.objective.DepthObjective` of this system's networks,
        with its water mask (:meth:`water_mask`)."""
        mask = self.water_mask(batch)
        return self.objective(self.depth_net, self.pose_net, batch, mask, self.global_step)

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
