"""Is the plane's pitch observable from the reflection photometric loss? (a diagnostic)

For each scene, the mirror pose is set to the GT roll and the GT pitch plus an offset; for
every pose the reflection is warped with each of ``--depths`` constant depths (a plane sweep,
uniform in inverse depth over [0.5, 100] camera heights) and the per-pixel photometric error
(the training loss, ``passim+l1`` by default) is taken as the matching cost. The pose score is
the mean over non-water pixels of ``min(min_k cost_k, tau)``: the best loss a free per-pixel
depth could reach under that pose (no-match pixels cost ``tau``). If pitch were observable the
score would have a clear minimum at offset 0.

    python benchmarks/pitch_observability.py --data data/synth --num 12

Prints one row per scene and the mean curve; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch

from reflectdepth import geometry
from reflectdepth.data import WaterSceneDataset
from reflectdepth.losses import photometric_error


def normal_from_angles(pitch_deg: torch.Tensor, roll_deg: torch.Tensor) -> torch.Tensor:
    """``(N, 3)`` normals in the PoseNet ``mirror`` convention (positive pitch: looking down)."""
    p, r = torch.deg2rad(pitch_deg), torch.deg2rad(roll_deg)
    return torch.stack([-torch.sin(r), torch.cos(r) * torch.cos(p), torch.cos(r) * torch.sin(p)], 1)


def pose_scores(image, mask, K, normals, inv_depth, loss, tau, chunk=32):
    """``(P,)`` score of each normal ``(P, 3)`` for one image ``(1, 3, H, W)`` (module doc)."""
    h, w = image.shape[-2:]
    keep = 1.0 - mask
    R, t = geometry.mirror_pose(normals, torch.ones_like(normals[:, 0]))
    pairs = [(i, k) for i in range(len(normals)) for k in range(len(inv_depth))]
    best = torch.full((len(normals), h, w), math.inf)
    for start in range(0, len(pairs), chunk):
        idx = pairs[start : start + chunk]
        b, pi = len(idx), torch.tensor([i for i, _ in idx])
        depth = (1.0 / inv_depth[[k for _, k in idx]]).reshape(b, 1, 1, 1).expand(b, 1, h, w)
        warped, valid = geometry.reflection_warp(
            image.expand(b, -1, -1, -1),
            depth.contiguous(),
            K.expand(b, -1, -1),
            R[pi],
            t[pi],
            mask.expand(b, -1, -1, -1),
        )
        pe = photometric_error(image.expand(b, -1, -1, -1) * keep, warped * keep, loss)
        pe = torch.where((valid * keep) > 0.5, pe, math.inf)[:, 0]
        for j, i in enumerate(pi.tolist()):
            best[i] = torch.minimum(best[i], pe[j])
    keep2 = keep[0, 0]
    return (best.clamp(max=tau) * keep2).sum(dim=(1, 2)) / keep2.sum().clamp_min(1.0)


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
    inv = torch.linspace(1 / 100.0, 1 / 0.5, args.depths)
    ds = WaterSceneDataset(args.data, split=args.split, size=(w, h))
    stride = max(1, len(ds) // args.num)
    rows, t0 = [], time.time()
    print("scene          pitch  argmin  " + " ".join(f"{o:+6.0f}" for o in offsets.tolist()))
    for i in range(0, stride * args.num, stride):
        s = ds[i]
        n = s["plane_normal"].float()
        pitch, roll = math.degrees(math.atan2(n[2], n[1])), math.degrees(math.asin(-n[0]))
        normals = normal_from_angles(pitch + offsets, torch.full_like(offsets, roll))
        mask = (s["mask"][None] > 0.5).float()
        with torch.no_grad():
            sc = pose_scores(
                s["image"][None], mask, s["K"][None], normals, inv, args.loss, args.tau
            )
        arg = float(offsets[int(sc.argmin())])
        rows.append(
            {"scene": s["name"], "pitch_deg": pitch, "argmin_offset": arg, "scores": sc.tolist()}
        )
        print(f"{s['name']:<14} {pitch:5.1f}  {arg:+6.0f}  " + " ".join(f"{v:6.3f}" for v in sc))
    mean = torch.tensor([r["scores"] for r in rows]).mean(0)
    hit = sum(abs(r["argmin_offset"]) <= step for r in rows)
    print(f"{'mean':<14} {'':5}  {'':6}  " + " ".join(f"{v:6.3f}" for v in mean))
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
                    "args": vars(args),
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
