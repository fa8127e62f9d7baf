"""Training entry points: config → data → system → Lightning Trainer → checkpoints → export.

``train_segmentation`` and ``train_depth`` are what the CLI calls. A run folder ``OUT``
holds::

    OUT/config.yaml          the resolved configuration (defaults ← YAML ← overrides)
    OUT/last.ckpt            latest state (every ``checkpoint_every_n_steps``, each epoch
                             end and at the end); ``resume=True`` continues from it
    OUT/best.ckpt            best validation score (val/dice_loss or val/entire/abs_rel)
    OUT/model.safetensors    the networks of the best checkpoint (else the final state) for
    OUT/model.json           inference without Lightning: keys ``"<network>.<param>"`` with
                             network names ``segmentation`` / ``depth`` / ``pose``, and the
                             JSON config ``{"format": "reflectdepth-networks", "version": 1,
                             "kind", "networks": {name: net.config}, "input_size": [W, H],
                             "train_config": {...}, "checkpoint": "best.ckpt"}``
    OUT/csv/version_N/metrics.csv, OUT/tensorboard/version_N/   logs (one version per start)

:func:`export_checkpoint` exports another checkpoint (``last.ckpt``: the final state) the
same way. Load the export with :func:`load_networks`; several exports (a segmentation run and
a depth run) merge by loading both and :func:`export_networks` of the union.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only

from reflectdepth import checkpoints
from reflectdepth.data.datamodule import WaterSceneDataModule
from reflectdepth.errors import UserError
from reflectdepth.training.config import (
    CommonConfig,
    DepthConfig,
    config_to_dict,
    load_config,
    write_config,
)
from reflectdepth.training.export import EXPORT_NAME, export_networks

log = logging.getLogger(__name__)

MONITORS = {"segmentation": ("val/dice_loss", "min"), "depth": ("val/entire/abs_rel", "min")}
Overrides = Mapping[str, Any] | Iterable[str] | None


class LastCheckpoint(Callback):
    """Keep ``path`` (``last.ckpt``) current: every ``every_n_steps`` optimisation steps, at
    each epoch end, when training ends and when it is interrupted (Ctrl-C). Written to a
    temporary file and renamed, so a run killed mid-write still leaves the previous
    ``last.ckpt`` intact."""

    def __init__(self, path: Path, every_n_steps: int = 0) -> None:
        self.path, self.every_n_steps = Path(path), every_n_steps
        self._saved_step = -1

    def _save(self, trainer: pl.Trainer) -> None:
        if trainer.sanity_checking or trainer.global_step == self._saved_step:
            return
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        trainer.save_checkpoint(tmp, weights_only=False)  # all ranks call it; rank 0 writes
        if trainer.is_global_zero:
            os.replace(tmp, self.path)
        trainer.strategy.barrier("last_checkpoint")
        self._saved_step = trainer.global_step

    def on_train_batch_end(self, trainer: pl.Trainer, *args: Any) -> None:
        if self.every_n_steps > 0 and trainer.global_step % self.every_n_steps == 0:
            self._save(trainer)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._save(trainer)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._save(trainer)

    def on_exception(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException
    ) -> None:
        if isinstance(exception, KeyboardInterrupt):  # Ctrl-C: keep the steps done so far
            self._save(trainer)


def resolve_precision(cfg: CommonConfig) -> str:
    """``cfg.precision``, with ``"auto"`` → ``32-true`` on CPU, ``bf16-mixed`` on a GPU that
    supports bf16, else ``16-mixed``."""
    if cfg.precision != "auto":
        return cfg.precision
    gpu = cfg.accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available()
    if not gpu:
        return "32-true"
    return "bf16-mixed" if torch.cuda.is_bf16_supported() else "16-mixed"


def build_loggers(cfg: CommonConfig, out_dir: Path) -> list[Logger]:
    """CSV always; TensorBoard too when ``cfg.tensorboard`` and the package is installed."""
    loggers: list[Logger] = [CSVLogger(save_dir=str(out_dir), name="csv")]
    if cfg.tensorboard:
        try:
            loggers.append(TensorBoardLogger(save_dir=str(out_dir), name="tensorboard"))
        except ModuleNotFoundError:
            log.info("tensorboard is not installed: logging to CSV only")
    return loggers


def build_trainer(
    cfg: CommonConfig,
    out_dir: Path,
    kind: str,
    logger: bool | list[Logger] | None = None,
    callbacks: Iterable[Callback] = (),
) -> pl.Trainer:
    """The Lightning Trainer of a run in ``out_dir`` (devices, precision, checkpoints, logs).

    ``logger``: ``None`` = CSV + TensorBoard in ``out_dir``, ``False`` = none, or a list;
    ``callbacks`` are added to the best/last checkpoint callbacks.
    """
    monitor, mode = MONITORS[kind]
    best = ModelCheckpoint(
        dirpath=str(out_dir),
        filename="best",
        monitor=monitor,
        mode=mode,
        save_top_k=1,
        save_last=False,
        auto_insert_metric_name=False,
    )
    last = LastCheckpoint(out_dir / "last.ckpt", cfg.checkpoint_every_n_steps)
    return pl.Trainer(
        accelerator=cfg.accelerator,
        devices=cfg.devices,
        num_nodes=cfg.num_nodes,
        strategy=cfg.strategy,
        precision=resolve_precision(cfg),
        max_epochs=cfg.max_epochs if cfg.max_epochs > 0 else -1,
        max_steps=cfg.max_steps,
        default_root_dir=str(out_dir),
        logger=build_loggers(cfg, out_dir) if logger is None else logger,
        callbacks=[best, last, *callbacks],
        enable_progress_bar=cfg.progress_bar,
        log_every_n_steps=cfg.log_every_n_steps,
        check_val_every_n_epoch=cfg.check_val_every_n_epoch,
        val_check_interval=cfg.val_check_interval,
        limit_train_batches=cfg.limit_train_batches,
        limit_val_batches=cfg.limit_val_batches,
        num_sanity_val_steps=cfg.num_sanity_val_steps,
        deterministic=cfg.deterministic,
    )


def build_datamodule(cfg: CommonConfig, data_dir: str | os.PathLike) -> WaterSceneDataModule:
    """The DataModule for ``cfg``. Self-supervised depth does not need GT depth to train (it
    is only read for the validation metrics); segmentation and GT supervision need labels."""
    needs_depth = isinstance(cfg, DepthConfig) and cfg.supervision == "gt"
    needs_mask = not isinstance(cfg, DepthConfig) or cfg.mask_source == "gt"
    return WaterSceneDataModule(
        str(data_dir),  # a str, so checkpoints (which keep the hparams) load weights_only
        size=tuple(cfg.size) if cfg.size else None,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        train_split=cfg.train_split,
        val_split=cfg.val_split,
        val_holdout=cfg.val_holdout,
        crop=cfg.crop,
        hflip=cfg.hflip,
        photometric=cfg.photometric_aug,
        require_depth=needs_depth,
        require_mask=needs_mask,
    )


def _build_system(kind: str, cfg: CommonConfig) -> pl.LightningModule:
    if kind == "segmentation":
        from reflectdepth.training.segmentation import SegmentationSystem

        return SegmentationSystem(cfg)
    from reflectdepth.training.depth import DepthSystem

    return DepthSystem(cfg)


def _export_run(
    system: pl.LightningModule,
    kind: str,
    cfg: CommonConfig,
    out_dir: Path,
    source: Path | None = None,
    dest: Path | None = None,
    state: Mapping[str, torch.Tensor] | None = None,
) -> Path:
    """Load ``state`` (else ``source``'s, else the best/last checkpoint's) into ``system`` and
    export its networks to ``dest`` (default ``out_dir/model``)."""
    if source is None:
        best = out_dir / "best.ckpt"
        source = best if best.is_file() else out_dir / "last.ckpt"
    if state is None and source.is_file():
        state = torch.load(source, map_location="cpu", weights_only=True)["state_dict"]
    if state is not None:
        system.load_state_dict(state, strict=True)
    if kind == "segmentation":
        networks = {"segmentation": system.net}
    else:
        networks = {
            "depth": system.depth_net,
            "pose": system.pose_net,
            "segmentation": system.seg_net,
        }
    extra = {
        "kind": kind,
        "input_size": list(cfg.size) if cfg.size else None,
        "checkpoint": source.name,
        "train_config": config_to_dict(cfg),
    }
    return export_networks(dest or out_dir / EXPORT_NAME, networks, extra)


def export_checkpoint(
    run_dir: str | os.PathLike, checkpoint: str = "last.ckpt", out: str | os.PathLike | None = None
) -> Path:
    """Export another checkpoint of a finished run for inference, like ``model.safetensors``.

    A run exports its *best* checkpoint (by the validation monitor, which for depth is the
    GT-based ``val/entire/abs_rel``); this exports e.g. ``last.ckpt``, the state after the
    final step, to ``out`` (``NAME`` or ``NAME.safetensors``, plus ``NAME.json``; default
    ``RUN/<checkpoint stem>/model``) with the run's ``config.yaml``. Returns the
    ``.safetensors`` path. A missing or unreadable file raises :class:`UserError` naming it.
    """
    run_dir = Path(run_dir)
    source, config = run_dir / checkpoint, run_dir / "config.yaml"
    for path in (source, config):
        if not path.is_file():
            raise UserError(f"cannot export {run_dir}: {path} not found")
    state, _ = checkpoints.load_weights(source)  # a clear error for a corrupt checkpoint
    kind = "depth" if any(k.startswith("depth_net.") for k in state) else "segmentation"
    cfg = load_config(kind, config)
    dest = Path(out) if out is not None else run_dir / source.stem / EXPORT_NAME
    dest.parent.mkdir(parents=True, exist_ok=True)
    return _export_run(_build_system(kind, cfg), kind, cfg, run_dir, source, dest, state)


# ----------------------------------------------------------------------------- entry points


def _train(
    kind: str,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: str | os.PathLike | None,
    overrides: Overrides,
    resume: bool,
    logger: bool | list[Logger] | None = None,
    callbacks: Iterable[Callback] = (),
) -> Path:
    out_dir = Path(out_dir)
    last = out_dir / "last.ckpt"
    if resume:
        if not last.is_file():
            raise UserError(f"--resume: {last} not found (nothing to resume in {out_dir})")
        if config is None and (out_dir / "config.yaml").is_file():
            config = out_dir / "config.yaml"
    elif last.exists():
        raise UserError(
            f"{out_dir} already holds a run ({last.name}); pass --resume to continue it or "
            "choose another --out"
        )
    cfg = load_config(kind, config, overrides)
    if not Path(data_dir).is_dir():
        raise UserError(f"--data: dataset folder not found: {data_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    pl.seed_everything(cfg.seed, workers=True, verbose=False)
    datamodule = build_datamodule(cfg, data_dir)
    system = _build_system(kind, cfg)
    trainer = build_trainer(cfg, out_dir, kind, logger=logger, callbacks=callbacks)
    rank_zero_only(write_config)(cfg, out_dir / "config.yaml")
    trainer.fit(system, datamodule=datamodule, ckpt_path=str(last) if resume else None)
    if trainer.is_global_zero:
        _export_run(system, kind, cfg, out_dir)
    best = out_dir / "best.ckpt"
    return best if best.is_file() else last


def train_segmentation(
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: str | os.PathLike | None = None,
    overrides: Overrides = None,
    resume: bool = False,
    logger: bool | list[Logger] | None = None,
    callbacks: Iterable[Callback] = (),
) -> Path:
    """Train the water-segmentation U-Net on ``data_dir``; returns the best (else last) ckpt.

    ``config`` is a YAML file of :class:`~reflectdepth.training.config.SegConfig` keys,
    ``overrides`` a dict or ``["key=value", ...]``; ``resume=True`` continues
    ``out_dir/last.ckpt`` (with ``out_dir/config.yaml`` when no config is given).
    ``logger``: ``None`` = CSV + TensorBoard in ``out_dir``, ``False`` = none, or a list;
    ``callbacks``: extra Lightning callbacks.
    """
    return _train("segmentation", data_dir, out_dir, config, overrides, resume, logger, callbacks)


def train_depth(
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: str | os.PathLike | None = None,
    overrides: Overrides = None,
    resume: bool = False,
    logger: bool | list[Logger] | None = None,
    callbacks: Iterable[Callback] = (),
) -> Path:
    """Train DepthNet + PoseNet on the reflection (or with GT, ``supervision=gt``).

    Arguments as :func:`train_segmentation`, with
    :class:`~reflectdepth.training.config.DepthConfig` keys (``loss``, ``kernel``,
    ``gaussian``, ``pose``... match the CLI flags).
    """
    return _train("depth", data_dir, out_dir, config, overrides, resume, logger, callbacks)
