"""Self-supervised adaptation of a trained model to a folder of unlabeled photos.

``reflectdepth adapt PHOTOS --out RUN`` (DESIGN.md §7). The initial model (the shipped
default or ``--init``) is the prior; each photo's reflection adapts it:

1. :func:`~reflectdepth.training.adapt_data.prepare_photos` runs the initial model once per
   photo: its water mask, its depth (the prior), the water plane from the reflection's
   epipole, and the reflection's *stereo depth* of the dry pixels it shows
   (:mod:`reflectdepth.mirror_stereo`) — no labels;
2. :class:`AdaptSystem` fine-tunes the depth network with, per image (dry pixels ``P``),

       L = w_s · L_stereo + w_p · L_prior + w_e · smoothness,
       L_stereo = mean_P∩S |g − med g| + w_l · |med g|,   g = ln D − ln D_stereo,
       L_prior  = mean_P |h − med h|,                      h = ln D − ln D_prior,

   a robust (L1, median-centred) log loss: the stereo depth gives the shape where it matched
   and, weakly, the level in camera heights; the prior keeps the initial shape elsewhere
   (scale-free). Stereo mismatches and the prior's errors cost linearly, not quadratically.
   The prior's log depth is first scaled about its median by the folder's slope
   (``prior_slope``; by default the median over the photos of the stereo depth's slope
   against the prior's, :mod:`reflectdepth.depth_range`): the prior keeps its shape, the
   reflection sets its depth range.
   With ``plane_weight > 0`` the pose net learns, beside it, each photo's reflection normal
   (``+ w_n · |n_pose − n_reflection|`` on the photos that have one): where the reflection
   finds no plane, the pose net's normal is what ``predict`` falls back to;
3. the result is one bundle ``RUN/model.safetensors`` + ``model.json``: the adapted depth
   (and pose) network with the initial segmentation network — its BatchNorm statistics
   re-estimated on the photos before step 1 (``seg_batchnorm``,
   :mod:`reflectdepth.training.adapt_batchnorm`) and, with ``seg_self_train_steps`` > 0,
   self-trained on their confident pixels (:mod:`reflectdepth.training.adapt_segmentation`)
   — predicting by default with the plane from the reflection.

The run folder::

    RUN/config.yaml               the resolved AdaptConfig
    RUN/segmentation.safetensors  the self-trained segmentation (seg_self_train_steps > 0;
                                  reused by --resume)
    RUN/prepared.safetensors/.json the prepared photos (reused by --resume)
    RUN/last.ckpt                 latest state (every checkpoint_every_n_steps and at the end)
    RUN/csv/version_N/metrics.csv the loss terms per logged step
    RUN/summary.json              photos used / skipped (and why), loss before / after
    RUN/model.safetensors + .json the bundle for predict / evaluate / serve --weights
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, EMAWeightAveraging

from reflectdepth import io
from reflectdepth.data.augment import photometric_augment
from reflectdepth.depth_range import folder_slope, photo_slopes
from reflectdepth.errors import UserError
from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm
from reflectdepth.training.adapt_data import PreparedPhotos, find_photos, prepare_photos
from reflectdepth.training.adapt_objective import adaptation_terms, plane_term
from reflectdepth.training.adapt_segmentation import adapt_segmentation
from reflectdepth.training.config import (
    AdaptConfig,
    config_to_dict,
    load_config,
    parse_overrides,
    write_config,
)
from reflectdepth.training.run import LastCheckpoint, build_loggers, resolve_precision

PREPARED_NAME = "prepared.safetensors"
SEGMENTATION_NAME = "segmentation.safetensors"  # the self-trained segmentation (--resume)


class PreparedDataset(torch.utils.data.Dataset):
    """Samples of :class:`PreparedPhotos`: ``image`` float (3, H, W) in [0, 1], ``image_aug``
    (the networks' input), ``K`` (3, 3), ``mask``/``prior``/``stereo`` (1, H, W), ``normal``
    (3,) the plane normal prepared and ``plane_weight`` (scalar) 1 where it came from the
    reflection, with a random left-right flip (``K``'s principal point and the normal's x
    flipped with it) when ``hflip > 0``."""

    def __init__(self, prepared: PreparedPhotos, hflip: float = 0.0, photometric: float = 0.0):
        self.t = prepared.tensors
        self.hflip, self.photometric = float(hflip), float(photometric)
        self.plane_weight = torch.tensor(
            [float(i.get("plane_source") == "reflection") for i in prepared.info]
        )

    def __len__(self) -> int:
        return int(self.t["image"].shape[0])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        image = self.t["image"][index].float() / 255.0
        sample = {
            "image": image,
            "K": self.t["K"][index].clone(),
            "mask": self.t["mask"][index].float(),
            "prior": self.t["prior"][index].float(),
            "stereo": self.t["stereo"][index].float(),
            "normal": self.t["normal"][index].float().clone(),
            "plane_weight": self.plane_weight[index],
        }
        if self.hflip > 0 and float(torch.rand(())) < self.hflip:
            width = image.shape[-1]
            for key in ("image", "mask", "prior", "stereo"):
                sample[key] = sample[key].flip(-1)
            sample["K"][0, 2] = (width - 1) - sample["K"][0, 2]
            sample["normal"][0] = -sample["normal"][0]  # the camera's x axis is mirrored
        augment = self.photometric > 0 and float(torch.rand(())) < self.photometric
        sample["image_aug"] = photometric_augment(sample["image"]) if augment else sample["image"]
        return sample


class AdaptSystem(pl.LightningModule):
    """Fine-tunes ``depth_net`` (and, with ``plane_weight > 0`` and a ``pose_net``, the pose
    net) on prepared photos with the loss of the module docstring.

    Logged every step: ``train/loss``, ``train/stereo``, ``train/prior``, ``train/smoothness``
    and with the pose net ``train/plane`` (on the steps that train it: ``plane_every``).
    """

    def __init__(
        self,
        config: AdaptConfig | Mapping[str, Any],
        depth_net: torch.nn.Module,
        pose_net: torch.nn.Module | None = None,
    ):
        super().__init__()
        if not isinstance(config, AdaptConfig):
            config = load_config("adapt", overrides=dict(config))
        self.cfg = config
        self.save_hyperparameters({"config": config_to_dict(config)})
        self.depth_net = depth_net
        self.pose_net = pose_net if config.plane_weight > 0 else None

    def terms(
        self, batch: Mapping[str, torch.Tensor], plane: bool = True
    ) -> dict[str, torch.Tensor]:
        """The loss and its terms (scalars) of one batch (:func:`adaptation_terms`, and
        :func:`plane_term` for the pose net unless ``plane`` is false)."""
        terms = adaptation_terms(self.depth_net, batch, self.cfg)
        if self.pose_net is not None and plane:
            terms["plane"] = plane_term(self.pose_net, batch)
            terms["loss"] = terms["loss"] + self.cfg.plane_weight * terms["plane"]
        return terms

    def training_step(self, batch: Mapping[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        # the pose net's term on every plane_every-th step: on the others its parameters get
        # no gradient, and Adam leaves them (and their moments) as they are
        terms = self.terms(batch, plane=self.global_step % self.cfg.plane_every == 0)
        if not bool(torch.isfinite(terms["loss"])):
            raise FloatingPointError(
                f"adaptation loss is not finite at step {self.global_step}; lower lr "
                f"(now {self.cfg.lr})"
            )
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items()},
            on_step=True,
            on_epoch=False,
            prog_bar=False,
            batch_size=len(batch["image"]),
        )
        return terms["loss"]

    def configure_optimizers(self) -> Any:
        groups = [{"params": list(self.depth_net.parameters())}]
        if self.pose_net is not None:
            lr = self.cfg.lr if self.cfg.plane_lr is None else self.cfg.plane_lr
            groups.append({"params": list(self.pose_net.parameters()), "lr": lr})
        return torch.optim.Adam(groups, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)


class StepProgress(Callback):
    """One tqdm bar over all optimisation steps (with its ETA), resumed runs included."""

    def __init__(self, total: int) -> None:
        self.total, self.bar = total, None

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, initial=trainer.global_step, desc="adapt", unit="step")

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, *args: Any) -> None:
        if self.bar is not None:
            self.bar.update(trainer.global_step - self.bar.n)
            loss = outputs["loss"] if isinstance(outputs, Mapping) else outputs
            self.bar.set_postfix(loss=f"{float(loss):.4f}")

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.bar is not None:
            self.bar.close()


#: Photos (evenly spaced) on which the summary's loss before / after is measured.
SUMMARY_PHOTOS = 64
#: Seconds of the budget kept for the summary and the export after training.
RESERVE_S = 45.0


@torch.no_grad()
def mean_loss(system: AdaptSystem, prepared: PreparedPhotos, batch_size: int = 8) -> dict:
    """The loss terms over up to :data:`SUMMARY_PHOTOS` evenly spaced prepared photos (no
    augmentation, eval mode) -> floats."""
    was_training = system.training
    system.eval()
    data = PreparedDataset(prepared)
    step = max(1, len(data) // SUMMARY_PHOTOS)
    chosen = list(range(0, len(data), step))[:SUMMARY_PHOTOS]
    sums: dict[str, float] = {}
    for start in range(0, len(chosen), batch_size):
        items = [data[i] for i in chosen[start : start + batch_size]]
        batch = {k: torch.stack([it[k] for it in items]).to(system.device) for k in items[0]}
        for k, v in system.terms(batch).items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(items)
    system.train(was_training)
    return {k: v / max(len(chosen), 1) for k, v in sums.items()}


@contextlib.contextmanager
def quiet_lightning():
    """Lightning's start-up notes (the devices it did not find, a cloud-logging tip, its "fit
    stopped" line) and the deprecation warning that torch's pytree raises inside Lightning
    are not the user's business in ``adapt``, which prints its own progress and summary;
    nor is its note on resuming mid-epoch with a dataloader that is not resumable (a resumed
    run continues at the saved step, its interrupted pass over the photos in a new random
    order, which for shuffled photos is no loss); other warnings and errors still show."""
    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    level = log.level
    log.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
            warnings.filterwarnings("ignore", message=r".*your dataloader is not resumable")
            yield
    finally:
        log.setLevel(level)


def _bundle_train_config(init_config: Mapping[str, Any], cfg: AdaptConfig) -> dict[str, Any]:
    """The bundle's ``train_config`` (a depth config: refinement and the Predictor read it):
    the initial model's, made self-supervised through the reflection's plane (the plane
    adaptation trained with), with ``predict_level`` as the depth level."""
    train = dict(init_config.get("train_config") or {})
    train.update(supervision="self", pose_supervision="self", pose_source="reflection")
    # a depth config knows no stereo level (a Predictor option): the bundle's "predict"
    # entry carries predict_level, which Predictor.from_weights reads first
    train["depth_level"] = "network" if cfg.predict_level == "network" else "photometric"
    return train


def adapt(
    photos_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    init: str | os.PathLike | None = None,
    config: str | os.PathLike | None = None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
    resume: bool = False,
    fov: float | None = None,
    intrinsics: Any = None,
    progress: bool = True,
    callbacks: Iterable[Callback] = (),
    on_skip: Callable[[str, str], None] | None = None,
    statistics_only: bool = False,
) -> dict[str, Any]:
    """Adapt a model to the photos of ``photos_dir``; writes the run folder ``out_dir``
    (module docstring) and returns its summary.

    ``statistics_only``: only the segmentation's statistics (``seg_batchnorm``), in seconds;
    no photo is prepared and nothing trained: ``out_dir`` gets the initial model with those
    statistics (its ``"predict"`` defaults kept), ``config.yaml`` and ``summary.json``.

    ``init`` overrides the config's ``init_weights``; ``overrides`` are AdaptConfig keys
    (``["key=value", ...]`` or a dict); ``resume`` continues ``out_dir/last.ckpt`` with the
    run's own config and prepared photos. ``fov`` / ``intrinsics`` (an
    :class:`~reflectdepth.intrinsics.IntrinsicsSpec`) give ``K`` for photos without one in
    ``cameras.json``. ``on_skip(name, reason)`` is called for every photo left out.
    """
    from reflectdepth.predictor import Predictor, default_weights_path
    from reflectdepth.training.export import export_networks, load_networks

    started = time.monotonic()
    out_dir = Path(out_dir)
    last = out_dir / "last.ckpt"
    overrides = parse_overrides(overrides)
    if init is not None:
        overrides["init_weights"] = str(init)
    if resume and statistics_only:
        raise UserError("--statistics-only trains nothing, so there is nothing to --resume")
    if resume:
        if not last.is_file():
            raise UserError(f"--resume: {last} not found (nothing to resume in {out_dir})")
        if config is None:
            config = out_dir / "config.yaml"
    elif last.exists():
        raise UserError(
            f"{out_dir} already holds a run ({last.name}); pass --resume to continue it or "
            "choose another --out"
        )
    cfg = load_config("adapt", config, overrides)
    init_path = Path(cfg.init_weights) if cfg.init_weights else default_weights_path()
    nets, init_config = load_networks(init_path)
    missing = [n for n in ("segmentation", "depth", "pose") if n not in nets]
    if missing:
        raise UserError(
            f"--init {init_path}: holds no {', '.join(missing)} network (adapt needs one bundle "
            "with segmentation, depth and pose, like the shipped model)"
        )
    size = tuple(cfg.size) if cfg.size else tuple(init_config.get("input_size") or ())
    if len(size) != 2:
        raise UserError(f"--init {init_path}: no input_size; set size=WxH")
    network_size = (int(size[0]), int(size[1]))
    photos = find_photos(photos_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_config(cfg, out_dir / "config.yaml")
    seg_photos = None
    self_training = cfg.seg_self_train_steps > 0 and not statistics_only
    seg_batches: list[torch.Tensor] = []
    if cfg.seg_batchnorm:  # before preparing: the masks come from the recalibrated net
        batches = folder_batches([str(p.path) for p in photos], network_size, progress=progress)
        if self_training:  # the self-training learns from the same photos: read them once
            batches = seg_batches = list(batches)
        seg_photos = recalibrate_batchnorm(
            nets["segmentation"], batches, min_images=cfg.seg_batchnorm_min_photos
        )
    if statistics_only:
        return _statistics_only(cfg, out_dir, nets, init_config, init_path, photos, seg_photos,
                                started)  # fmt: skip
    seg_trained = None
    if self_training and seg_photos:  # the masks come from the student, too
        seg_trained = adapt_segmentation(
            nets["segmentation"], seg_batches, network_size,
            steps=cfg.seg_self_train_steps, lr=cfg.seg_self_train_lr,
            source_scenes=cfg.seg_source_scenes, cache=out_dir / SEGMENTATION_NAME,
            progress=progress,
        )  # fmt: skip
    prepared_path = out_dir / PREPARED_NAME
    if prepared_path.is_file() and prepared_path.with_suffix(".json").is_file():
        prepared = PreparedPhotos.load(prepared_path)
        for name, reason in prepared.skipped:
            if on_skip is not None:
                on_skip(name, reason)
    else:
        predictor = Predictor.from_bundle(
            nets, init_config, [init_path], plane="reflection", level="network", fuse="none",
            tta=cfg.prepare_tta, shoreline="off", mask_fill="off", runtime="torch",
        )  # fmt: skip
        prepared = prepare_photos(
            photos, predictor, network_size, fov=fov, intrinsics=intrinsics,
            stereo=cfg.stereo,
            stereo_options={"uniqueness": cfg.stereo_uniqueness,
                            "max_depth": cfg.stereo_max_depth, "mode": cfg.stereo_mode},
            min_water_fraction=cfg.min_water_fraction, progress=progress, on_skip=on_skip,
        )  # fmt: skip
        if len(prepared) == 0:
            reasons = "; ".join(f"{n}: {r}" for n, r in prepared.skipped[:3])
            raise UserError(f"{photos_dir}: no usable photo among {len(photos)} ({reasons})")
        prepared.save(prepared_path)
    measured = folder_slope(i.get("stereo_slope") for i in prepared.info)
    prior_slope = cfg.prior_slope if cfg.prior_slope is not None else (measured or 1.0)
    slopes: float | list[float] = prior_slope
    if cfg.prior_slope is None and measured is not None and cfg.prior_slope_photo > 0:
        own = [i.get("stereo_slope") for i in prepared.info]
        slopes = photo_slopes(own, measured, cfg.prior_slope_photo)
    prepared = prepared.with_prior_slope(slopes)
    if cfg.prior_bound:
        prepared = prepared.with_prior_bound()
    if cfg.shoreline_targets != "none":
        planes = (
            ("reflection",) if cfg.shoreline_targets == "reflection" else ("reflection", "network")
        )
        prepared = prepared.with_shoreline(planes)
    pl.seed_everything(cfg.seed, workers=True, verbose=False)
    system = AdaptSystem(cfg, nets["depth"].train(), nets["pose"].train())
    loss_before = mean_loss(system, prepared)
    budget_s = cfg.max_minutes * 60.0 - (time.monotonic() - started) - RESERVE_S
    if budget_s <= 0:
        raise UserError(f"max_minutes={cfg.max_minutes}: no time left to train after preparing")
    extra_callbacks = [StepProgress(cfg.max_steps)] if progress else []
    if cfg.ema_decay > 0:  # after LastCheckpoint, which saves before the average is copied in
        extra_callbacks.insert(0, EMAWeightAveraging(decay=cfg.ema_decay))
    with quiet_lightning():  # adapt prints its own summary
        trainer = pl.Trainer(
            accelerator=cfg.accelerator,
            devices=1,
            precision=resolve_precision(cfg),
            max_epochs=cfg.max_epochs,
            max_steps=cfg.max_steps,
            max_time=datetime.timedelta(seconds=budget_s),
            default_root_dir=str(out_dir),
            logger=build_loggers(cfg, out_dir),
            callbacks=[
                LastCheckpoint(last, cfg.checkpoint_every_n_steps),
                *extra_callbacks,
                *callbacks,
            ],
            enable_progress_bar=False,
            enable_model_summary=False,
            enable_checkpointing=False,  # last.ckpt is LastCheckpoint's; no validation to rank by
            log_every_n_steps=cfg.log_every_n_steps,
            limit_val_batches=0,
            num_sanity_val_steps=0,
            deterministic=cfg.deterministic,
        )
        loader = torch.utils.data.DataLoader(
            PreparedDataset(prepared, cfg.hflip, cfg.photometric_aug),
            batch_size=cfg.batch_size,
            shuffle=True,
            drop_last=len(prepared) > cfg.batch_size,
            num_workers=cfg.num_workers,
        )
        try:
            trainer.fit(system, train_dataloaders=loader, ckpt_path=str(last) if resume else None)
        except SystemExit:  # Lightning's answer to Ctrl-C, after last.ckpt is saved
            if trainer.interrupted:
                raise KeyboardInterrupt from None
            raise
    loss_after = mean_loss(system, prepared)
    stereo_photos = sum(1 for i in prepared.info if i["stereo_coverage"] > 0)
    summary = {
        "photos": len(photos),
        "used": len(prepared),
        "with_stereo_depth": stereo_photos,
        "mean_stereo_coverage": sum(i["stereo_coverage"] for i in prepared.info)
        / max(len(prepared), 1),
        # the folder's depth range (depth_range.folder_slope; None: too few photos with
        # stereo) and the slope the prior term kept (cfg.prior_slope, else that, else 1)
        "folder_slope": measured,
        "prior_slope": prior_slope,
        # photos whose statistics the segmentation net took (seg_batchnorm; None: off, 0:
        # fewer than seg_batchnorm_min_photos usable, the initial statistics kept)
        "seg_batchnorm_photos": seg_photos,
        # photos the segmentation self-trained on (seg_self_train_steps; None: off or no
        # statistics taken)
        "seg_self_train_photos": seg_trained,
        "skipped": [{"photo": n, "reason": r} for n, r in prepared.skipped],
        "steps": int(trainer.global_step),
        "stopped_by": "max_steps" if trainer.global_step >= cfg.max_steps else "max_minutes",
        "loss_before": loss_before,
        "loss_after": loss_after,
        "init": str(init_path),
        "minutes": (time.monotonic() - started) / 60.0,
    }
    networks = {
        "segmentation": nets["segmentation"],
        "depth": system.depth_net.eval(),
        "pose": (nets["pose"] if system.pose_net is None else system.pose_net).eval(),
    }
    extra = {
        "kind": "depth",
        "input_size": list(network_size),
        "checkpoint": last.name,
        "train_config": _bundle_train_config(init_config, cfg),
        "adapt": {"config": config_to_dict(cfg), "summary": summary},
        "predict": {
            "plane": "reflection",
            "level": cfg.predict_level,
            "refine": "stereo",
            "fuse": "stereo",
        },
        "sources": [str(init_path)],
    }
    export_networks(out_dir / "model", networks, extra)
    io.write_json(out_dir / "summary.json", summary)
    return summary


def _statistics_only(
    cfg: AdaptConfig,
    out_dir: Path,
    nets: Mapping[str, torch.nn.Module],
    init_config: Mapping[str, Any],
    init_path: Path,
    photos: list,
    seg_photos: int | None,
    started: float,
) -> dict[str, Any]:
    """``adapt(..., statistics_only=True)``: the initial bundle with the segmentation's
    statistics from the photos; raises :class:`UserError` where they could not be taken."""
    from reflectdepth.training.export import export_networks

    if not cfg.seg_batchnorm:
        raise UserError("--statistics-only takes the segmentation's statistics: not with "
                        "seg_batchnorm=false")  # fmt: skip
    if not seg_photos:
        raise UserError(
            f"--statistics-only: {len(photos)} photos, fewer than seg_batchnorm_min_photos="
            f"{cfg.seg_batchnorm_min_photos} of them readable and at least the network's size"
        )
    summary = {
        "photos": len(photos),
        "statistics_only": True,
        "seg_batchnorm_photos": seg_photos,
        "init": str(init_path),
        "minutes": (time.monotonic() - started) / 60.0,
    }
    keep = {k: v for k, v in init_config.items()
            if k not in ("format", "version", "networks", "storage_dtype")}  # fmt: skip
    extra = {**keep, "adapt": {"config": config_to_dict(cfg), "summary": summary},
             "sources": [str(init_path)]}  # fmt: skip
    export_networks(out_dir / "model", nets, extra)
    io.write_json(out_dir / "summary.json", summary)
    return summary


__all__ = ["AdaptSystem", "PreparedDataset", "adapt"]
