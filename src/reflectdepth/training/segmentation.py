"""Water segmentation training system: the U-Net, Dice loss and Adam (paper §III-A).

The LightningModule only composes :class:`~reflectdepth.networks.SegmentationNet`,
:func:`~reflectdepth.losses.dice_loss` and
:class:`~reflectdepth.metrics.SegmentationAccumulator`; one shared step serves training and
validation. Batches are the sample dicts of :mod:`reflectdepth.data.dataset` (``"image"``,
``"mask"`` are used).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch

from reflectdepth.losses import dice_loss
from reflectdepth.metrics import SegmentationAccumulator
from reflectdepth.networks import SegmentationNet
from reflectdepth.training.common import (
    build_adam,
    check_finite,
    load_init_weights,
    log_images,
    network_input,
    reduce_segmentation_accumulator,
)
from reflectdepth.training.config import SegConfig, config_to_dict, load_config


class SegmentationSystem(pl.LightningModule):
    """Trains :class:`SegmentationNet` on GT water masks with the binary Dice loss.

    Args:
        config: a :class:`~reflectdepth.training.config.SegConfig` or its dict (as saved in
            the checkpoint's hyper-parameters; unknown keys raise).

    Logged: ``train/dice_loss`` every step, ``val/dice_loss`` and ``val/<metric>`` (average
    precision, precision, recall, FPR, FNR; fractions, pixels pooled over the split) every
    validation epoch. ``val/dice_loss`` is the checkpoint monitor.
    """

    def __init__(self, config: SegConfig | Mapping[str, Any]) -> None:
        super().__init__()
        if not isinstance(config, SegConfig):
            config = load_config("segmentation", overrides=dict(config))
        self.cfg = config
        self.save_hyperparameters({"config": config_to_dict(config)})
        self.net = SegmentationNet(width=config.width, up_mode=config.up_mode)
        if config.init_weights:
            load_init_weights(str(config.init_weights), {"segmentation": self.net}, "segmentation")
        self.val_metrics = SegmentationAccumulator(threshold=config.threshold)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Water probability ``(B, 1, H, W)`` for images ``(B, 3, H, W)`` in [0, 1]."""
        return self.net(image).prob

    def shared_step(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Prediction and Dice loss of one batch (train and validation alike)."""
        out = self.net(network_input(batch))
        prob = out.prob.float()
        loss = dice_loss(prob, batch["mask"].float(), eps=self.cfg.dice_eps)
        return {"loss": loss, "prob": prob}

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        out = self.shared_step(batch)
        check_finite(out["loss"], "segmentation Dice loss", self.global_step)
        self.log("train/dice_loss", out["loss"], prog_bar=True, batch_size=len(batch["image"]))
        return out["loss"]

    def on_validation_epoch_start(self) -> None:
        self.val_metrics.reset()

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        out = self.shared_step(batch)
        self.log(
            "val/dice_loss", out["loss"], prog_bar=True, sync_dist=True, batch_size=len(out["prob"])
        )
        self.val_metrics.update(out["prob"], batch["mask"])
        if batch_idx == 0 and self.cfg.num_log_images > 0:
            n = self.cfg.num_log_images
            maps = {"image": batch["image"], "gt_mask": batch["mask"], "prob": out["prob"]}
            log_images(self, "val/examples", {k: v[:n] for k, v in maps.items()})

    def on_validation_epoch_end(self) -> None:
        metrics = reduce_segmentation_accumulator(self, self.val_metrics).compute()
        self.log_dict({f"val/{k}": v for k, v in metrics.items()}, sync_dist=False)

    def configure_optimizers(self) -> Any:
        return build_adam(self.net.parameters(), self.cfg)
