"""The per-photo steps of :class:`~reflectdepth.predictor.Predictor` that are not its core
flow: input checks, the reflection's plane normal and its checks, the reflection's stereo
depth, the depth level (photometric or stereo), the stereo fusion, and test-time refinement.

:mod:`reflectdepth.predictor` calls them in order. They work on the batch's tensors; the input
batch and the refinement also read the predictor itself (its device, networks and config).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth import geometry
from reflectdepth.errors import UserError
from reflectdepth.intrinsics import default_intrinsics
from reflectdepth.predict_inputs import (  # noqa: F401 (load_image, check_heights: API here)
    as_uint8_image,
    check_heights,
    check_K,
    check_size,
    load_image,
)
from reflectdepth.predict_options import REFINE_LR, REFINE_STEREO_LR
from reflectdepth.prediction import Prediction

if TYPE_CHECKING:
    from reflectdepth.predictor import Predictor

PathLike = str | os.PathLike

# --------------------------------------------------------------------------------------------
# inputs


def image_to_uint8(image: torch.Tensor) -> np.ndarray:
    """Image ``(3, H, W)`` in [0, 1] (any device) → ``uint8 (H, W, 3)`` (exact for 8-bit
    files)."""
    arr = image.detach().permute(1, 2, 0).float().cpu().numpy() * 255.0
    return np.clip(np.rint(arr), 0, 255).astype(np.uint8)


def unit_normal(normal: Sequence[float]) -> torch.Tensor:
    n = torch.as_tensor(np.asarray(normal, dtype=np.float64).reshape(-1))
    if n.numel() != 3 or not torch.isfinite(n).all() or float(n.norm()) < 1e-9:
        raise UserError(f"plane normal must be 3 finite numbers, not all zero, got {normal!r}")
    return (n / n.norm()).float()


def batch_inputs(
    predictor: Predictor,
    rgbs: Sequence[np.ndarray],
    Ks: Sequence[np.ndarray | None] | None,
    masks: Sequence[np.ndarray | None] | None,
    where: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Batched input tensors at the input resolution: image ``(B, 3, H, W)`` in [0, 1],
    ``K`` ``(B, 3, 3)``, user mask ``(B, 1, H, W)`` (or ``None``)."""
    n = len(rgbs)
    if n == 0:
        raise UserError("no images to predict")
    h, w = rgbs[0].shape[:2]
    check_size(w, h, where)
    Ks = list(Ks) if Ks is not None else [None] * n
    masks = list(masks) if masks is not None else [None] * n
    if len(Ks) != n or len(masks) != n:
        raise ValueError("one K and one mask entry (or None) per image")
    K_list = [default_intrinsics(w, h) if K is None else check_K(K, where) for K in Ks]
    x = torch.from_numpy(np.stack(rgbs)).to(predictor.device).permute(0, 3, 1, 2).float() / 255.0
    K_t = torch.as_tensor(np.stack(K_list), dtype=torch.float64, device=predictor.device)
    if all(m is None for m in masks):
        if predictor.seg_net is None:
            raise UserError(
                f"{', '.join(predictor.source) or 'weights'}: no segmentation network; "
                "pass a water mask (--mask PATH)"
            )
        return x, K_t, None
    if any(m is None for m in masks):
        raise ValueError("give a mask for every image of a batch or for none")
    stacked = []
    for m in masks:
        m = np.asarray(m)
        if m.shape != (h, w):
            size = f"{m.shape[1]}x{m.shape[0]}" if m.ndim == 2 else str(m.shape)
            raise UserError(f"mask of size {size} does not match the image ({where}, {w}x{h})")
        stacked.append(m != 0)
    user = torch.from_numpy(np.stack(stacked)[:, None]).to(predictor.device).float()
    return x, K_t, user


def to_network_size(
    x: torch.Tensor, K: torch.Tensor, user_mask: torch.Tensor | None, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Images ``x`` (B, 3, H, W) in [0, 1] resized to the network ``size`` (W, H) (bilinear,
    antialiased, as training does), their ``K`` (B, 3, 3) with them and the user's mask
    (B, 1, H, W; nearest); unchanged at that size already."""
    h, w = x.shape[-2:]
    net_w, net_h = size
    if (net_w, net_h) == (w, h):
        return x, K, user_mask
    x_n = F.interpolate(
        x, size=(net_h, net_w), mode="bilinear", align_corners=False, antialias=True
    ).clamp(0.0, 1.0)
    K_n = geometry.scale_intrinsics(K, net_w / w, net_h / h)
    mask_n = None
    if user_mask is not None:
        mask_n = F.interpolate(user_mask, size=(net_h, net_w), mode="nearest-exact")
    return x_n, K_n, mask_n


# --------------------------------------------------------------------------------------------
# the plane normal


def network_checks(normal: torch.Tensor, mask: torch.Tensor, K: torch.Tensor) -> list[str]:
    """:attr:`Prediction.plane_checks` lines for the pose net's ``normal`` (3,) of a photo
    with water ``mask`` (H, W) and ``K`` (3, 3): its roll and horizon checks (it is used
    all the same: there is no better normal to fall back to)."""
    from reflectdepth.reflection_plane import check_plane_normal

    check = check_plane_normal(
        normal.double().cpu().numpy(), mask.cpu().numpy(), K.double().cpu().numpy()
    )
    return [f"network implausible: {r}" for r in check.reasons]


def reflection_normal(
    x: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    normal: torch.Tensor,
    i: int,
    prob: torch.Tensor | None = None,
) -> tuple[str, list[str], dict[str, Any] | None, int]:
    """Put the reflection estimate of image ``x`` (3, H, W; water ``mask`` (H, W), ``K``
    (3, 3)) in ``normal[i]`` when it passes the plausibility check against the mask and
    the pose net's ``normal[i]``. Returns which normal image ``i`` got (``"reflection"``
    or ``"network"``), the :attr:`Prediction.plane_checks` lines, the rejected
    estimate (:attr:`Prediction.rejected_normal`) and the water pixels added to ``mask``.
    With the water probability ``prob`` (H, W) given, a reflection normal also fills the
    missed water its seeds mark into ``mask``, in place
    (:func:`~reflectdepth.reflection_mask.fill_missed_water`)."""
    from reflectdepth.reflection_plane import choose_normal, estimate_plane_normal

    rgb = image_to_uint8(x)
    mask_np, K_np = mask.cpu().numpy(), K.double().cpu().numpy()
    candidates = None
    if prob is not None:
        from reflectdepth.reflection_mask import fill_candidates, fill_missed_water

        prob_np = prob.float().cpu().numpy()
        candidates = fill_candidates(mask_np, prob_np)
    estimate = estimate_plane_normal(rgb, mask_np, K_np, candidates=candidates)
    chosen, checks, rejected = choose_normal(
        estimate, mask_np, K_np, normal[i].double().cpu().numpy()
    )
    if chosen is None:
        return "network", checks, rejected, 0
    normal[i] = torch.from_numpy(chosen).to(normal)
    added = 0
    if prob is not None:
        filled, added = fill_missed_water(
            estimate, mask_np, prob_np, K_np, chosen, candidates=candidates
        )
        mask.copy_(torch.from_numpy(filled))
    return "reflection", [], None, added


# --------------------------------------------------------------------------------------------
# stereo, level and fusion


def stereo_maps(
    x: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    normal: torch.Tensor,
    distance: torch.Tensor,
    sources: Sequence[str],
) -> list[np.ndarray | None]:
    """The reflection's stereo depth (H, W; 0 = no match; in plane distances times
    ``distance``) of each image ``x`` (B, 3, H, W) with ``mask`` (B, 1, H, W) and ``K``,
    through the plane ``normal`` at ``distance``
    (:func:`~reflectdepth.mirror_stereo.mirror_stereo_depth`), where the normal came
    from the reflection or was given; ``None`` for the others."""
    from reflectdepth.mirror_stereo import mirror_stereo_depth

    maps: list[np.ndarray | None] = []
    for i, source in enumerate(sources):
        if source not in ("reflection", "given"):
            maps.append(None)
            continue
        maps.append(
            mirror_stereo_depth(
                image_to_uint8(x[i]), mask[i, 0].cpu().numpy(), K[i].double().cpu().numpy(),
                normal[i].double().cpu().numpy(), distance=float(distance[i]),
            ).depth
        )  # fmt: skip
    return maps


def shoreline_maps(
    mask: torch.Tensor, K: torch.Tensor, normal: torch.Tensor, distance: torch.Tensor
) -> list[np.ndarray]:
    """The plane's depth at each image's waterline (H, W; 0 elsewhere; in the unit of
    ``distance`` (B,)) from its ``mask`` (B, 1, H, W), ``K`` and ``normal`` (B, 3)
    (:func:`~reflectdepth.shoreline.shoreline_depth`)."""
    from reflectdepth.shoreline import shoreline_depth

    return [
        shoreline_depth(
            mask[i, 0].cpu().numpy().astype(bool),
            K[i].double().cpu().numpy(),
            normal[i].double().cpu().numpy(),
            float(distance[i]),
        )  # fmt: skip
        for i in range(mask.shape[0])
    ]


def with_shoreline(
    stereo: Sequence[np.ndarray | None], shore: Sequence[np.ndarray]
) -> list[np.ndarray | None]:
    """Each image's stereo depth with its shoreline depth where it has no match
    (:func:`reflectdepth.shoreline.with_shoreline`; ``None`` stays ``None``: the images whose
    normal is the pose net's have no stereo)."""
    from reflectdepth.shoreline import with_shoreline as joined

    return [
        None if found is None else joined(found, line)
        for found, line in zip(stereo, shore, strict=True)
    ]


def stereo_level_factors(
    depth_n: torch.Tensor,
    size: tuple[int, int],
    stereo: Sequence[np.ndarray | None],
    factors: torch.Tensor,
    levels: list[str],
    shore: Sequence[np.ndarray | None] | None = None,
) -> list[int]:
    """``level="stereo"``: put in ``factors[i]`` (B, 1, 1, 1) the factor that gives the
    network depth ``depth_n`` (B, 1, h, w; resized to ``size`` = (H, W)) the level of the
    image's stereo depth ``stereo[i]`` (H, W) where it has at least 50 matched pixels, and set
    ``levels[i] = "stereo"``; an image with a ``shore[i]`` depth (the waterline) of at least
    50 pixels takes that depth's level first (``"shoreline"``). Returns the other images'
    indices: they take the photometric level (``levels[i]`` set so)."""
    from reflectdepth.mirror_stereo import stereo_level_factor

    depth = F.interpolate(depth_n, size=size, mode="bilinear", align_corners=False)
    sweep = []
    for i, found in enumerate(stereo):
        factor, source = None, "stereo"
        depth_i = depth[i, 0].float().cpu().numpy()
        if shore is not None and shore[i] is not None:
            factor, source = stereo_level_factor(depth_i, shore[i]), "shoreline"
        if factor is None and found is not None:
            factor, source = stereo_level_factor(depth_i, found), "stereo"
        if factor is None:
            sweep.append(i)
            levels[i] = "photometric"
        else:
            factors[i] = factor
            levels[i] = source
    return sweep


def photometric_level_factors(
    x_n: torch.Tensor,
    mask_n: torch.Tensor,
    K_n: torch.Tensor,
    normal: torch.Tensor,
    distance: torch.Tensor,
    depth_n: torch.Tensor,
    config: Mapping[str, Any],
) -> torch.Tensor:
    """``level="photometric"``: per image the factor ``(B, 1, 1, 1)`` that gives the
    network depth ``depth_n`` (B, 1, h, w) its photo's photometric level through the plane
    ``normal`` (B, 3) at ``distance`` (B,), at network size, with the sweep the model was
    trained with (:func:`~reflectdepth.reflection_level.photometric_level`)."""
    from reflectdepth.reflection_level import level_factors, photometric_level, sweep_options

    R, t = geometry.mirror_pose(normal.float(), torch.ones_like(normal[:, 0]).float())
    train = config.get("train_config") or {}
    found = photometric_level(
        x_n.float(), mask_n.float(), K_n.float(), R, t, **sweep_options(train)
    )
    level = found.level * distance.float()
    factors = level_factors(depth_n.float(), mask_n.float(), level, found.supports())
    return factors[:, None, None, None].to(depth_n)


def level_factors(
    level: str,
    depth_n: torch.Tensor,
    x_n: torch.Tensor,
    K_n: torch.Tensor,
    mask: torch.Tensor,
    normal: torch.Tensor,
    distance: torch.Tensor,
    stereo: Sequence[np.ndarray | None],
    config: Mapping[str, Any],
    shore: Sequence[np.ndarray | None] | None = None,
) -> tuple[torch.Tensor, list[str]]:
    """The level step of ``level`` ``"stereo"`` or ``"photometric"``: per image the factor
    ``(B, 1, 1, 1)`` for the network depth ``depth_n`` (B, 1, h, w) and the level each image
    took. ``"stereo"`` takes the ``shore`` depth's level, else the stereo depth's, where
    :func:`stereo_level_factors` finds one, the photometric level
    (:func:`photometric_level_factors`, through ``normal`` (B, 3) at ``distance`` (B,), the
    input-size water ``mask`` (B, 1, H, W) area-resized to network size) elsewhere."""
    b = depth_n.shape[0]
    factors = torch.ones_like(depth_n[:, :1, :1, :1])
    levels = [level] * b
    sweep = list(range(b))  # the images that take the photometric level
    if level == "stereo":
        sweep = stereo_level_factors(
            depth_n, tuple(mask.shape[-2:]), stereo, factors, levels, shore
        )
    if sweep:
        mask_small = F.interpolate(mask.float(), size=x_n.shape[-2:], mode="area")
        factors[sweep] = photometric_level_factors(
            x_n[sweep], mask_small[sweep] > 0.5, K_n[sweep], normal[sweep], distance[sweep],
            depth_n[sweep], config,
        )  # fmt: skip
    return factors, levels


def apply_depth_slope(depth_n: torch.Tensor, mask_n: torch.Tensor, slope: float) -> torch.Tensor:
    """``depth_slope``: each image's network depth ``depth_n`` (B, 1, h, w) with its log depth
    scaled by ``slope`` about its median over the dry pixels (``mask_n`` (B, 1, h, w) < 0.5;
    :func:`~reflectdepth.depth_range.with_log_slope`, the NumPy code the torch-free predictor
    runs) -> a new tensor like ``depth_n``."""
    from reflectdepth.depth_range import with_log_slope

    out = torch.empty_like(depth_n)
    for i in range(depth_n.shape[0]):
        dry = mask_n[i, 0].float().cpu().numpy() < 0.5
        scaled = with_log_slope(depth_n[i, 0].float().cpu().numpy(), slope, where=dry)
        out[i, 0] = torch.from_numpy(scaled).to(depth_n)
    return out


def fuse_stereo(depth: torch.Tensor, stereo: Sequence[np.ndarray | None]) -> list[int]:
    """``fuse="stereo"``: correct ``depth`` (B, 1, H, W) in place towards each image's stereo
    depth ``stereo[i]`` (H, W; :func:`~reflectdepth.mirror_stereo.stereo_correction`).
    Returns the matched pixels per image (0 where there is no stereo)."""
    from reflectdepth.mirror_stereo import stereo_correction

    pixels = []
    for i, found in enumerate(stereo):
        if found is None or not (found > 0).any():
            pixels.append(0)
            continue
        corrected = stereo_correction(depth[i, 0].float().cpu().numpy(), found)
        depth[i, 0] = torch.from_numpy(corrected).to(depth)
        pixels.append(int((found > 0).sum()))
    return pixels


# --------------------------------------------------------------------------------------------
# test-time refinement


def _refine_config(predictor: Predictor) -> Any:
    """The training config of the depth model, set up for refinement on one image."""
    from reflectdepth.training.config import config_keys, load_config

    train = dict(predictor.config.get("train_config") or {})
    keys = set(config_keys("depth"))
    values = {k: v for k, v in train.items() if k in keys}
    depth_cfg = getattr(predictor.depth_net, "config", {})
    pose_cfg = getattr(predictor.pose_net, "config", {})
    values.update(
        supervision="self",
        pose_supervision="self",  # no GT plane at test time
        mask_source="gt",  # the mask is given in the batch (predicted or the user's)
        seg_weights=None,
        pretrained_path=None,
        width=depth_cfg.get("width", values.get("width", 64)),
        min_depth=depth_cfg.get("min_depth", values.get("min_depth", 0.1)),
        max_depth=depth_cfg.get("max_depth", values.get("max_depth", 100.0)),
        init_depth=None,
        init_weights=None,  # the networks are the predictor's (a training path may be gone)
        pose=pose_cfg.get("head", values.get("pose", "mirror")),
        pose_distance=pose_cfg.get("distance", values.get("pose_distance", "fixed")),
    )
    return load_config("depth", overrides=values)


def refine_stereo(
    predictor: Predictor,
    rgb: np.ndarray,
    first: Prediction,
    x_n: torch.Tensor,
    mask_n: torch.Tensor,
    steps: int,
    lr: float | None,
    progress: bool,
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """``refine="stereo"``: a copy of the depth net fine-tuned on one photo with the
    adaptation objective (:func:`~reflectdepth.training.adapt_objective.refine_depth_net`):
    the stereo depth of the photo ``rgb`` (H, W, 3) through the plane of its unrefined
    prediction ``first`` (none when that plane is the pose net's: a doubtful plane gives
    confidently wrong matches), at the network size of ``x_n`` / ``mask_n``."""
    from reflectdepth.mirror_stereo import mirror_stereo_depth
    from reflectdepth.training.adapt_data import stereo_to_network
    from reflectdepth.training.adapt_objective import refine_depth_net
    from reflectdepth.training.config import load_config

    net_h, net_w = x_n.shape[-2:]
    stereo = np.zeros((net_h, net_w), np.float32)
    if first.plane_source != "network":
        found = mirror_stereo_depth(rgb, first.mask, first.K, first.normal, distance=first.distance)
        stereo = stereo_to_network(found.depth, (net_w, net_h))
    stereo_t = torch.from_numpy(stereo)[None, None].to(x_n) * (1.0 - mask_n)
    adapt_cfg = dict((predictor.config.get("adapt") or {}).get("config") or {})
    keys = ("stereo_weight", "stereo_level_weight", "prior_weight", "smoothness")
    cfg = load_config("adapt", overrides={k: adapt_cfg[k] for k in keys if k in adapt_cfg})
    batch = {"image": x_n.clone(), "mask": mask_n, "stereo": stereo_t}
    lr = lr or REFINE_STEREO_LR
    try:
        net, info = refine_depth_net(predictor.depth_net, batch, cfg, steps, lr, progress)
    except FloatingPointError as exc:
        raise UserError(f"refinement diverged: {exc}; use a lower --refine-lr") from None
    info["stereo_pixels"] = int((stereo > 0).sum())
    return net, info


def keep_level(first: Prediction, refined: Prediction) -> float:
    """Rescale ``refined``'s dry depth (``mask`` false, depth > 0) in place so that its median
    equals that of ``first`` (the unrefined prediction of the same photo, taken to
    ``refined``'s unit): the refinement keeps the shape it learnt and the level the waterline
    or the stereo depth gave before it. The water (the plane's depth) is left;
    ``network_depth`` and ``level_factor`` follow. Returns the factor (1 without dry pixels
    in both)."""
    dry = ~refined.mask & (refined.depth > 0) & (first.depth > 0) & ~first.mask
    if not dry.any():
        return 1.0
    unit = refined.scale / first.scale  # first in refined's unit (metres with a camera height)
    factor = float(np.median(first.depth[dry]) * unit / np.median(refined.depth[dry]))
    land = ~refined.mask
    refined.depth[land] *= np.float32(factor)
    refined.network_depth *= np.float32(factor)
    refined.level_factor *= factor
    return factor


def refine_photometric(
    predictor: Predictor,
    x_n: torch.Tensor,
    K_n: torch.Tensor,
    mask_n: torch.Tensor,
    steps: int,
    lr: float | None,
    progress: bool,
) -> tuple[torch.nn.Module, torch.nn.Module, dict[str, Any]]:
    """Copies of the depth and pose nets fine-tuned on one image (paper Algorithm 1).

    The image ``x_n`` (1, 3, h, w) in [0, 1], its ``K_n`` (1, 3, 3) and water mask ``mask_n``
    (1, 1, h, w) are at network size. The loss is the training loss
    (:class:`~reflectdepth.training.objective.DepthObjective`, without Lightning); Adam steps
    the depth copy at ``lr`` (default :data:`~reflectdepth.predict_options.REFINE_LR`), SGD
    the pose copy with the model's ``pose_lr`` and ``pose_momentum``. The copies stay in eval
    mode: BatchNorm keeps its training statistics (one image gives poor batch statistics) and
    the refined function is exactly the one used for the final prediction. Returns ``(depth
    net, pose net, {"loss_first", "loss_last", "lr"})``.
    """
    from reflectdepth.training.adapt_objective import step_range
    from reflectdepth.training.objective import DepthObjective

    cfg = _refine_config(predictor)
    objective = DepthObjective(cfg)
    depth_net = copy.deepcopy(predictor.depth_net).to(predictor.device).eval()
    pose_net = copy.deepcopy(predictor.pose_net).to(predictor.device).eval()
    lr = lr or REFINE_LR
    depth_opt = torch.optim.Adam(depth_net.parameters(), lr=lr, foreach=True)
    pose_opt = torch.optim.SGD(
        pose_net.parameters(), lr=cfg.pose_lr, momentum=cfg.pose_momentum, foreach=True
    )
    batch = {"image": x_n.clone(), "K": K_n.clone(), "mask": mask_n.clone()}
    losses: list[float] = []
    with torch.inference_mode(False), torch.enable_grad():
        for step in step_range(steps, progress):
            try:
                loss = objective(depth_net, pose_net, batch, step=step)["loss"]
            except FloatingPointError as exc:
                raise UserError(f"refinement diverged at step {step}: {exc}") from None
            if not bool(torch.isfinite(loss)):
                raise UserError(
                    f"refinement diverged at step {step} (loss {loss.item()}); "
                    "use fewer steps or a lower learning rate"
                )
            depth_opt.zero_grad(set_to_none=True)
            pose_opt.zero_grad(set_to_none=True)
            loss.backward()
            depth_opt.step()
            pose_opt.step()
            losses.append(float(loss.detach()))
    info = {"loss_first": losses[0], "loss_last": losses[-1], "lr": lr}
    return depth_net.eval(), pose_net.eval(), info
