"""Reflection plane sweep: a global search of the photometric loss (a diagnostic prototype).

The photometric loss of the paper has a narrow basin around the true depth (±5 %, on a flat
plateau; docs/self_supervision_findings.md), so gradient descent from a random network rarely
finds it. The real/virtual pair is a stereo pair whose epipolar lines all pass through the
image of the plane normal, so the same loss can instead be minimised by *search*: for a mirror
pose (plane normal at unit distance) and a set of depth hypotheses ``z_k``, warp the reflection
with the constant depth ``z_k`` (:func:`~reflectdepth.geometry.reflection_warp`) and take the
per-pixel photometric error as the matching cost ``C_k(p)`` — a fronto-parallel plane sweep
whose window cost is PASSIM/SSIM + L1 itself. Then

* the pose is the one whose truncated best cost ``mean_p min(min_k C_k(p), τ)`` is lowest
  (a wrong plane leaves fewer pixels with a match), searched coarse-to-fine over pitch and roll;
* the depth of a pixel is its winner-take-all ``argmin_k C_k(p)`` (sub-bin by a parabola in
  inverse depth), kept as a pseudo-label where the match is confident: the best cost is below
  ``τ`` and clearly below the pixel's median cost over hypotheses.

No ground truth is used by the search: this is the self-supervised loss, optimised globally
per image. Depth is in camera-height units (plane distance 1), like the ``mirror`` PoseNet's.
The pose search does not work (the pitch is barely observable, docs/self_supervision_findings.md
§5), which is why this stays a research script and not a package feature. Scored against GT:

    python research/plane_sweep.py --pose gt --num 3       # WTA depth with the GT normal
    python research/plane_sweep.py --pose search --num 6   # pose search, then WTA depth
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from reflectdepth import geometry
from reflectdepth.losses import photometric_error


@dataclass(frozen=True)
class SweepConfig:
    """Search settings (angles in degrees, depth in camera heights).

    Attributes:
        min_depth, max_depth: hypothesis range; hypotheses are uniform in inverse depth,
            ``num_depths`` of them.
        pitch_range, roll_range: searched ``(low, high)`` plane-normal angles (PoseNet
            ``mirror`` convention: positive pitch = camera looking down).
        coarse_step: pitch/roll grid step of the first pose pass; refined twice by thirds.
        pose_scale: image down-scaling of the pose search (speed).
        tau: truncation of the per-pixel cost (the "no correspondence" level).
        ratio: a pixel is confident when ``best ≤ ratio · median_k C_k``.
        loss, alpha, kernel, gaussian: the photometric error (as in training).
    """

    min_depth: float = 0.5
    max_depth: float = 100.0
    num_depths: int = 96
    pitch_range: tuple[float, float] = (-6.0, 18.0)
    roll_range: tuple[float, float] = (-4.0, 4.0)
    coarse_step: float = 2.0
    pose_scale: float = 0.5
    tau: float = 0.3
    ratio: float = 0.6
    loss: str = "passim+l1"
    alpha: float = 0.75
    kernel: int = 5
    gaussian: bool = False


def normal_from_angles(pitch_deg: torch.Tensor, roll_deg: torch.Tensor) -> torch.Tensor:
    """Unit plane normal ``(N, 3)`` from pitch/roll ``(N,)`` degrees (PoseNet mirror head)."""
    return geometry.normal_from_pitch_roll(torch.deg2rad(pitch_deg), torch.deg2rad(roll_deg))


def angles_from_normal(normal: torch.Tensor) -> tuple[float, float]:
    """``(pitch, roll)`` degrees of a unit normal ``(3,)``: the inverse of
    :func:`normal_from_angles`."""
    n = normal.double()
    return math.degrees(math.atan2(n[2], n[1])), math.degrees(math.asin(-n[0]))


def median_scaled_abs_rel(pred: torch.Tensor, gt: torch.Tensor) -> float:
    """AbsRel of the paper's protocol (median scaling, DESIGN.md §8) of depths ``(N,)``
    against GT ``(N,)`` (a selection of one image's pixels)."""
    from reflectdepth.metrics import depth_metrics

    valid = torch.ones(1, len(gt), dtype=torch.bool)
    return float(depth_metrics(pred.float()[None], gt.float()[None], valid)["abs_rel"])


def inverse_depths(cfg: SweepConfig, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(D,)`` hypotheses ``1/z``, uniform from ``1/max_depth`` to ``1/min_depth``."""
    return torch.linspace(1.0 / cfg.max_depth, 1.0 / cfg.min_depth, cfg.num_depths, dtype=dtype)


def cost_volume(
    image: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    normal: torch.Tensor,
    inv_depth: torch.Tensor,
    cfg: SweepConfig,
    chunk: int = 32,
) -> torch.Tensor:
    """Matching cost of every depth hypothesis for one image and one or more poses.

    Args:
        image: ``(1, 3, H, W)`` in [0, 1].
        mask: ``(1, 1, H, W)`` water = 1.
        K: ``(1, 3, 3)`` pixels.
        normal: ``(P, 3)`` unit plane normals (distance 1).
        inv_depth: ``(D,)`` hypotheses ``1/z`` (camera heights⁻¹).
        chunk: warps evaluated per batch (memory).

    Returns:
        ``(P, D, H, W)`` photometric error; ``inf`` where the reflection sample is invalid and
        on water pixels.
    """
    n_pose, n_depth = normal.shape[0], inv_depth.shape[0]
    h, w = image.shape[-2:]
    keep = 1.0 - mask
    real = image * keep
    R, t = geometry.mirror_pose(normal, torch.ones_like(normal[:, 0]))
    pairs = [(i, k) for i in range(n_pose) for k in range(n_depth)]
    out = image.new_empty(n_pose * n_depth, 1, h, w)
    for start in range(0, len(pairs), chunk):
        idx = pairs[start : start + chunk]
        b = len(idx)
        pose_i = torch.tensor([i for i, _ in idx])
        depth = (1.0 / inv_depth[[k for _, k in idx]]).reshape(b, 1, 1, 1).expand(b, 1, h, w)
        warped, valid = geometry.reflection_warp(
            image.expand(b, -1, -1, -1),
            depth.contiguous(),
            K.expand(b, -1, -1),
            R[pose_i],
            t[pose_i],
            mask.expand(b, -1, -1, -1),
        )
        pe = photometric_error(
            real.expand(b, -1, -1, -1), warped * keep, cfg.loss, cfg.alpha, cfg.kernel, cfg.gaussian
        )
        ok = (valid * keep) > 0.5
        out[start : start + b] = torch.where(ok, pe, torch.full_like(pe, math.inf))
    return out.reshape(n_pose, n_depth, h, w)


def pose_score(cost: torch.Tensor, mask: torch.Tensor, tau: float) -> torch.Tensor:
    """``(P,)`` mean over non-water pixels of ``min(min_k C_k, τ)`` for costs ``(P, D, H, W)``."""
    best = cost.min(dim=1).values.clamp(max=tau)
    keep = (mask[0, 0] < 0.5).to(best.dtype)
    return (best * keep).sum(dim=(1, 2)) / keep.sum().clamp_min(1.0)


def _angle_grid(lo: float, hi: float, step: float) -> torch.Tensor:
    n = max(1, int(round((hi - lo) / step)) + 1)
    return torch.linspace(lo, hi, n)


def search_pose(
    image: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, cfg: SweepConfig
) -> tuple[torch.Tensor, float]:
    """Coarse-to-fine pitch/roll search -> (unit normal ``(3,)``, its pose score).

    Runs at ``cfg.pose_scale`` of the image with half the depth hypotheses; each pass searches
    a grid around the best angles so far, the step shrinking by 3 (``coarse_step``, ``/3``,
    ``/9``).
    """
    h, w = image.shape[-2:]
    hs, ws = max(8, round(h * cfg.pose_scale)), max(8, round(w * cfg.pose_scale))
    small = F.interpolate(image, size=(hs, ws), mode="area")
    small_mask = (F.interpolate(mask, size=(hs, ws), mode="area") > 0.5).to(image.dtype)
    small_k = geometry.scale_intrinsics(K, ws / w, hs / h)
    inv = torch.linspace(
        1.0 / cfg.max_depth, 1.0 / cfg.min_depth, max(8, cfg.num_depths // 2), dtype=image.dtype
    )
    step = cfg.coarse_step
    pitches = _angle_grid(*cfg.pitch_range, step)
    rolls = _angle_grid(*cfg.roll_range, step)
    best = (0.0, 0.0, math.inf)
    for _ in range(3):
        pp, rr = torch.meshgrid(pitches, rolls, indexing="ij")
        pp, rr = pp.reshape(-1), rr.reshape(-1)
        normals = normal_from_angles(pp, rr).to(image.dtype)
        score = pose_score(
            cost_volume(small, small_mask, small_k, normals, inv, cfg), small_mask, cfg.tau
        )
        i = int(score.argmin())
        if float(score[i]) < best[2]:
            best = (float(pp[i]), float(rr[i]), float(score[i]))
        step = step / 3.0
        pitches = best[0] + step * torch.arange(-2, 3, dtype=torch.float32)
        rolls = best[1] + step * torch.arange(-2, 3, dtype=torch.float32)
    normal = normal_from_angles(torch.tensor([best[0]]), torch.tensor([best[1]]))[0]
    return normal.to(image.dtype), best[2]


def winner_take_all(
    cost: torch.Tensor, inv_depth: torch.Tensor, cfg: SweepConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel depth and confidence from costs ``(D, H, W)``.

    Returns:
        ``depth`` ``(1, H, W)`` (camera heights; 0 where no hypothesis is valid) from the
        parabola through the best bin and its neighbours in inverse depth, and ``confident``
        ``(1, H, W)`` bool: best cost ``< τ``, ``≤ ratio · median`` of the valid costs, and
        not at either end of the range.
    """
    n = cost.shape[0]
    best, k = cost.min(dim=0)
    finite = torch.isfinite(cost)
    capped = torch.where(finite, cost, torch.full_like(cost, cfg.tau * 4))
    median = capped.median(dim=0).values
    km, kp = (k - 1).clamp(0, n - 1), (k + 1).clamp(0, n - 1)
    c0 = best
    cm = capped.gather(0, km[None])[0]
    cp = capped.gather(0, kp[None])[0]
    denom = cm - 2 * c0 + cp
    offset = torch.where(denom > 1e-9, 0.5 * (cm - cp) / denom.clamp_min(1e-9), 0.0).clamp(
        -0.5, 0.5
    )
    step = inv_depth[1] - inv_depth[0] if n > 1 else inv_depth.new_tensor(0.0)
    inv = inv_depth[k] + offset * step
    has = torch.isfinite(best)
    depth = torch.where(has, 1.0 / inv.clamp_min(1e-9), 0.0)
    interior = (k > 0) & (k < n - 1)
    confident = has & interior & (best < cfg.tau) & (best <= cfg.ratio * median)
    return depth[None], confident[None]


@dataclass
class SweepResult:
    """Pseudo-labels of one image: ``depth``/``confident`` ``(1, H, W)``, ``normal`` ``(3,)``."""

    depth: torch.Tensor
    confident: torch.Tensor
    normal: torch.Tensor
    score: float


@torch.no_grad()
def sweep_image(
    image: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, cfg: SweepConfig | None = None
) -> SweepResult:
    """Pose search then full-resolution WTA depth for one image ``(1, 3, H, W)``."""
    cfg = cfg or SweepConfig()
    normal, score = search_pose(image, mask, K, cfg)
    inv = inverse_depths(cfg, image.dtype)
    cost = cost_volume(image, mask, K, normal[None], inv, cfg)[0]
    depth, confident = winner_take_all(cost, inv, cfg)
    confident &= mask[0] < 0.5
    return SweepResult(depth=depth, confident=confident, normal=normal, score=score)


def main() -> None:
    import argparse
    import time

    from reflectdepth.data import WaterSceneDataset

    ap = argparse.ArgumentParser(description="plane sweep pseudo-labels against GT")
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--split", default="train")
    ap.add_argument("--num", type=int, default=3)
    ap.add_argument("--stride", type=int, default=37, help="scene index step")
    ap.add_argument("--pose", choices=["gt", "search"], default="gt")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = SweepConfig()
    ds = WaterSceneDataset(args.data, split=args.split, size=(256, 128))
    totals: dict[str, list[float]] = {}
    for i in range(0, args.num * args.stride, args.stride):
        s = ds[i]
        img, m, K = s["image"][None], (s["mask"][None] > 0.5).float(), s["K"][None]
        n_gt = s["plane_normal"].float()
        t0 = time.time()
        with torch.no_grad():
            if args.pose == "gt":
                inv = inverse_depths(cfg)
                depth, conf = winner_take_all(
                    cost_volume(img, m, K, n_gt[None], inv, cfg)[0], inv, cfg
                )
                conf &= m[0] < 0.5
                normal = n_gt
            else:
                r = sweep_image(img, m, K, cfg)
                depth, conf, normal = r.depth, r.confident, r.normal
        dt = time.time() - t0
        gt = s["depth"][0] / s["plane_distance"]
        ang = float(torch.rad2deg(torch.acos((normal * n_gt).sum().clamp(-1, 1))))
        sel = conf[0] & (gt > 0)
        nonwater = (m[0, 0] < 0.5) & (gt > 0)
        err = (depth[0][sel] - gt[sel]).abs() / gt[sel]
        protocol = paper_protocol(depth[0], conf[0], gt, nonwater)
        for key, value in protocol.items():
            totals.setdefault(key, []).append(value)
        print(
            f"{s['name']} {dt:5.2f}s normal error {ang:5.2f} deg, confident "
            f"{float(sel.sum()) / max(1, int(nonwater.sum())):.2f} of non-water GT pixels, "
            "AbsRel median "
            f"{float(err.median()) if sel.any() else float('nan'):.3f}, within 25 % "
            f"{float((err < 0.25).float().mean()) if sel.any() else float('nan'):.3f}; "
            + ", ".join(f"{k} {v:.3f}" for k, v in protocol.items())
        )
    print(
        f"mean over {len(totals['constant'])} scenes of the paper-protocol AbsRel "
        "(median-scaled, non-water): " + ", ".join(
            f"{k} {sum(v) / len(v):.3f}" for k, v in totals.items() if v
        )
    )


def paper_protocol(
    depth: torch.Tensor, confident: torch.Tensor, gt: torch.Tensor, nonwater: torch.Tensor
) -> dict[str, float]:
    """Median-scaled AbsRel (DESIGN.md §8) of the sweep's depth ``(H, W)`` on the non-water GT
    pixels: ``wta_confident`` on its confident pixels only, ``wta_filled`` on all of them (the
    unconfident ones get the median confident depth), and ``constant`` for comparison."""
    both = confident & nonwater
    out = {"constant": median_scaled_abs_rel(torch.ones_like(gt[nonwater]), gt[nonwater])}
    if int(both.sum()) >= 50:
        filled = torch.where(confident, depth, depth[both].median())
        out.update(
            wta_confident=median_scaled_abs_rel(depth[both], gt[both]),
            wta_filled=median_scaled_abs_rel(filled[nonwater], gt[nonwater]),
        )
    return out


if __name__ == "__main__":
    main()
