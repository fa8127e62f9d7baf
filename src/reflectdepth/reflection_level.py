"""The depth *level* the reflection resolves: a plane sweep per image (beyond the paper).

Gradient descent on the reflection loss cannot move a depth map whose reflections land outside
the water: those pixels have no sample, cost the cap τ (or drop out of the mean) and carry no
gradient, so a network that starts at the wrong overall depth stays there
(docs/self_supervision_findings.md §11: after 4000 steps with the reflection plane only 15 %
of the dry pixels had a sample, against 52 % for the true depth, and near scenes were
predicted 3–4.5× too far). A global search has no such plateau. :func:`photometric_level`
warps the photo with each depth of a log grid as a constant, takes every non-water pixel's
best depth under the training's truncated cost, and returns the median (in log depth) of the
pixels that found a real match short of the far end: one robust number per image, the typical
depth of what the reflection sees. No labels are used — it is the training loss itself,
searched where gradients fail. With ``depth_level: photometric``,
:class:`~reflectdepth.training.depth.DepthSystem` rescales each predicted depth map to its
photo's level before the warp (:func:`level_factors`), so the network learns only the shape,
and :class:`~reflectdepth.predictor.Predictor` does the same at inference.

:func:`far_depth_cap` is the ``pe_cap: auto`` rule (the error of the no-parallax warp),
shared by the training and the sweep.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F

from reflectdepth import geometry, level_numpy, warp
from reflectdepth.constants import (  # noqa: F401 - re-exported
    AUTO_PE_CAP_FALLBACK,
    LEVEL_DOWNSCALE,
    LEVEL_HYPOTHESES,
    LEVEL_RANGE,
)
from reflectdepth.losses import photometric_error


def far_depth_cap(
    image: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    far_depth: float,
    loss: str = "passim+l1",
    alpha: float = 0.75,
    kernel: int = 5,
    gaussian: bool = False,
) -> torch.Tensor:
    """The "no correspondence" error level, detached -> 0-d tensor.

    The median photometric error, over the valid non-water pixels of all images, of the warp
    with every pixel at ``far_depth`` (sampled as if at infinity: the mirrored direction, no
    parallax); :data:`AUTO_PE_CAP_FALLBACK` when none is valid.

    Args:
        image: ``(B, 3, H, W)`` in [0, 1]; mask: ``(B, 1, H, W)`` water = 1.
        K: ``(B, 3, 3)`` pixels; R, t: ``(B, 3, 3)``, ``(B, 3)`` mirror pose ``T_virtual_real``.
        far_depth: depth units (the network's ``max_depth``).
        loss, alpha, kernel, gaussian: the photometric error (:func:`photometric_error`).
    """
    with torch.no_grad():
        keep = 1.0 - mask
        far = torch.full_like(image[:, :1], far_depth)
        warped, valid = warp.reflection_warp(image, far, K, R.detach(), t.detach(), mask)
        pe = photometric_error(image * keep, warped * keep, loss, alpha, kernel, gaussian)
        sel = (valid * keep) > 0.5
        if not bool(sel.any()):
            return image.new_tensor(AUTO_PE_CAP_FALLBACK)
        return pe[sel].median()


def level_grid(low: float, high: float, count: int) -> torch.Tensor:
    """``count`` log-spaced depths from ``low`` to ``high`` (depth units) -> ``(count,)``
    float32: :func:`reflectdepth.level_numpy.level_grid`'s grid, the one both sweeps use."""
    return torch.from_numpy(level_numpy.level_grid(low, high, count))


class Level(NamedTuple):
    """Result of :func:`photometric_level` for a batch of ``B`` images."""

    level: torch.Tensor  # (B,) depth units
    support: torch.Tensor  # (B, 1, h, w) bool, at the sweep's resolution: the pixels it used
    fallback: torch.Tensor  # (B,) bool: no supported pixel, the lowest mean cost was taken

    def supports(self) -> list[torch.Tensor | None]:
        """Per image its support map ``(1, h, w)``, ``None`` where the level fell back — the
        ``supports`` argument of :func:`level_factors`."""
        return [None if bool(f) else s for f, s in zip(self.fallback, self.support, strict=True)]


def sweep_options(config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Keyword arguments of :func:`photometric_level` from a depth training configuration:
    :func:`reflectdepth.level_numpy.sweep_options` (the keys it reads, the defaults it
    keeps), with the ``levels`` grid as a tensor."""
    options = level_numpy.sweep_options(config)
    options["levels"] = torch.from_numpy(options["levels"])
    return options


def photometric_level(
    image: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    levels: torch.Tensor,
    pe_cap: float | None = None,
    downscale: int = LEVEL_DOWNSCALE,
    loss: str = "passim+l1",
    alpha: float = 0.75,
    kernel: int = 5,
    gaussian: bool = False,
    occlusion: bool = True,
) -> Level:
    """Per image, the typical depth of the non-water pixels that the reflection resolves.

    A plane sweep through the mirror pose ``(R, t)``: each image is area-downscaled by
    ``downscale`` (intrinsics by :func:`~reflectdepth.geometry.scale_intrinsics`, the mask
    kept where more than half of a cell is water) and warped with every depth of ``levels``
    as a constant (with the z-buffer test when ``occlusion``). Each non-water pixel's cost
    per depth is the training's truncated error: ``min(pe, τ)`` with a sample, ``τ`` without
    (:func:`~reflectdepth.losses.photometric_term`), τ = ``pe_cap`` or, when ``None``,
    :func:`far_depth_cap` of that image at the largest level. A pixel *supports* the level
    when its best depth costs less than τ (a real match) and lies below half the largest
    level (the far end has no parallax left to resolve: sky and distant background win there
    whatever their depth). The level is the median, in log depth, of the supported pixels'
    best depths; with no supported pixel, the depth of the lowest mean cost (``fallback``).

    Args:
        image: ``(B, 3, H, W)`` in [0, 1]; mask: ``(B, 1, H, W)`` water = 1.
        K: ``(B, 3, 3)`` pixels; R, t: ``(B, 3, 3)``, ``(B, 3)`` (e.g. ``mirror_pose``).
        levels: ``(L,)`` increasing candidate depths, depth units (:func:`level_grid`).
        loss, alpha, kernel, gaussian: the photometric error (:func:`photometric_error`).

    Returns:
        :class:`Level` (no gradient).
    """
    if downscale < 1:
        raise ValueError(f"downscale must be >= 1, got {downscale}")
    with torch.no_grad():
        image, mask, K = image.float(), (mask > 0.5).float(), K.float()
        if downscale > 1:
            h, w = image.shape[-2] // downscale, image.shape[-1] // downscale
            sx, sy = w / image.shape[-1], h / image.shape[-2]
            image = F.interpolate(image, size=(h, w), mode="area")
            mask = (F.interpolate(mask, size=(h, w), mode="area") > 0.5).float()
            K = geometry.scale_intrinsics(K, sx, sy)
        levels = levels.to(image)
        n = len(levels)
        best = image.new_zeros(len(image))
        support = torch.zeros_like(mask, dtype=torch.bool)
        fallback = torch.zeros(len(image), dtype=torch.bool)
        for b in range(len(image)):
            img, m, Kb, Rb, tb = (x[b : b + 1] for x in (image, mask, K, R.float(), t.float()))
            keep = 1.0 - m
            cap = pe_cap
            if cap is None:
                cap = far_depth_cap(
                    img, m, Kb, Rb, tb, float(levels[-1]), loss, alpha, kernel, gaussian
                )
            cap = torch.as_tensor(cap, dtype=image.dtype)
            depth = levels[:, None, None, None].expand(n, 1, *img.shape[-2:]).contiguous()
            rep = [x.expand(n, *x.shape[1:]) for x in (img, Kb, Rb, tb, m)]
            warped, valid = warp.reflection_warp(
                rep[0], depth, rep[1], rep[2], rep[3], rep[4], occlusion=occlusion
            )
            pe = photometric_error(rep[0] * keep, warped * keep, loss, alpha, kernel, gaussian)
            cost = torch.where(valid > 0.5, torch.minimum(pe, cap), cap)[:, 0]  # (L, h, w)
            low, arg = cost.min(dim=0)
            winner = levels[arg]
            ok = (keep[0, 0] > 0.5) & (low < cap) & (winner < 0.5 * levels[-1])
            support[b, 0] = ok
            if bool(ok.any()):
                best[b] = winner[ok].log().median().exp()
            else:
                dry = keep[0, 0] > 0.5
                mean_cost = cost[:, dry].mean(dim=1) if bool(dry.any()) else cost.mean((1, 2))
                best[b], fallback[b] = levels[mean_cost.argmin()], True
    return Level(best, support, fallback)


def level_factors(
    depth: torch.Tensor,
    mask: torch.Tensor,
    level: torch.Tensor,
    supports: list[torch.Tensor | None],
    min_depth: float = 1e-3,
) -> torch.Tensor:
    """Per image, the factor that gives ``depth`` the photometric ``level`` -> ``(B,)``.

    ``exp(ln level − mean log depth)``, the mean over each image's non-water pixels that are
    in its ``support`` (:class:`Level`, nearest-upsampled to ``depth``'s size; ``None``: all
    non-water pixels). Differentiable in ``depth``: ``depth · factor`` is invariant to the
    scale of ``depth``.

    Args:
        depth: ``(B, 1, H, W)`` > 0; mask: ``(B, 1, H, W)`` water = 1.
        level: ``(B,)`` depth units; supports: ``B`` bool maps ``(1, h, w)`` or ``None``.
        min_depth: clamp before the log.
    """
    weights = 1.0 - (mask > 0.5).to(depth.dtype)
    rows = []
    for i, support in enumerate(supports):
        w = weights[i]
        if support is not None:
            up = F.interpolate(support[None].float(), size=depth.shape[-2:], mode="nearest")[0]
            if bool((w * up.to(w)).sum() > 0):
                w = w * up.to(w)
        rows.append(w)
    weights = torch.stack(rows)
    log_depth = depth.clamp_min(min_depth).log()
    mean_log = (log_depth * weights).sum((1, 2, 3)) / weights.sum((1, 2, 3)).clamp_min(1.0)
    return torch.exp(level.to(depth).log() - mean_log)
