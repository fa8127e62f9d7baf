"""The adaptation objective, free of Lightning: training, test-time refinement and tests call it.

Per image, on the dry pixels ``P`` (``mask = 0``), with depths in camera heights::

    L = w_s · L_stereo + w_p · L_prior + w_e · smoothness
    L_stereo = mean_{P∩S} |g − med g| + w_l · |med g|,   g = ln D − ln D_stereo
    L_prior  = mean_P |h − med h|,                        h = ln D − ln D_prior

``D_stereo`` is the reflection's stereo depth (:mod:`reflectdepth.mirror_stereo`, 0 = no
match), ``D_prior`` the initial model's depth. The median-centred L1 in log depth compares
shapes (stereo mismatches and prior errors cost linearly); ``w_l`` lets the stereo pull the
level too.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import torch

from reflectdepth.losses import edge_aware_smoothness
from reflectdepth.training.config import AdaptConfig


def median_log_l1(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, level_weight: float = 0.0
) -> torch.Tensor:
    """Robust log-depth loss, per image then averaged over images with valid pixels -> scalar.

    ``g = ln pred − ln target`` on ``valid`` (B, 1, H, W) pixels; per image
    ``mean |g − median g| + level_weight · |median g|``: the first term compares shapes (it
    does not depend on a common scale), the second pulls the level. 0 (attached to the graph)
    when no image has a valid pixel.
    """
    losses = []
    for i in range(pred.shape[0]):
        sel = valid[i].bool()
        if not bool(sel.any()):
            continue
        g = pred[i][sel].clamp_min(1e-6).log() - target[i][sel].clamp_min(1e-6).log()
        med = g.detach().median()
        term = (g - med).abs().mean()
        if level_weight > 0:
            term = term + level_weight * (g.median()).abs()
        losses.append(term)
    return torch.stack(losses).mean() if losses else (pred * 0.0).sum()


def adaptation_terms(
    depth_net: torch.nn.Module, batch: Mapping[str, torch.Tensor], cfg: AdaptConfig
) -> dict[str, torch.Tensor]:
    """The adaptation loss of the module docstring and its terms (scalars) for ``batch``:
    ``image`` (B, 3, H, W) in [0, 1] (``image_aug``, when present, is the network's input),
    ``mask`` / ``prior`` / ``stereo`` (B, 1, H, W) (water in {0, 1}; depths in camera
    heights, 0 = none). Training (:class:`AdaptSystem`) and test-time refinement
    (:func:`refine_depth_net`) both call it."""
    mask = batch["mask"]
    out = depth_net(batch.get("image_aug", batch["image"]), mask)
    depth = out.depth.float()
    dry = mask < 0.5
    stereo = median_log_l1(
        depth, batch["stereo"], dry & (batch["stereo"] > 0), cfg.stereo_level_weight
    )
    prior = median_log_l1(depth, batch["prior"], dry & (batch["prior"] > 0))
    smooth = edge_aware_smoothness(out.disp.float(), batch["image"].float())
    loss = cfg.stereo_weight * stereo + cfg.prior_weight * prior + cfg.smoothness * smooth
    return {"loss": loss, "stereo": stereo, "prior": prior, "smoothness": smooth}


def plane_term(pose_net: torch.nn.Module, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """The pose net's distance from the reflection's plane normal -> scalar.

    ``batch``: ``image`` (B, 3, H, W) in [0, 1] (``image_aug``, when present, is the
    network's input), ``mask`` (B, 1, H, W), ``K`` (B, 3, 3), ``normal`` (B, 3) the
    reflection's unit normal and ``plane_weight`` (B,) 1 where the photo has one, else 0.
    The mean over those photos of ``|n_pose − n_reflection|`` (for small angles the angle
    in radians); 0 (attached to the graph) when none has one.
    """
    from reflectdepth import geometry

    weight = batch["plane_weight"].float()
    seen = batch.get("image_aug", batch["image"])
    pose = pose_net(seen * (1.0 - batch["mask"]), geometry.flip_vertical(seen, batch["K"]))
    error = (pose["normal"].float() - batch["normal"].float()).norm(dim=1)
    if not bool((weight > 0).any()):
        return (error * 0.0).sum()
    return (error * weight).sum() / weight.sum()


def step_range(steps: int, progress: bool, desc: str = "refine") -> Any:
    """``range(steps)``, behind a transient tqdm bar when ``progress``."""
    if not progress:
        return range(steps)
    from tqdm import tqdm

    return tqdm(range(steps), desc=desc, unit="step", leave=False)


def refine_depth_net(
    depth_net: torch.nn.Module,
    batch: Mapping[str, torch.Tensor],
    cfg: Any,
    steps: int,
    lr: float,
    progress: bool = False,
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """A copy of ``depth_net`` fine-tuned for ``steps`` Adam steps on one photo's ``batch``
    (keys of :func:`adaptation_terms`, B = 1; ``prior`` defaults to the network's own depth
    before refinement). The copy stays in eval mode (BatchNorm keeps its statistics: one
    photo gives poor batch statistics). Returns ``(refined net, {"loss_first", "loss_last",
    "lr"})``."""
    net = copy.deepcopy(depth_net).eval()
    batch = dict(batch)
    if "prior" not in batch:
        with torch.no_grad():
            batch["prior"] = net(batch["image"], batch["mask"]).depth.float()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    losses: list[float] = []
    with torch.inference_mode(False), torch.enable_grad():
        for _ in step_range(steps, progress):
            loss = adaptation_terms(net, batch, cfg)["loss"]
            if not bool(torch.isfinite(loss)):
                raise FloatingPointError(f"refinement loss is not finite ({loss.item()})")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    info = {
        "loss_first": losses[0] if losses else None,
        "loss_last": losses[-1] if losses else None,
        "lr": lr,
    }
    return net.eval(), info
