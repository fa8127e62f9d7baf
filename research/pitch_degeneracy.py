"""How much does a wrong water-plane pitch (or roll) cost a *perfect* depth? (a diagnostic)

First principles, no network and no photometric loss. For a real pixel ``p`` with GT depth
``z`` (ray ``r = K⁻¹[u, v, 1]``), the reflection in the plane ``(n, d)`` is seen at
``p' = π(K X')`` with ``X' = X − 2(n·X − d)n``, ``X = z·r``. Under a wrong normal ``n̂`` a
depth ``s`` puts the reflection at ``π(s·a + 2d·b)`` with ``a = K(r − 2(n̂·r)n̂)`` and
``b = K n̂``: as ``s`` runs over ``(0, ∞)`` this is the straight segment from the epipole
``π(b)`` to the infinite-depth point ``π(a)`` (DESIGN.md §2). So the best any per-pixel depth
can do under ``n̂`` is the distance from the true ``p'`` to that segment, with ``s``
restricted to the network's range ``[0.1, 100]·d``: the **epipolar residual**, in pixels. If it
is far below a pixel for several degrees of pitch error, the reflection cannot tell those
pitches apart, whatever the loss.

Per offset the script reports, over the non-water pixels with GT depth whose true reflection
lands on water inside the image (``found``): the median residual (px at the data's size;
it scales linearly with the image size), the fraction above 0.5 px and 1 px, the fraction
that would need a depth beyond ``100·d`` ("too far": the guessed horizon is too low for the
farthest content), and the median-scaled AbsRel of the implied depths ``s`` against GT
(non-water) and of the wrong plane's depth on the water — the depth error that a
photometrically perfect solution under ``n̂`` carries.

    python research/pitch_degeneracy.py --data data/synth --num 40

Pitch offsets rotate the GT normal about the camera x axis, roll offsets about z
(``geometry.normal_from_pitch_roll``). ``--json`` writes the table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from reflectdepth.data import WaterSceneDataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from plane_sweep import angles_from_normal, median_scaled_abs_rel, normal_from_angles  # noqa: E402


def reflection_pixels(
    r: torch.Tensor, K: torch.Tensor, n: torch.Tensor, d: float, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Image position ``(N, 2)`` px and virtual depth ``(N,)`` of the reflection of ``s·r``.

    Args: r ``(N, 3)`` rays with r_z = 1; K ``(3, 3)``; n ``(3,)`` unit normal; d plane
    distance (same unit as s); s ``(N,)`` depths.
    """
    X = s[:, None] * r
    Xv = X - 2.0 * ((X @ n) - d)[:, None] * n
    q = Xv @ K.T
    return q[:, :2] / q[:, 2:3], Xv[:, 2]


def epipolar_residual(
    r: torch.Tensor,
    target: torch.Tensor,
    K: torch.Tensor,
    n_hat: torch.Tensor,
    d: float,
    s_range: tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Distance ``(N,)`` px from ``target`` ``(N, 2)`` to the reflections reachable under
    ``n_hat`` with depths in ``s_range``; the best depth ``(N,)``; and ``(N,)`` bool "the best
    depth is clamped at the far end" (the target lies beyond the infinite-depth point)."""
    a = (r - 2.0 * (r @ n_hat)[:, None] * n_hat) @ K.T  # (N, 3): direction of s -> inf
    b = (2.0 * d) * (K @ n_hat)  # (3,)
    pa, pb = a[:, :2] / a[:, 2:3], b[:2] / b[2]
    # foot of the target on the line pb -> pa, then the depth s that images there
    direction = pa - pb
    t = ((target - pb) * direction).sum(1) / (direction * direction).sum(1).clamp_min(1e-12)
    foot = pb + t[:, None] * direction
    # π(s a + b) = foot  =>  s = (b_y − f_y b_z) / (f_y a_z − a_y)  (y: the long axis)
    s = (b[1] - foot[:, 1] * b[2]) / (foot[:, 1] * a[:, 2] - a[:, 1])
    # s <= 0: the target lies beyond the infinite-depth point (projectively, past infinity)
    too_far = ~(torch.isfinite(s) & (s > 0)) | (s > s_range[1])
    s = torch.where(too_far, torch.full_like(s, s_range[1]), s)
    s = s.clamp(*s_range)
    reached, _ = reflection_pixels(r, K, n_hat, d, s)
    return (reached - target).norm(dim=1), s, too_far


def _nanmean(values: list[float]) -> float:
    """Mean over the scenes where the value is defined (NaN: every pixel "too far")."""
    kept = [v for v in values if not math.isnan(v)]
    return sum(kept) / len(kept) if kept else float("nan")


def rotate_normal(n: torch.Tensor, pitch_deg: float, roll_deg: float) -> torch.Tensor:
    """The GT normal with its pitch and roll shifted by the given offsets (degrees)."""
    pitch, roll = angles_from_normal(n)
    out = normal_from_angles(torch.tensor([pitch + pitch_deg]), torch.tensor([roll + roll_deg]))
    return out[0].to(n.dtype)


def scene_rows(sample: dict, offsets: list[tuple[str, float]]) -> list[dict]:
    """One dict per (axis, offset) for one dataset sample (see the module docstring)."""
    K = sample["K"].double()
    n = sample["plane_normal"].double()
    d = float(sample["plane_distance"])
    depth = sample["depth"][0].double()
    mask = sample["mask"][0] > 0.5
    h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    rays = pix @ torch.linalg.inv(K).T
    z = depth.reshape(-1)
    solid = (~mask.reshape(-1)) & (z > 0)
    target, zv = reflection_pixels(rays[solid], K, n, d, z[solid])
    col, row = target[:, 0].round().long(), target[:, 1].round().long()
    inside = (zv > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    found = torch.zeros_like(inside)
    found[inside] = mask[row[inside], col[inside]]
    idx = solid.nonzero()[:, 0][found]
    r, target, zgt = rays[idx], target[found], z[idx]
    water = mask.reshape(-1) & (z > 0)
    s_range = (0.1 * d, 100.0 * d)
    rows = []
    for axis, off in offsets:
        n_hat = rotate_normal(n, off if axis == "pitch" else 0.0, off if axis == "roll" else 0.0)
        res, s, too_far = epipolar_residual(r, target, K, n_hat, d, s_range)
        ok = ~too_far
        implied = median_scaled_abs_rel(s[ok], zgt[ok]) if int(ok.sum()) >= 10 else float("nan")
        nr = rays[water] @ n_hat
        plane = torch.where(nr > 1e-9, d / nr.clamp_min(1e-9), torch.zeros_like(nr))
        keep = plane > 0
        water_abs_rel = median_scaled_abs_rel(plane[keep], z[water][keep])
        rows.append(
            {
                "axis": axis,
                "offset_deg": off,
                "found": int(len(r)),
                "residual_median_px": float(res.median()),
                "frac_over_0.5px": float((res > 0.5).double().mean()),
                "frac_over_1px": float((res > 1.0).double().mean()),
                "frac_too_far": float(too_far.double().mean()),
                "implied_abs_rel": implied,
                "water_abs_rel": water_abs_rel,
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--num", type=int, default=40)
    ap.add_argument("--pitch", default="-6,-4,-2,-1,0,1,2,4,6", help="pitch offsets, degrees")
    ap.add_argument("--roll", default="-2,-1,1,2", help="roll offsets, degrees")
    ap.add_argument("--json")
    args = ap.parse_args()
    offsets = [("pitch", float(o)) for o in args.pitch.split(",")]
    offsets += [("roll", float(o)) for o in args.roll.split(",") if args.roll]
    ds = WaterSceneDataset(args.data, split=args.split)
    stride = max(1, len(ds) // args.num)
    t0 = time.time()
    per_scene = [scene_rows(ds[i], offsets) for i in range(0, stride * args.num, stride)]
    size = tuple(ds[0]["image"].shape[-1:-3:-1])
    keys = (
        "residual_median_px",
        "frac_over_0.5px",
        "frac_over_1px",
        "frac_too_far",
        "implied_abs_rel",
        "water_abs_rel",
    )
    print(
        f"{len(per_scene)} scenes of {args.data}:{args.split} at {size[0]}x{size[1]}, "
        f"means over scenes ({time.time() - t0:.0f} s)"
    )
    print(
        "| offset | median residual (px) | > 0.5 px | > 1 px | too far "
        "| implied non-water AbsRel | water AbsRel |"
    )
    print("|---|---|---|---|---|---|---|")
    table = []
    for j, (axis, off) in enumerate(offsets):
        mean = {k: _nanmean([rows[j][k] for rows in per_scene]) for k in keys}
        table.append({"axis": axis, "offset_deg": off, **mean})
        print(
            f"| {axis} {off:+g}° | {mean['residual_median_px']:.3f} | "
            f"{mean['frac_over_0.5px']:.3f} | {mean['frac_over_1px']:.3f} | "
            f"{mean['frac_too_far']:.3f} | {mean['implied_abs_rel']:.3f} | "
            f"{mean['water_abs_rel']:.3f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"args": vars(args), "size": size, "table": table, "scenes": per_scene}, f, indent=1
            )


if __name__ == "__main__":
    main()
