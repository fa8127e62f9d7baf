"""Helpers shared by the training systems: optimisers, guards, DDP metric sync, images.

Kept out of the systems so each LightningModule reads as its method: networks, losses,
optimisers. Nothing here keeps state, and nothing imports Lightning (the modules are only
annotations): the Lightning-free objective (:mod:`reflectdepth.training.objective`) uses the
guards too.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from reflectdepth.metrics import DEPTH_METRIC_KEYS, DepthMetricAccumulator, SegmentationAccumulator

if TYPE_CHECKING:
    import lightning.pytorch as pl

log = logging.getLogger(__name__)


def build_adam(params: Iterable[torch.nn.Parameter], cfg: Any) -> Any:
    """Adam (``cfg.lr``, ``cfg.weight_decay``), with a StepLR when ``cfg.lr_step_epochs > 0``.

    Returns what ``configure_optimizers`` may return under automatic optimisation.
    """
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.lr_step_epochs > 0:
        sched = torch.optim.lr_scheduler.StepLR(opt, cfg.lr_step_epochs, gamma=cfg.lr_gamma)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
    return opt


def load_init_weights(path: str, targets: Mapping[str, torch.nn.Module | None], need: str) -> None:
    """``init_weights``: copy an export's networks (``"segmentation"``, ``"depth"``,
    ``"pose"``) into the ``targets`` of the same names (``None`` targets and networks the
    export lacks are skipped; the export must hold ``need``). Architectures must match the
    config's (width, pose head...); a mismatch is a :class:`UserError` naming the file."""
    from reflectdepth.errors import UserError
    from reflectdepth.training.export import load_networks

    nets, _ = load_networks(path)
    if need not in nets:
        raise UserError(f"init_weights: {path} holds no {need} network")
    for name, net in targets.items():
        if net is None or name not in nets:
            continue
        try:
            net.load_state_dict(nets[name].state_dict(), strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0]
            raise UserError(
                f"init_weights: {path}: its {name} network does not match this config "
                f"(width, pose head, ...): {first}"
            ) from None


def network_input(batch: Mapping[str, Any]) -> torch.Tensor:
    """The image the networks see, ``(B, 3, H, W)``: the photometric variant ``"image_aug"``
    when the dataset made one (``photometric_aug > 0``), else ``"image"``. Losses that
    compare the photo with itself (the reflection warp) keep using ``"image"``."""
    return batch.get("image_aug", batch["image"])


def check_finite(value: torch.Tensor, what: str, step: int, hint: str = "") -> None:
    """Raise ``FloatingPointError`` naming ``what`` and the step if ``value`` has NaN/inf."""
    if not bool(torch.isfinite(value).all()):
        more = f"; {hint}" if hint else ""
        raise FloatingPointError(f"{what} is not finite at step {step}{more}")


def _reduce_sum(module: pl.LightningModule, values: torch.Tensor) -> torch.Tensor:
    trainer = module._trainer  # None outside a Trainer (plain evaluation)
    if trainer is None or trainer.world_size == 1:
        return values
    return trainer.strategy.reduce(values.to(module.device), reduce_op="sum").cpu()


def reduce_depth_accumulator(
    module: pl.LightningModule, acc: DepthMetricAccumulator
) -> DepthMetricAccumulator:
    """Sum ``acc``'s per-image sums and counts over DDP processes (in place); returns it."""
    packed = torch.tensor(
        [acc.sums[k] for k in DEPTH_METRIC_KEYS] + [acc.count, acc.skipped], dtype=torch.float64
    )
    packed = _reduce_sum(module, packed)
    acc.sums = {k: float(packed[i]) for i, k in enumerate(DEPTH_METRIC_KEYS)}
    acc.count, acc.skipped = int(packed[-2]), int(packed[-1])
    return acc


def reduce_segmentation_accumulator(
    module: pl.LightningModule, acc: SegmentationAccumulator
) -> SegmentationAccumulator:
    """Sum ``acc``'s confusion counts and score histograms over DDP processes (in place)."""
    counts = torch.tensor([acc.tp, acc.fp, acc.tn, acc.fn], dtype=torch.int64)
    packed = _reduce_sum(module, torch.cat([counts, acc.hist_pos, acc.hist_neg]))
    acc.tp, acc.fp, acc.tn, acc.fn = (int(v) for v in packed[:4])
    acc.hist_pos, acc.hist_neg = packed[4 : 4 + acc.bins], packed[4 + acc.bins :]
    return acc


def _to_rgb(name: str, maps: torch.Tensor) -> torch.Tensor:
    """``(N, C, H, W)`` → ``(N, 3, H, W)`` in [0, 1]; depth maps colourised (near = bright)."""
    maps = maps.detach().float().cpu()
    if maps.shape[1] == 3:
        return maps.clamp(0.0, 1.0)
    if "depth" in name:
        from reflectdepth.viz import colorize_depth

        rgb = [colorize_depth(m[0].numpy()) for m in maps]
        return torch.from_numpy(np.stack(rgb)).permute(0, 3, 1, 2).float() / 255.0
    return maps[:, :1].clamp(0.0, 1.0).expand(-1, 3, -1, -1)


def log_images(module: pl.LightningModule, tag: str, maps: Mapping[str, torch.Tensor]) -> None:
    """Log example images to every logger that can show them (TensorBoard); else nothing.

    ``maps`` are ``(N, C, H, W)`` tensors of one size (images, masks, depth); each example
    becomes one row of the picture, the maps side by side in the given order.
    """
    trainer = module._trainer
    if trainer is None or not trainer.is_global_zero or trainer.sanity_checking:
        return
    writers = [lg.experiment for lg in trainer.loggers if hasattr(lg.experiment, "add_image")]
    if not writers or not maps:
        return
    rows = torch.cat([_to_rgb(name, m) for name, m in maps.items()], dim=3)  # side by side
    picture = torch.cat(list(rows), dim=1)  # examples stacked vertically: (3, N*H, k*W)
    for writer in writers:
        writer.add_image(tag, picture, global_step=trainer.global_step)
