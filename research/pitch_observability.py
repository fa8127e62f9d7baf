"""Is the plane's pitch observable from the reflection photometric loss? (a diagnostic)

For each scene, the mirror pose is set to the GT roll and the GT pitch plus an offset; for
every pose the reflection is warped with each of ``--depths`` constant depths (a plane sweep,
uniform in inverse depth over [0.5, 100] camera heights) and the per-pixel photometric error
(the training loss, ``passim+l1`` by default) is taken as the matching cost. The pose score is
the mean over non-water pixels of ``min(min_k cost_k, tau)``: the best loss a free per-pixel
depth could reach under that pose (no-match pixels cost ``tau``). If pitch were observable the
score would have a clear minimum at offset 0.

    python research/pitch_observability.py --data data/synth --num 12

Prints one row per scene, the mean curve and the mean matched inverse depth per offset
(:func:`matched_inverse_depth`); ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from reflectdepth.data import WaterSceneDataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from plane_sweep import (  # noqa: E402
    SweepConfig,
    angles_from_normal,
    cost_volume,
    inverse_depths,
    normal_from_angles,
    pose_score,
)


def matched_inverse_depth(
    cost: torch.Tensor, mask: torch.Tensor, inv: torch.Tensor, tau: float
) -> torch.Tensor:
    """``(P,)`` mean winner-take-all ``1/z`` (camera heights⁻¹) over the non-water pixels whose
    best cost is below ``tau``, for costs ``(P, D, H, W)``: how near a per-pixel depth must
    make the scene under each pose (a "far prior" would prefer the pose where it is lowest)."""
    best, k = cost.min(dim=1)
    matched = ((best < tau) & (mask[0, 0] < 0.5)).to(cost.dtype)
    return (inv[k] * matched).sum(dim=(1, 2)) / matched.sum(dim=(1, 2)).clamp_min(1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--num", type=int, default=12)
    ap.add_argument("--size", default="128x64", help="WxH the scenes are scored at")
    ap.add_argument("--offsets", default="-5:8:1", help="pitch offsets start:stop:step, degrees")
    ap.add_argument("--depths", type=int, default=48)
    ap.add_argument("--loss", default="passim+l1")
    ap.add_argument("--tau", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    w, h = (int(v) for v in args.size.split("x"))
    lo, hi, step = (float(v) for v in args.offsets.split(":"))
    offsets = torch.arange(lo, hi + 1e-9, step)
    cfg = SweepConfig(loss=args.loss, tau=args.tau, num_depths=args.depths)
    inv = inverse_depths(cfg)  # uniform in 1/z over [0.5, 100] camera heights
    ds = WaterSceneDataset(args.data, split=args.split, size=(w, h))
    stride = max(1, len(ds) // args.num)
    rows, t0 = [], time.time()
    print("scene          pitch  argmin  " + " ".join(f"{o:+6.0f}" for o in offsets.tolist()))
    for i in range(0, stride * args.num, stride):
        s = ds[i]
        n = s["plane_normal"].float()
        pitch, roll = angles_from_normal(n)
        normals = normal_from_angles(pitch + offsets, torch.full_like(offsets, roll))
        mask = (s["mask"][None] > 0.5).float()
        with torch.no_grad():
            cost = cost_volume(s["image"][None], mask, s["K"][None], normals, inv, cfg)
            sc = pose_score(cost, mask, args.tau)
            far = matched_inverse_depth(cost, mask, inv, args.tau)
        arg = float(offsets[int(sc.argmin())])
        rows.append(
            {"scene": s["name"], "pitch_deg": pitch, "argmin_offset": arg, "scores": sc.tolist(),
             "matched_inverse_depth": far.tolist()}
        )
        print(f"{s['name']:<14} {pitch:5.1f}  {arg:+6.0f}  " + " ".join(f"{v:6.3f}" for v in sc))
    mean = torch.tensor([r["scores"] for r in rows]).mean(0)
    mean_far = torch.tensor([r["matched_inverse_depth"] for r in rows]).mean(0)
    hit = sum(abs(r["argmin_offset"]) <= step for r in rows)
    print(f"{'mean':<14} {'':5}  {'':6}  " + " ".join(f"{v:6.3f}" for v in mean))
    print(f"{'mean 1/z':<14} {'':5}  {'':6}  " + " ".join(f"{v:6.3f}" for v in mean_far))
    print(
        f"argmin within ±{step:g}° of the GT pitch: {hit}/{len(rows)};"
        f" score range of the mean curve {float(mean.max() - mean.min()):.4f}"
        f" ({time.time() - t0:.0f} s)"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "offsets": offsets.tolist(),
                    "rows": rows,
                    "mean": mean.tolist(),
                    "mean_matched_inverse_depth": mean_far.tolist(),
                    "args": vars(args),
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
