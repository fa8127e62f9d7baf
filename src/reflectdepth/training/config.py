"""Training configurations: flat dataclasses with defaults, a YAML file, then ``key=value``.

``load_config(kind, path, overrides)`` resolves a run's configuration in three layers —
the dataclass defaults, the YAML file (a flat mapping of the same keys), and overrides
(``{"key": value}`` or ``["key=value", ...]`` whose values are parsed as YAML, so
``lr=1e-4`` is a float, ``gaussian=true`` a bool and ``size=[256,128]`` a list). Unknown
keys and bad values raise :class:`~reflectdepth.errors.UserError` listing the valid keys.
Keys are flat so the same names work in YAML and on the command line (``--loss``,
``--kernel``, ``--pose`` of ``train-depth`` are the keys ``loss``, ``kernel``, ``pose``).
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

import yaml

from reflectdepth.errors import UserError
from reflectdepth.reflection_level import LEVEL_DOWNSCALE, LEVEL_HYPOTHESES, LEVEL_RANGE

LOSS_VARIANTS = ("passim+l1", "ssim+l1", "l1")
POSE_HEADS = ("free", "mirror")
#: The depth levels a Predictor offers (reflectdepth.predict_options.LEVEL_SOURCES).
PREDICT_LEVELS = ("network", "photometric", "stereo")
#: ``AdaptConfig.shoreline_targets``: which photos' stereo targets take their waterline.
SHORELINE_TARGETS = ("none", "reflection", "all")
CHOICES: dict[str, tuple[str, ...]] = {
    "loss": LOSS_VARIANTS,
    "pose": POSE_HEADS,
    "pose_distance": ("fixed", "learned"),
    "depth_input": ("real", "image"),
    "mask_source": ("gt", "predicted"),
    "supervision": ("self", "gt"),
    "pose_supervision": ("self", "gt"),
    "pose_optimizer": ("sgd", "adam"),
    "pose_source": ("network", "reflection"),
    "depth_level": ("network", "photometric"),
    "up_mode": ("bilinear", "transpose"),
    "crop": (None, "center", "random"),
}


@dataclasses.dataclass
class CommonConfig:
    """Keys shared by both trainings: data, trainer, optimiser of the U-Net."""

    # data
    size: list[int] | None = None  # [W, H] network input size; None = native image size
    batch_size: int = 4
    num_workers: int = 0
    train_split: str = "train"
    val_split: str = "test"
    # > 0: validate on this many training-split samples (held out of training), not val_split
    val_holdout: int = 0
    crop: str | None = None  # None (resize to size), "center" or "random" (training only)
    hflip: float = 0.0  # probability of a left-right flip of training samples
    # probability of a colour/tone/blur/noise/JPEG variant as the networks' training input
    # (reflectdepth.data.augment; the photometric loss keeps the clean image)
    photometric_aug: float = 0.0
    # network
    width: int = 64
    up_mode: str = "bilinear"
    # optimiser (Adam on the U-Net)
    lr: float = 1e-4
    weight_decay: float = 0.0
    lr_step_epochs: int = 0  # StepLR period in epochs; 0 = constant learning rate
    lr_gamma: float = 0.1
    # trainer
    max_epochs: int = 20
    max_steps: int = -1  # > 0 stops after that many batches (optimisation steps)
    accelerator: str = "auto"
    devices: Any = "auto"  # "auto", an int or a list of device ids
    num_nodes: int = 1
    strategy: str = "auto"
    precision: str = "auto"  # "auto": 32-true on CPU, bf16-mixed (or 16-mixed) on GPU
    seed: int = 0
    deterministic: bool = False
    log_every_n_steps: int = 10
    checkpoint_every_n_steps: int = 200  # last.ckpt refresh period; 0 = epoch ends only
    num_sanity_val_steps: int = 2
    check_val_every_n_epoch: int | None = 1  # None: validate every val_check_interval batches
    # fraction of an epoch (float) or a number of batches (int), as in Lightning
    val_check_interval: int | float = 1.0
    limit_train_batches: int | float = 1.0
    limit_val_batches: int | float = 1.0
    num_log_images: int = 4  # example images per validation epoch (TensorBoard only)
    progress_bar: bool = True
    tensorboard: bool = True

    def validate(self) -> None:
        """Raise :class:`UserError` for values no run can use."""
        for key, choices in CHOICES.items():
            if hasattr(self, key) and getattr(self, key) not in choices:
                raise UserError(f"config {key}={getattr(self, key)!r}: expected one of {choices}")
        if self.size is not None:
            if len(self.size) != 2 or any(int(v) < 1 for v in self.size):
                raise UserError(f"config size={self.size}: expected [W, H] with positive ints")
        positive = ("batch_size", "width", "num_nodes", "log_every_n_steps")
        for key in positive:
            if getattr(self, key) < 1:
                raise UserError(f"config {key}={getattr(self, key)}: must be >= 1")
        for key in ("hflip", "photometric_aug"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise UserError(
                    f"config {key}={getattr(self, key)}: must be a probability in [0, 1]"
                )
        if self.val_holdout < 0:
            raise UserError(f"config val_holdout={self.val_holdout}: must be >= 0")
        if not self.lr > 0:
            raise UserError(f"config lr={self.lr}: must be > 0")
        if self.max_epochs < 1 and self.max_steps < 1:
            raise UserError("config: one of max_epochs or max_steps must be positive")
        self._validate_trainer()

    def _validate_trainer(self) -> None:
        """The trainer keys' combinations Lightning rejects (at ``Trainer(...)`` or, knowable
        from the config alone, at ``fit``), as one-line errors that say what to set."""
        if self.max_steps < -1:
            raise UserError(f"config max_steps={self.max_steps}: set -1 (no limit) or >= 0")
        if self.num_sanity_val_steps < -1:
            raise UserError(
                f"config num_sanity_val_steps={self.num_sanity_val_steps}: set -1 (all), 0 "
                "(none) or a number of batches"
            )
        if self.checkpoint_every_n_steps < 0:
            raise UserError(
                f"config checkpoint_every_n_steps={self.checkpoint_every_n_steps}: set 0 "
                "(epoch ends only) or a number of steps"
            )
        every = self.check_val_every_n_epoch
        if every is not None and every < 1:
            # Lightning takes 0 and divides by it at the first epoch end.
            raise UserError(
                f"config check_val_every_n_epoch={every}: set an int >= 1, or null to "
                "validate every val_check_interval training batches"
            )
        for key in ("val_check_interval", "limit_train_batches", "limit_val_batches"):
            _check_batches(key, getattr(self, key))
        interval = _batches(self.val_check_interval)
        if interval == 0 and isinstance(interval, int):
            raise UserError(
                "config val_check_interval=0: set a number of batches >= 1 or a fraction of "
                "an epoch in (0.0, 1.0]"
            )
        if every is None and isinstance(self.val_check_interval, float):
            raise UserError(
                f"config val_check_interval={self.val_check_interval} with "
                "check_val_every_n_epoch=null: set val_check_interval to a number of training "
                "batches (an int, e.g. 500) or check_val_every_n_epoch to an int (e.g. 1)"
            )
        train_batches = _batches(self.limit_train_batches)
        if (
            every is not None
            and isinstance(interval, int)
            and isinstance(train_batches, int)
            and 0 < train_batches < interval
            and _batches(self.limit_val_batches) > 0
        ):
            raise UserError(
                f"config val_check_interval={interval} > limit_train_batches={train_batches} "
                f"(batches per epoch) with check_val_every_n_epoch={every}: lower "
                "val_check_interval, or set check_val_every_n_epoch=null to count batches "
                "across epochs"
            )


def _batches(value: int | float) -> int | float:
    """A batch limit as Lightning reads it: a float > 1 with no fraction is a count (an int)."""
    if isinstance(value, float) and value > 1 and value.is_integer():
        return int(value)
    return value


def _check_batches(key: str, value: int | float) -> None:
    """Lightning's rule for ``val_check_interval`` and ``limit_*_batches``."""
    if not (0 <= value <= 1 or isinstance(_batches(value), int) and value > 1):
        raise UserError(
            f"config {key}={value}: set a fraction in [0.0, 1.0] or a number of batches (int)"
        )


@dataclasses.dataclass
class SegConfig(CommonConfig):
    """Water segmentation (Dice loss, Adam)."""

    dice_eps: float = 1.0
    threshold: float = 0.5  # probability above which a pixel is water (metrics, masks)
    # start from an exported model's segmentation network (fine-tuning), e.g. the shipped
    # src/reflectdepth/weights/default.safetensors
    init_weights: str | None = None


@dataclasses.dataclass
class DepthConfig(CommonConfig):
    """Self-supervised reflection depth (DepthNet + PoseNet), or GT-supervised reference."""

    supervision: str = "self"  # "self" (photometric, paper) or "gt" (SILog on GT depth)
    # photometric loss
    loss: str = "passim+l1"
    alpha: float = 0.75
    kernel: int = 5
    gaussian: bool = False
    smoothness: float = 1e-3  # weight of the edge-aware smoothness; 0 switches it off
    # truncated photometric loss: per non-water pixel min(pe, pe_cap), pe_cap where the warp has
    # no sample, mean over ALL non-water pixels; None = mean over valid pixels (paper);
    # "auto" = per batch the median pe of the far-depth (no-parallax) warp
    pe_cap: float | str | None = None
    multiscale: bool = False  # photometric loss at 4 decoder scales, up-sampled to full size
    # beyond the paper: drop the pixels whose mirror image the predicted depth itself hides in
    # the reflection (z-buffer, geometry.reflection_visibility); pair it with pe_cap, which
    # charges dropped pixels the cap, so that hiding pixels is not free
    occlusion: bool = False
    silog_lambda: float = 0.85  # supervision=gt: variance weight of the scale-invariant log loss
    # depth network
    min_depth: float = 0.1
    max_depth: float = 100.0
    init_depth: float | None = 20.0  # initial prediction (camera heights); None = sigmoid midpoint
    depth_input: str = "real"  # "real" (I_real, water zeroed) or "image" (the whole photo)
    # pose network
    pose: str = "mirror"
    pose_distance: str = "fixed"
    pose_max_angle_deg: float = 30.0
    pose_output_scale: float = 0.1  # SGD pose steps scale as pose_lr * pose_output_scale**2
    pretrained_path: str | None = None  # local torchvision resnet18 ImageNet state dict
    pose_lr: float = 1e-3  # SGD
    pose_momentum: float = 0.9
    pose_optimizer: str = "sgd"  # "sgd" (paper) or "adam" (the GT-supervised pose)
    # "self": the pose learns from the photometric loss only (with supervision=gt: no PoseNet,
    # validation completes water with the oracle GT plane); "gt": the PoseNet also regresses the
    # GT plane (chord ||n - n_gt|| + |ln d|, weight pose_weight) - synthetic supervision
    pose_supervision: str = "self"
    pose_weight: float = 1.0
    # the warp's mirror pose: "network" (the PoseNet, the paper) or "reflection" (each image's
    # plane normal from its reflection's epipole, reflectdepth.reflection_plane, at unit
    # distance; no labels, no gradient; the PoseNet's where too few matches agree). Models
    # trained so predict with the reflection plane by default.
    pose_source: str = "network"
    # beyond the paper, with pose_source=reflection: "photometric" rescales each predicted depth
    # map (training and inference) so that its mean log depth over the pixels supporting the
    # photo's photometric level c equals ln c - the median best depth of the matched non-water
    # pixels of a plane sweep over level_hypotheses log-spaced depths in level_range (camera
    # heights) at 1/level_downscale resolution (reflectdepth.reflection_level; no labels,
    # cached per image); "network": the network's own level (the paper)
    depth_level: str = "network"
    level_range: list[float] = dataclasses.field(default_factory=lambda: list(LEVEL_RANGE))
    level_hypotheses: int = LEVEL_HYPOTHESES
    level_downscale: int = LEVEL_DOWNSCALE
    # water mask used for training
    mask_source: str = "gt"  # "gt" or "predicted" (frozen segmentation net, seg_weights)
    seg_weights: str | None = None
    # start from an exported model's DepthNet (and PoseNet when it has one), e.g. the shipped
    # src/reflectdepth/weights/default.safetensors or RUN/model.safetensors: fine-tuning
    init_weights: str | None = None
    seg_threshold: float = 0.5
    # evaluation
    max_eval_depth: float = 120.0  # metres; GT beyond is invalid (paper)

    def validate(self) -> None:
        super().validate()
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise UserError(f"config kernel={self.kernel}: must be a positive odd integer")
        if not 0.0 <= self.alpha <= 1.0:
            raise UserError(f"config alpha={self.alpha}: must be in [0, 1]")
        if isinstance(self.pe_cap, str) and self.pe_cap != "auto":
            raise UserError(f"config pe_cap={self.pe_cap!r}: expected a number > 0, auto or null")
        if isinstance(self.pe_cap, float) and not self.pe_cap > 0:
            raise UserError(f"config pe_cap={self.pe_cap}: must be > 0")
        if self.smoothness < 0:
            raise UserError(f"config smoothness={self.smoothness}: must be >= 0")
        if not 0.0 < self.min_depth < self.max_depth:
            raise UserError(
                f"config min_depth={self.min_depth}, max_depth={self.max_depth}: need 0 < min < max"
            )
        if self.init_depth is not None and not self.min_depth < self.init_depth < self.max_depth:
            raise UserError(f"config init_depth={self.init_depth}: must lie in (min, max)_depth")
        if not self.pose_lr > 0:
            raise UserError(f"config pose_lr={self.pose_lr}: must be > 0")
        if self.pose_source == "reflection" and self.supervision != "self":
            raise UserError("config pose_source=reflection is for supervision=self")
        if self.depth_level == "photometric" and self.pose_source != "reflection":
            raise UserError(
                "config depth_level=photometric needs pose_source=reflection (the level is "
                "searched through a fixed pose, once per image)"
            )
        low, high = (list(self.level_range) + [0.0, 0.0])[:2]
        if len(self.level_range) != 2 or not 0 < low < high < math.inf:
            raise UserError(
                f"config level_range={self.level_range}: expected [low, high] with 0 < low < high"
            )
        if self.level_hypotheses < 2 or self.level_downscale < 1:
            raise UserError(
                f"config level_hypotheses={self.level_hypotheses}, level_downscale="
                f"{self.level_downscale}: need >= 2 and >= 1"
            )
        if self.mask_source == "predicted" and not self.seg_weights:
            raise UserError("config mask_source=predicted needs seg_weights=PATH (seg.safetensors)")


@dataclasses.dataclass
class AdaptConfig(CommonConfig):
    """``reflectdepth adapt``: self-supervised adaptation of a trained model to unlabeled
    photos (:mod:`reflectdepth.training.adapt`). The depth network learns from each photo's
    reflection stereo depth (its shape and level) while a distillation term keeps the initial
    model's shape where the reflection shows nothing. Network keys (``width``...) come from
    the initial model; ``size`` ``None`` = the initial model's input size."""

    init_weights: str | None = None  # the model to adapt; None = the shipped default
    stereo: bool = True  # reflection stereo depth of the dry pixels as sparse targets
    stereo_weight: float = 1.0
    stereo_level_weight: float = 0.15  # pull of the stereo's level (camera heights) vs shape
    stereo_uniqueness: int = 20  # SGBM uniqueness ratio (chosen on synthetic scenes)
    stereo_max_depth: float = 50.0  # camera heights; farther matches are dropped
    stereo_mode: str | None = None  # SGBM mode (mirror_stereo.SGBM_MODES); None = SGBM_MODE
    # keep the initial model's shape (scale-free log L1). 0.5 fits the held-out photos'
    # matched pixels better, but those are all the check sees; it costs the rest of the
    # dry region (findings §24), so 1 stays
    prior_weight: float = 1.0
    # the depth range the prior term keeps: its log depth scaled about its median by this
    # slope; None = the photos' own (the median of each photo's stereo depth slope against
    # the prior's: reflectdepth.depth_range, findings §16), 1 = the prior's range
    prior_slope: float | None = None
    # with the folder's slope (prior_slope null): each photo's prior takes the folder slope
    # moved this fraction of the way to the photo's own stereo slope (0 = the folder's)
    prior_slope_photo: float = 0.0
    # the prior's dry depth below the horizon limited to the water plane's (a dry surface
    # lies before the water along its ray; reflectdepth.shoreline.plane_bound), each photo
    # levelled by its stereo depth first; photos without a reflection plane and stereo keep
    # theirs. The held-out waterline's shape gains (0.075 -> 0.061 AbsRel), but the far
    # land's level beside the water is lost on photos we did not make (findings §26 (b)):
    # false stays
    prior_bound: bool = False
    # the pose net learns each photo's reflection normal (where it has one), so that its
    # normal, the fallback where the reflection finds no plane, fits the user's photos;
    # 0 = keep the initial pose net
    plane_weight: float = 1.0
    plane_lr: float | None = None  # the pose net's learning rate (None = lr)
    # the pose net's term on every plane_every-th step only (its ResNet18 forward and
    # backward is ~0.7 s of a step's ~1.1 s on two cores): more depth steps in the budget,
    # which did not pay on the pool (findings §19 (a)), so 1 = every step
    plane_every: int = 1
    # re-estimate the segmentation net's BatchNorm statistics on the photos before they are
    # prepared (AdaBN, reflectdepth.training.adapt_batchnorm): the masks adapt learns from and the
    # bundle's segmentation use them; false = the initial segmentation net unchanged
    seg_batchnorm: bool = True
    # fewer usable photos keep the initial statistics: on our scenes (statistics from random
    # subsets of a folder, segmentation F1 on other scenes, 98.09 % with the shipped ones)
    # 2 photos cost 0.6 points, 4-8 photos 0.2, 16 or more nothing (findings §17)
    seg_batchnorm_min_photos: int = 16
    # then self-train the segmentation on the photos' confident pixels, half of each batch of
    # 8 our generator's labelled scenes (reflectdepth.training.adapt_segmentation; findings
    # §28): steps (0 = AdaBN only), Adam's learning rate, the generator's scenes. Chosen by a
    # rule on our scenes (own-domain F1 -0.03 at lr 3e-5; -0.14 at 1e-4) and the pool's
    # held-out photos without labels (their filled water called water 2.4 -> 88 %); ~7 min.
    # Only where the statistics were taken (seg_batchnorm, enough photos): they are its teacher's
    seg_self_train_steps: int = 300
    seg_self_train_lr: float = 3e-5
    seg_source_scenes: int = 400
    # the initial model's test-time augmentation while the photos are prepared (their prior
    # depth): "none" (one pass; what the recipe was chosen with) or "flip" (the flip average
    # that predict uses since session 18, findings §20 (c))
    prepare_tta: str = "none"
    # the stereo term's targets also take the plane's depth at each photo's waterline
    # (reflectdepth.shoreline; findings §23): "none", "reflection" (the photos whose plane is
    # the reflection's) or "all" (the pose net's planes too)
    shoreline_targets: str = "none"
    # the bundle's depth and pose nets are the exponential moving average of their weights
    # (and BatchNorm statistics) over the steps, with this decay per step (Lightning's
    # EMAWeightAveraging; ~1 / (1 - decay) steps in its memory); 0 = the last step's weights,
    # which stays: 0.99 moved the pool's held-out level AbsRel by 0.0001 (findings §29 (a))
    ema_decay: float = 0.0
    smoothness: float = 1e-3
    min_water_fraction: float = 0.01  # photos with less predicted water are skipped
    # wall-clock budget of the whole command (prepare, segmentation, depth); 25 until the
    # segmentation's self-training (~7 min on two cores) joined it
    max_minutes: float = 30.0
    # the bundle's default --level: "stereo" (the median of each photo's reflection stereo
    # depth; on our own scenes better than the photometric level: findings §12),
    # "photometric" (a plane sweep of its reflection, findings §11) or "network"
    predict_level: str = "stereo"
    # CommonConfig defaults for this job
    batch_size: int = 4
    lr: float = 3e-5
    max_epochs: int = 1000
    max_steps: int = 1500
    hflip: float = 0.5
    photometric_aug: float = 0.5
    checkpoint_every_n_steps: int = 100
    log_every_n_steps: int = 10
    num_sanity_val_steps: int = 0
    limit_val_batches: int | float = 0
    tensorboard: bool = False

    def validate(self) -> None:
        super().validate()
        for key in (
            "stereo_weight",
            "stereo_level_weight",
            "prior_weight",
            "plane_weight",
            "smoothness",
        ):
            if not getattr(self, key) >= 0:
                raise UserError(f"config {key}={getattr(self, key)}: must be >= 0")
        if not 0.0 <= self.ema_decay < 1.0:
            raise UserError(f"config ema_decay={self.ema_decay}: must be in [0, 1) (0 = off)")
        if self.seg_batchnorm_min_photos < 2:
            raise UserError(
                f"config seg_batchnorm_min_photos={self.seg_batchnorm_min_photos}: must be >= 2"
            )
        if not self.max_minutes > 0:
            raise UserError(f"config max_minutes={self.max_minutes}: must be > 0")
        if self.seg_self_train_steps < 0:
            raise UserError(
                f"config seg_self_train_steps={self.seg_self_train_steps}: must be >= 0"
            )
        if self.seg_self_train_steps > 0 and not self.seg_self_train_lr > 0:
            raise UserError(f"config seg_self_train_lr={self.seg_self_train_lr}: must be > 0")
        if self.seg_self_train_steps > 0 and self.seg_source_scenes < 1:
            raise UserError(
                f"config seg_source_scenes={self.seg_source_scenes}: must be >= 1 (half of "
                "each self-training batch is our generator's labelled scenes)"
            )
        if self.prepare_tta not in ("none", "flip"):
            raise UserError(f"config prepare_tta={self.prepare_tta!r}: must be none or flip")
        if self.shoreline_targets not in SHORELINE_TARGETS:
            raise UserError(
                f"config shoreline_targets={self.shoreline_targets!r}: must be one of "
                f"{', '.join(SHORELINE_TARGETS)}"
            )
        if self.prior_slope is not None and not self.prior_slope > 0:
            raise UserError(f"config prior_slope={self.prior_slope}: must be > 0 (or null)")
        if not 0.0 <= self.prior_slope_photo <= 1.0:
            raise UserError(f"config prior_slope_photo={self.prior_slope_photo}: must be in [0, 1]")
        if self.plane_every < 1:
            raise UserError(f"config plane_every={self.plane_every}: must be >= 1")
        if self.plane_lr is not None and not self.plane_lr > 0:
            raise UserError(f"config plane_lr={self.plane_lr}: must be > 0 (or null = lr)")
        if not 0.0 <= self.min_water_fraction < 1.0:
            raise UserError(
                f"config min_water_fraction={self.min_water_fraction}: must be in [0, 1)"
            )
        from reflectdepth.mirror_stereo import SGBM_MODES

        if self.stereo_mode is not None and self.stereo_mode not in SGBM_MODES:
            raise UserError(
                f"config stereo_mode={self.stereo_mode!r}: expected one of {sorted(SGBM_MODES)}"
            )
        if not self.stereo_max_depth > 1:
            raise UserError(f"config stereo_max_depth={self.stereo_max_depth}: must be > 1")
        if self.predict_level not in PREDICT_LEVELS:
            raise UserError(
                f"config predict_level={self.predict_level!r}: expected one of {PREDICT_LEVELS}"
            )


CONFIGS: dict[str, type[CommonConfig]] = {
    "segmentation": SegConfig,
    "depth": DepthConfig,
    "adapt": AdaptConfig,
}


def config_keys(kind: str) -> list[str]:
    """The valid keys of the ``kind`` config (``"segmentation"`` or ``"depth"``)."""
    return [f.name for f in dataclasses.fields(CONFIGS[kind])]


def parse_overrides(overrides: Mapping[str, Any] | Iterable[str] | None) -> dict[str, Any]:
    """``{"k": v}`` or ``["k=v", ...]`` → dict; values of strings are parsed as YAML."""
    if overrides is None:
        return {}
    if isinstance(overrides, Mapping):
        return dict(overrides)
    if isinstance(overrides, str):
        overrides = [overrides]
    out: dict[str, Any] = {}
    for item in overrides:
        key, sep, text = str(item).partition("=")
        if not sep or not key.strip():
            raise UserError(f"override {item!r}: expected key=value")
        try:
            out[key.strip()] = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as exc:
            raise UserError(f"override {item!r}: value is not valid YAML ({exc})") from None
    return out


def _union_members(hint: Any) -> tuple[Any, ...]:
    """The members of ``X | Y`` / ``Optional[X]``, or ``()`` for other hints."""
    return get_args(hint) if get_origin(hint) in (Union, types.UnionType) else ()


def _is_type(value: Any, hint: Any) -> bool:
    if hint is Any:
        return True
    if _union_members(hint):
        return any(_is_type(value, h) for h in _union_members(hint))
    if hint is type(None):
        return value is None
    if get_origin(hint) is list:
        (item,) = get_args(hint)
        return isinstance(value, list) and all(_is_type(v, item) for v in value)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Normalise friendly spellings, then type-check ``value`` against ``hint``."""
    if key == "size" and isinstance(value, str):
        try:
            value = [int(v) for v in value.lower().split("x")]
        except ValueError:
            raise UserError(f"config size={value!r}: expected WxH or [W, H]") from None
    if key == "precision" and isinstance(value, int):
        value = str(value)
    takes_float = hint is float or float in _union_members(hint)
    if takes_float and isinstance(value, str):
        # YAML 1.1 reads "1e-4" (no dot) as a string; accept it as the number it means.
        try:
            value = float(value)
        except ValueError:
            pass
    if not _is_type(value, hint):
        name = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
        raise UserError(f"config {key}={value!r}: expected {name}")
    keeps_int = hint is int or int in _union_members(hint)
    if takes_float and not keeps_int and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, float) and math.isnan(value):
        raise UserError(f"config {key}: NaN is not a valid value")
    return value


def load_config(
    kind: str,
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
) -> CommonConfig:
    """Resolve a ``kind`` (``"segmentation"`` / ``"depth"``) config: defaults ← YAML ← overrides."""
    if kind not in CONFIGS:
        raise ValueError(f"unknown config kind {kind!r}; valid: {', '.join(CONFIGS)}")
    cls = CONFIGS[kind]
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise UserError(f"config file not found: {path}")
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise UserError(f"config file {path} is not valid YAML: {exc}") from None
        if not isinstance(loaded, dict):
            raise UserError(f"config file {path}: expected a mapping of key: value")
        values.update(_checked_keys(kind, loaded, str(path)))
    values.update(_checked_keys(kind, parse_overrides(overrides), "overrides"))
    hints = get_type_hints(cls)
    config = cls(**{k: _coerce(k, v, hints[k]) for k, v in values.items()})
    config.validate()
    return config


def _checked_keys(kind: str, values: Mapping[str, Any], where: str) -> dict[str, Any]:
    valid = config_keys(kind)
    unknown = sorted(set(values) - set(valid))
    if unknown:
        raise UserError(
            f"{where}: unknown {kind} config key(s) {', '.join(unknown)}; "
            f"valid keys: {', '.join(valid)}"
        )
    return dict(values)


def config_to_dict(config: CommonConfig) -> dict[str, Any]:
    """The config as a plain dict (YAML/JSON-serialisable)."""
    return dataclasses.asdict(config)


def write_config(config: CommonConfig, path: str | Path) -> Path:
    """Write the resolved config as YAML (atomically), with the keys in declaration order."""
    from reflectdepth.io import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
    return path
