"""Photometric loss landscape at the truth on synthetic scenes (self-supervision diagnosis).

For each scene (calm water, several families, plus a few with the generator's default random
options) the GT plane gives the true mirror pose; the real pixels are warped from the
reflection with several depth maps (GT, scaled GT, constant, noisy GT, GT with the sky at the
maximum depth) and scored exactly as ``DepthSystem.shared_step`` does::

    pe = photometric_error(I·(1−M), warped·(1−M), variant, alpha=0.75, kernel=5)
    L  = masked_mean(pe, valid·(1−M))

Reported per variant (passim+l1, ssim+l1, l1, and ``ncc`` = 1 − the SSIM structure term
σxy/(σxσy), an affine-invariant reference): the loss on each depth's own valid set (what
training sees), the valid fraction, the loss on the intersection of all depths' valid sets
(a fair comparison), and the same restricted to pixels whose reflection is *visible* (the
mirrored GT point is what the reflection shows there, from ``scene.reflection_depth``, the
test in tests/test_synth.py). Then a decomposition of the GT loss (visible / occluded / sky),
per-scene affine fits of warped vs real (sRGB and linearised), the per-pixel argmin of the
depth scale (epipolar ambiguity), and a z-buffer occlusion mask computed from the depth map
itself (no GT) — what a training run could use.

    .venv/bin/python research/loss_landscape.py --num 8 --size 256x128

Diagnostic only: it edits nothing and writes nothing unless ``--json`` is given.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from reflectdepth import geometry
from reflectdepth.data.synth import FAMILIES, render_scene
from reflectdepth.losses import local_moments, masked_mean, photometric_error

VARIANTS = ("passim+l1", "ssim+l1", "l1", "ncc")
SCALES = (0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0)
FINE_SCALES = tuple(float(s) for s in np.exp(np.linspace(np.log(0.5), np.log(2.0), 25)))
SKY_DEPTH = 100.0  # camera heights: the training config's max_depth (model units d = 1)
KERNEL, ALPHA = 5, 0.75  # the DepthConfig defaults


def ncc_error(x: torch.Tensor, y: torch.Tensor, kernel: int = KERNEL) -> torch.Tensor:
    """``1 − (σxy + c)/(σxσy + c)`` (SSIM's structure term, c = c2/2), channel mean (B,1,H,W)."""
    mx, my, exx, eyy, exy = local_moments(x, y, kernel)
    vx, vy = (exx - mx * mx).clamp_min(0), (eyy - my * my).clamp_min(0)
    c = 0.03**2 / 2
    s = (exy - mx * my + c) / ((vx * vy).sqrt() + c)
    return (1 - s).mean(1, keepdim=True)


def error_map(real: torch.Tensor, warped: torch.Tensor, variant: str) -> torch.Tensor:
    if variant == "ncc":
        return ncc_error(real, warped)
    return photometric_error(real, warped, variant, ALPHA, KERNEL)


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def tensors(scene):
    img = torch.from_numpy(scene.rgb).permute(2, 0, 1)[None].float() / 255.0
    depth = torch.from_numpy(scene.depth)[None, None].float()
    mask = torch.from_numpy(scene.mask)[None, None].float()
    K = torch.from_numpy(scene.K)[None].float()
    n = torch.from_numpy(scene.plane_normal)[None].float()
    d = torch.tensor([scene.plane_distance], dtype=torch.float32)
    return img, depth, mask, K, n, d


def warp_location(depth, K, R, t):
    """Original-image sample location (B,2,H,W) and virtual z (B,1,H,W) of each pixel."""
    b, _, h, w = depth.shape
    X = geometry.backproject(depth, K).reshape(b, 3, -1)
    Xv = (R @ X + t[:, :, None]).reshape(b, 3, h, w)
    uv, z_v = geometry.project(Xv, K)
    loc = torch.cat([uv[:, :1], 2 * K[:, 1, 2].reshape(b, 1, 1, 1) - uv[:, 1:2]], 1)
    return loc, z_v


def visible_mask(scene, depth, K, R, t, valid):
    """GT visibility (tests/test_synth.py): the reflection shows this point (3 % in z_v)."""
    loc, z_v = warp_location(depth, K, R, t)
    z_refl = geometry.grid_sample_pixels(
        torch.from_numpy(scene.reflection_depth)[None, None].float(), loc, "nearest"
    )
    return valid * ((z_refl - z_v).abs() < 0.03 * z_v).float()


def zbuffer_visible(depth, K, R, t, valid, tol=0.03):
    """Occlusion mask from the depth map alone: splat each valid pixel to its (rounded)
    reflection location with its virtual z; a pixel is visible where its z_v is within
    ``tol`` of the nearest z_v that lands on the same or a 4-neighbouring location."""
    b, _, h, w = depth.shape
    loc, z_v = warp_location(depth, K, R, t)
    u = loc[:, 0].round().long().clamp(0, w - 1)
    v = loc[:, 1].round().long().clamp(0, h - 1)
    idx = (v * w + u).reshape(b, -1)
    zv = torch.where(valid[:, 0] > 0, z_v[:, 0], torch.full_like(z_v[:, 0], float("inf")))
    zv = zv.reshape(b, -1)
    zbuf = torch.full((b, h * w), float("inf"))
    zbuf.scatter_reduce_(1, idx, zv, reduce="amin")
    zmap = zbuf.reshape(b, 1, h, w)
    zmap = -torch.nn.functional.max_pool2d(-zmap, 3, 1, 1)  # splat holes / rounding
    nearest = zmap.reshape(b, -1).gather(1, idx).reshape(b, 1, h, w)
    return valid * (z_v <= nearest * (1 + tol)).float()


def downsample(img, gt, mask, K, factor):
    """Area-downsampled image, mask (> 0.5) and depth (mean of the block where every pixel
    has depth, else 0), K rescaled: one level of an image pyramid."""
    if factor == 1:
        return img, gt, mask, K
    pool = torch.nn.functional.avg_pool2d
    has = (gt > 0).float()
    cnt = pool(has, factor)
    depth = torch.where(cnt > 0.999, pool(gt, factor) / cnt.clamp_min(1e-6), 0.0)
    m = (pool(mask, factor) > 0.5).float()
    return pool(img, factor), depth, m, geometry.scale_intrinsics(K, 1 / factor, 1 / factor)


def pyramid_curves(scene, factors=(1, 2, 4), scales=FINE_SCALES):
    """Own-valid-set loss vs GT-depth scale at pyramid levels (sky left at depth 0)."""
    img0, gt0, mask0, K0, n, d = tensors(scene)
    R, t = geometry.mirror_pose(n, d)
    out = {}
    for f in factors:
        img, gt, mask, K = downsample(img0, gt0, mask0, K0, f)
        keep = 1 - mask
        real = img * keep
        gt = gt * keep
        med = float(gt[gt > 0].median())
        rows = {}
        for name, D in [
            *((f"{s:.4f}", gt * s) for s in scales),
            ("const", torch.full_like(gt, med) * keep),
        ]:
            w_, v_ = geometry.reflection_warp(img, D, K, R, t, mask)
            v_ = v_ * keep
            rows[name] = {
                var: float(masked_mean(error_map(real, w_ * keep, var), v_))
                for var in ("passim+l1", "ncc")
            }
        out[f] = rows
    return out


def counterfactual_scene(seed, w, h, opts, body=True, haze=True, fresnel=True):
    """Render like ``render_scene`` but with the water body colour zeroed, the haze removed
    and/or a perfect mirror (F = 1), by patching the generator's module globals for this call
    only (the library is unchanged)."""
    import reflectdepth.data.synth.generate as gen_mod
    import reflectdepth.data.synth.render as render_mod

    build, r0 = gen_mod.build_scene, render_mod.WATER_R0

    def patched(*a, **k):
        sc = build(*a, **k)
        if not body:
            sc.water.body = np.zeros_like(sc.water.body)
        if not haze:
            sc.haze_distance = 1e12
        return sc

    gen_mod.build_scene = patched
    if not fresnel:
        render_mod.WATER_R0 = 1.0
    try:
        return render_scene(seed, w, h, **opts)
    finally:
        gen_mod.build_scene, render_mod.WATER_R0 = build, r0


def scene_specs(num: int, num_default: int):
    specs = []
    for i in range(num):
        fam = FAMILIES[i % len(FAMILIES)]
        specs.append((f"{fam}-calm-s{100 + i}", 100 + i, {"family": fam, "ripple": 0.0}))
    specs += [(f"default-s{500 + j}", 500 + j, {}) for j in range(num_default)]
    return specs


def scene_list(num: int, num_default: int, w: int, h: int):
    out = []
    for i in range(num):
        fam = FAMILIES[i % len(FAMILIES)]
        out.append((f"{fam}-calm-s{100 + i}", render_scene(100 + i, w, h, family=fam, ripple=0.0)))
    for j in range(num_default):
        out.append((f"default-s{500 + j}", render_scene(500 + j, w, h)))
    return out


def analyse(name, scene):
    img, gt, mask, K, n, d = tensors(scene)
    R, t = geometry.mirror_pose(n, d)
    keep = 1 - mask
    real = img * keep
    nonwater = keep > 0
    solid = nonwater & (gt > 0)
    sky = nonwater & (gt <= 0)
    gt_real = gt * keep
    med = float(gt[solid].median())
    sky_depth = SKY_DEPTH * float(d)
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(gt.shape, generator=gen)
    depths = {f"gt×{s:g}": gt_real * s for s in SCALES}
    depths["gt"] = depths.pop("gt×1")
    depths["gt+sky@max"] = torch.where(sky, torch.full_like(gt, sky_depth), gt_real)
    depths["const(median)"] = torch.full_like(gt, med) * keep
    for sd in (0.05, 0.2):
        depths[f"gt·e^N(0,{sd})"] = gt_real * torch.exp(sd * noise)
    for s in FINE_SCALES:
        depths[f"fine{s:.4f}"] = gt_real * s

    warps = {k: geometry.reflection_warp(img, D, K, R, t, mask) for k, D in depths.items()}
    valid = {k: v * keep for k, (_, v) in warps.items()}
    maps = {
        (k, var): error_map(real, w_ * keep, var)
        for k, (w_, _) in warps.items()
        for var in VARIANTS
    }
    gt_valid = valid["gt"]
    visible = visible_mask(scene, gt_real, K, R, t, gt_valid)
    main_keys = [k for k in depths if not k.startswith("fine")]
    solid_keys = [k for k in main_keys if k not in ("gt+sky@max", "const(median)")]
    common = torch.stack([valid[k] for k in solid_keys]).prod(0) * solid.float()
    n_nonwater = float(nonwater.sum())
    n_solid = float(solid.sum())
    res = {
        "name": name,
        "family": scene.family,
        "ripple": scene.ripple_amplitude,
        "sunny": scene.sunny,
        "height": scene.camera_height,
        "pitch": scene.pitch_deg,
        "water_frac": float(mask.mean()),
        "sky_frac_of_nonwater": float(sky.sum()) / n_nonwater,
        "found_frac": float(gt_valid.sum()) / n_solid,
        "visible_frac": float(visible.sum()) / n_solid,
        "common_frac": float(common.sum()) / n_solid,
        "rows": {},
    }
    min_px = 50  # a pairwise set smaller than this is "empty" (NaN)
    for k in main_keys:
        row = {"valid_frac": float(valid[k].sum()) / n_nonwater}
        pair = valid[k] * gt_valid * solid.float()  # fair: the same pixels for k and GT
        pair_vis = pair * visible
        row["pair_frac"] = float(pair.sum()) / n_solid
        for var in VARIANTS:
            m, g = maps[(k, var)], maps[("gt", var)]
            row[f"own/{var}"] = float(masked_mean(m, valid[k]))
            for sub, ps in (("common", pair), ("visible", pair_vis)):
                if float(ps.sum()) < min_px:
                    row[f"{sub}/{var}"] = row[f"{sub}gt/{var}"] = float("nan")
                else:
                    row[f"{sub}/{var}"] = float(masked_mean(m, ps))
                    row[f"{sub}gt/{var}"] = float(masked_mean(g, ps))
        res["rows"][k] = row
    # per-pixel oracle: each GT-valid pixel takes its best scale (what a free depth can reach)
    fine_keys = [k for k in depths if k.startswith("fine")]
    pe_stack = torch.stack(
        [
            torch.where(valid[k] > 0, maps[(k, "passim+l1")], torch.full_like(gt, float("inf")))
            for k in fine_keys
        ]
    )
    best_pe = pe_stack.min(0).values
    g_pe = maps[("gt", "passim+l1")]
    occl_m = gt_valid * (1 - visible)
    res["oracle"] = {
        part: (float(masked_mean(g_pe, m)), float(masked_mean(best_pe, m)))
        for part, m in (("all", gt_valid), ("visible", visible), ("occluded", occl_m))
    }
    # fine scale curves: own valid set, and loss(k) − loss(GT) on pixels valid for both
    fine = [k for k in depths if k.startswith("fine")]
    curves = {}
    for var in VARIANTS:
        curves[f"own/{var}"] = [float(masked_mean(maps[(k, var)], valid[k])) for k in fine]
        for sub, extra in (("common", 1.0), ("visible", visible)):
            c = []
            for k in fine:
                ps = valid[k] * gt_valid * solid.float() * extra
                c.append(
                    float("nan")
                    if float(ps.sum()) < 50
                    else float(masked_mean(maps[(k, var)], ps) - masked_mean(maps[("gt", var)], ps))
                )
            curves[f"{sub}/{var}"] = c
    res["fine_scales"] = list(FINE_SCALES)
    res["curves"] = curves
    res["valid_curve"] = [float(valid[k].sum()) / n_nonwater for k in fine]
    # (d) per-pixel argmin of the depth scale (passim+l1) on GT-visible pixels
    stack = torch.stack(
        [
            torch.where(valid[k] > 0, maps[(k, "passim+l1")], torch.full_like(gt, float("inf")))
            for k in fine
        ]
    )[:, 0, 0]
    amin = stack.argmin(0)
    sel = visible[0, 0] > 0
    best = torch.tensor(FINE_SCALES)[amin[sel]]
    res["argmin_within_10pct"] = float(((best > 0.9) & (best < 1.1)).float().mean())
    res["argmin_at_ends"] = float(((best <= 0.5001) | (best >= 1.999)).float().mean())
    # (a)/(b) decomposition of the training-view loss of gt+sky@max, passim+l1
    v_sky = valid["gt+sky@max"]
    pe = maps[("gt+sky@max", "passim+l1")]
    occl = gt_valid * (1 - visible)
    parts = {"visible": visible, "occluded": occl, "sky": v_sky * sky.float()}
    tot = float(v_sky.sum())
    res["decomp"] = {
        p: {"frac_of_valid": float(m.sum()) / tot, "pe": float(masked_mean(pe, m))}
        for p, m in parts.items()
    }
    res["sky_valid_frac"] = float((v_sky * sky.float()).sum()) / max(float(sky.sum()), 1.0)
    # sky loss at other depths (what depth does the warp want for sky?)
    sky_pe = {}
    for z in (0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 100.0):
        D = torch.where(sky, torch.full_like(gt, z * med), gt_real)
        w_, v_ = geometry.reflection_warp(img, D, K, R, t, mask)
        m = v_ * sky.float()
        sky_pe[f"{z:g}×median"] = (
            float(masked_mean(error_map(real, w_ * keep, "passim+l1"), m)),
            float(m.sum()) / max(float(sky.sum()), 1.0),
        )
    res["sky_pe"] = sky_pe
    # (c) affine fit warped ≈ a·real + b on visible pixels, sRGB and linear
    w_gt = warps["gt"][0]
    sel3 = (visible > 0).expand_as(img)
    fits = {}
    for space, f in (("srgb", lambda x: x), ("linear", srgb_to_linear)):
        x, y = f(img)[sel3].double(), f(w_gt)[sel3].double()
        if x.numel() > 10:
            A = torch.stack([x, torch.ones_like(x)], 1)
            a, b = torch.linalg.lstsq(A, y[:, None]).solution[:, 0].tolist()
            r = float(torch.corrcoef(torch.stack([x, y]))[0, 1])
            # gain-only fit (what PASSIM assumes): y ≈ k·x
            k = float((x * y).sum() / (x * x).sum())
            fits[space] = {
                "gain": a,
                "offset": b,
                "corr": r,
                "gain_only": k,
                "offset_over_mean_y": b / float(y.mean()),
            }
    # Fresnel at the sampled water pixel, and its sRGB-equivalent gain F^(1/2.4)
    loc, _ = warp_location(gt_real, K, R, t)
    h, w = gt.shape[-2:]
    rays = geometry.backproject(torch.ones_like(gt), K)
    rays = rays / rays.norm(dim=1, keepdim=True)
    cos_i = (rays * n[:, :, None, None]).sum(1, keepdim=True).clamp(0, 1)
    fres = 0.02 + 0.98 * (1 - cos_i) ** 5
    f_at = geometry.grid_sample_pixels(fres, loc)[visible > 0]
    fits["fresnel_mean"] = float(f_at.mean()) if f_at.numel() else float("nan")
    fits["fresnel_srgb_gain"] = float((f_at ** (1 / 2.4)).mean()) if f_at.numel() else float("nan")
    res["fits"] = fits
    # self-computed occlusion mask vs the GT visibility
    zb = zbuffer_visible(gt_real, K, R, t, gt_valid)
    tp = float((zb * visible).sum())
    res["zbuf"] = {
        "precision": tp / max(float(zb.sum()), 1.0),
        "recall": tp / max(float(visible.sum()), 1.0),
        "kept_frac_of_valid": float(zb.sum()) / max(float(gt_valid.sum()), 1.0),
    }
    zrows = {}
    for k in main_keys:
        zk = zbuffer_visible(depths[k], K, R, t, valid[k])
        zrows[k] = {
            "kept": float(zk.sum()) / n_nonwater,
            "passim+l1": float(masked_mean(maps[(k, "passim+l1")], zk)),
            "ncc": float(masked_mean(maps[(k, "ncc")], zk)),
        }
    res["zbuf_rows"] = zrows
    return res


def fmt_table(headers, rows):
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(headers)]
    line = "| " + " | ".join(str(h).ljust(w) for h, w in zip(headers, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = [
        "| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) + " |"
        for r in rows
    ]
    return "\n".join([line, sep, *body])


def report(results):
    calm = [r for r in results if not r["name"].startswith("default")]
    groups = [("all scenes", results), ("calm scenes", calm)]
    print("\n## Scenes\n")
    print(
        fmt_table(
            [
                "scene",
                "ripple",
                "sunny",
                "h m",
                "pitch",
                "water",
                "sky/nonwater",
                "found",
                "visible",
                "∩ all scales",
            ],
            [
                [
                    r["name"],
                    f"{r['ripple']:.4f}",
                    r["sunny"],
                    f"{r['height']:.1f}",
                    f"{r['pitch']:.1f}",
                    f"{r['water_frac']:.2f}",
                    f"{r['sky_frac_of_nonwater']:.2f}",
                    f"{r['found_frac']:.2f}",
                    f"{r['visible_frac']:.2f}",
                    f"{r['common_frac']:.2f}",
                ]
                for r in results
            ],
        )
    )
    keys = list(results[0]["rows"])
    for title, rs in groups:
        print(
            f"\n## Fair pairwise comparison, {title} (n={len(rs)}): loss(depth) − loss(GT) on "
            "the pixels valid for BOTH (and solid); >0 = GT better; [GT better / scenes with "
            "≥50 shared px]; 'vis' = also visible in the reflection\n"
        )
        rows = []
        for k in keys:
            if k == "gt":
                continue
            row = [k, f"{np.mean([r['rows'][k]['pair_frac'] for r in rs]):.2f}"]
            for sub in ("common", "visible"):
                for v in ("passim+l1", "ssim+l1", "l1", "ncc"):
                    dd = [r["rows"][k][f"{sub}/{v}"] - r["rows"][k][f"{sub}gt/{v}"] for r in rs]
                    dd = [x for x in dd if np.isfinite(x)]
                    row.append(
                        f"{np.mean(dd):+.4f} [{sum(x > 0 for x in dd)}/{len(dd)}]" if dd else "n/a"
                    )
            rows.append(row)
        print(
            fmt_table(
                ["depth", "shared"] + [f"{s} {v}" for s in ("all", "vis") for v in VARIANTS], rows
            )
        )
    for title, rs in groups:
        for subset in ("own",):
            print(
                f"\n## Loss ({subset} valid set), mean over {title} (n={len(rs)}); "
                "[#scenes where this depth is the minimum among the gt/scaled/noisy rows]\n"
            )
            cand = [k for k in keys if subset == "own" or k not in ("gt+sky@max", "const(median)")]
            wins = {(k, v): 0 for k in keys for v in VARIANTS}
            for r in rs:
                for v in VARIANTS:
                    vals = {k: r["rows"][k][f"{subset}/{v}"] for k in cand}
                    wins[(min(vals, key=vals.get), v)] += 1
            rows = []
            for k in keys:
                if subset != "own" and k in ("gt+sky@max", "const(median)"):
                    continue
                row = [k]
                if subset == "own":
                    row.append(f"{np.mean([r['rows'][k]['valid_frac'] for r in rs]):.3f}")
                for v in VARIANTS:
                    m = np.mean([r["rows"][k][f"{subset}/{v}"] for r in rs])
                    row.append(f"{m:.4f} [{wins[(k, v)]}]")
                rows.append(row)
            hdr = ["depth"] + (["valid"] if subset == "own" else []) + list(VARIANTS)
            print(fmt_table(hdr, rows))
    print(
        "\n## Fine scale sweep (0.5..2, 25 log steps): argmin scale of the scene-mean curve "
        "(own: loss; common/visible: loss − GT loss on shared pixels), and #scenes whose own "
        "argmin lies within [0.9, 1.1]\n"
    )
    rows = []
    fs = np.array(results[0]["fine_scales"])
    for title, rs in groups:
        for subset in ("own", "common", "visible"):
            row = [f"{title} / {subset}"]
            for v in VARIANTS:
                curve = np.nanmean([r["curves"][f"{subset}/{v}"] for r in rs], 0)
                ok = sum(
                    0.9 <= fs[int(np.nanargmin(r["curves"][f"{subset}/{v}"]))] <= 1.1 for r in rs
                )
                row.append(f"{fs[int(np.nanargmin(curve))]:.2f} ({ok}/{len(rs)})")
            rows.append(row)
    print(fmt_table(["scenes / set"] + list(VARIANTS), rows))
    print("\n## Scene-mean loss on each depth's own valid set vs GT-depth scale (fine sweep)\n")
    rows = []
    for i, sc in enumerate(fs):
        rows.append(
            [
                f"{sc:.3f}",
                f"{np.mean([r['valid_curve'][i] for r in results]):.3f}",
                *(
                    f"{np.nanmean([r['curves'][f'own/{v}'][i] for r in results]):.4f}"
                    for v in VARIANTS
                ),
            ]
        )
    print(fmt_table(["scale", "valid", *VARIANTS], rows))
    print(
        "\n## Per-pixel oracle (passim+l1): mean pe at GT vs each pixel's best scale in the "
        "fine sweep (lower bound for a free depth), on GT-valid pixels\n"
    )
    rows = [
        [
            r["name"],
            *(
                f"{r['oracle'][p][0]:.3f} -> {r['oracle'][p][1]:.3f}"
                for p in ("all", "visible", "occluded")
            ),
        ]
        for r in results
    ]
    print(fmt_table(["scene", "all", "visible", "occluded"], rows))
    print(
        "\n## Per-scene argmin scale (passim+l1): own set / common / visible; valid frac at "
        "0.5, 1, 2\n"
    )
    rows = []
    i1 = int(np.argmin(np.abs(fs - 1)))
    for r in results:
        am = [
            fs[int(np.nanargmin(r["curves"][f"{s}/passim+l1"]))]
            for s in ("own", "common", "visible")
        ]
        vc = r["valid_curve"]
        rows.append(
            [
                r["name"],
                *(f"{a:.2f}" for a in am),
                f"{vc[0]:.2f}/{vc[i1]:.2f}/{vc[-1]:.2f}",
                f"{r['argmin_within_10pct']:.2f}",
                f"{r['argmin_at_ends']:.2f}",
            ]
        )
    print(
        fmt_table(
            [
                "scene",
                "own",
                "common",
                "visible",
                "valid 0.5/1/2",
                "px argmin∈[.9,1.1]",
                "px argmin at 0.5|2",
            ],
            rows,
        )
    )
    print("\n## Decomposition of the training-view GT loss (gt+sky@max, passim+l1)\n")
    rows = []
    for r in results:
        d = r["decomp"]
        rows.append(
            [
                r["name"],
                *(
                    f"{d[p]['frac_of_valid']:.2f} / {d[p]['pe']:.3f}"
                    for p in ("visible", "occluded", "sky")
                ),
                f"{r['sky_valid_frac']:.2f}",
            ]
        )
    print(
        fmt_table(
            ["scene", "visible frac / pe", "occluded frac / pe", "sky frac / pe", "sky px valid"],
            rows,
        )
    )
    print("\n## Sky pixels: passim+l1 on sky (valid sky fraction) vs the sky's depth\n")
    zs = list(results[0]["sky_pe"])
    rows = [
        [r["name"], *(f"{r['sky_pe'][z][0]:.3f} ({r['sky_pe'][z][1]:.2f})" for z in zs)]
        for r in results
    ]
    print(fmt_table(["scene", *zs], rows))
    print("\n## Affine fit warped(GT) ≈ a·real + b on visible pixels\n")
    rows = []
    for r in results:
        f = r["fits"]
        if "srgb" not in f:
            continue
        s, lin = f["srgb"], f["linear"]
        rows.append(
            [
                r["name"],
                f"{s['gain']:.2f}",
                f"{s['offset']:.3f}",
                f"{s['corr']:.2f}",
                f"{s['offset_over_mean_y']:.2f}",
                f"{lin['gain']:.3f}",
                f"{lin['offset']:.4f}",
                f"{lin['corr']:.2f}",
                f"{lin['offset_over_mean_y']:.2f}",
                f"{f['fresnel_mean']:.3f}",
                f"{f['fresnel_srgb_gain']:.2f}",
            ]
        )
    print(
        fmt_table(
            [
                "scene",
                "sRGB a",
                "b",
                "r",
                "b/mean",
                "linear a",
                "b",
                "r",
                "b/mean",
                "Fresnel F",
                "F^(1/2.4)",
            ],
            rows,
        )
    )
    print("\n## z-buffer occlusion mask from the depth itself (no GT): vs GT visibility\n")
    rows = [
        [
            r["name"],
            f"{r['zbuf']['precision']:.2f}",
            f"{r['zbuf']['recall']:.2f}",
            f"{r['zbuf']['kept_frac_of_valid']:.2f}",
        ]
        for r in results
    ]
    print(fmt_table(["scene", "precision", "recall", "kept/valid"], rows))
    print(
        "\n## Loss with the z-buffer mask applied to each depth's own valid set (training view)"
        "; mean over scenes [#min among gt/scaled/noisy]\n"
    )
    rows = []
    cand = [k for k in keys if k not in ("gt+sky@max", "const(median)")]
    for title, rs in groups:
        wins = {(k, v): 0 for k in keys for v in ("passim+l1", "ncc")}
        for r in rs:
            for v in ("passim+l1", "ncc"):
                vals = {k: r["zbuf_rows"][k][v] for k in cand}
                wins[(min(vals, key=vals.get), v)] += 1
        for k in keys:
            rows.append(
                [
                    title,
                    k,
                    f"{np.mean([r['zbuf_rows'][k]['kept'] for r in rs]):.3f}",
                    *(
                        f"{np.mean([r['zbuf_rows'][k][v] for r in rs]):.4f} [{wins[(k, v)]}]"
                        for v in ("passim+l1", "ncc")
                    ),
                ]
            )
    print(fmt_table(["scenes", "depth", "kept", "passim+l1", "ncc"], rows))


def overfit(scene, init, loss_kind, steps=100, lr=0.05, penalty=0.35):
    """Optimise a free per-pixel log-depth (true pose) from ``init`` ("gt" or "const") with
    Adam and a small edge-aware smoothness. ``loss_kind``: "train" = DepthSystem's masked mean
    over valid pixels; "fixed" = every non-water pixel counts, invalid ones at a fixed cost
    ``penalty`` (no escape by invalidation) and pixels occluded by the z-buffer test at the
    same cost. Returns (final loss, GT loss under the same objective, AbsRel before, after)."""
    from reflectdepth.losses import edge_aware_smoothness

    img, gt, mask, K, n, d = tensors(scene)
    R, t = geometry.mirror_pose(n, d)
    keep = 1 - mask
    real = img * keep
    solid = (keep > 0) & (gt > 0)
    med = float(gt[solid].median())
    start = gt.clamp_min(1e-3) if init == "gt" else torch.full_like(gt, med)
    start = torch.where(solid, start, torch.full_like(gt, SKY_DEPTH * float(d)))
    logd = start.log().clone().requires_grad_(True)

    def objective(depth):
        D = depth * keep
        warped, valid = geometry.reflection_warp(img, D, K, R, t, mask)
        valid = valid * keep
        pe = photometric_error(real, warped * keep, "passim+l1", ALPHA, KERNEL)
        if loss_kind == "train":
            return masked_mean(pe, valid)
        with torch.no_grad():
            vis = zbuffer_visible(D, K, R, t, valid)
        cost = torch.where(vis > 0, pe, torch.full_like(pe, penalty))
        return masked_mean(cost, keep)

    def absrel(depth):
        p, g = depth[solid], gt[solid]
        p = p * g.median() / p.median()
        return float(((p - g).abs() / g).mean())

    with torch.no_grad():
        gt_fill = torch.where(solid, gt, torch.full_like(gt, SKY_DEPTH * float(d)))
        gt_loss = float(objective(gt_fill))
        before = absrel(start)
    opt = torch.optim.Adam([logd], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        depth = logd.exp()
        loss = objective(depth) + 1e-3 * edge_aware_smoothness(1 / depth, img)
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = float(objective(logd.exp()))
        after = absrel(logd.exp())
    return final, gt_loss, before, after


def report_overfit(specs, w, h, n_scenes):
    print(
        "\n## Free per-pixel depth optimised with the TRUE pose (100 Adam steps on "
        "log-depth, lr 0.05 or 0.005, smoothness 1e-3): loss vs the GT depth's loss under the "
        "same objective, and median-scaled AbsRel on solid non-water pixels\n"
    )
    rows = []
    for name, seed, o in specs[:n_scenes]:
        scene = render_scene(seed, w, h, **o)
        for lr in (0.05, 0.005):
            for kind in ("train", "fixed"):
                for init in ("gt", "const"):
                    final, gl, before, after = overfit(scene, init, kind, lr=lr)
                    rows.append(
                        [
                            name,
                            lr,
                            kind,
                            init,
                            f"{gl:.4f}",
                            f"{final:.4f}",
                            f"{before:.3f}",
                            f"{after:.3f}",
                        ]
                    )
    print(
        fmt_table(
            [
                "scene",
                "lr",
                "objective",
                "init",
                "GT loss",
                "final loss",
                "AbsRel init",
                "AbsRel final",
            ],
            rows,
        )
    )


def report_pyramid(pyr):
    print(
        "\n## Basin width: own-valid-set loss vs GT-depth scale at image-pyramid levels "
        "(mean over scenes; sky excluded); last row = constant depth\n"
    )
    keys = list(pyr[0][1])
    hdr, rows = ["scale"], []
    for f in pyr[0]:
        hdr += [f"1/{f} passim+l1", f"1/{f} ncc"]
    for k in keys:
        row = [k]
        for f in pyr[0]:
            for var in ("passim+l1", "ncc"):
                row.append(f"{np.mean([p[f][k][var] for p in pyr]):.4f}")
        rows.append(row)
    print(fmt_table(hdr, rows))


def report_counterfactual(cf):
    print("\n## Counterfactual water compositing (same scenes, re-rendered): mean over scenes\n")
    rows = []
    for label, res in cf.items():
        gt = np.mean([r["rows"]["gt"]["own/passim+l1"] for r in res])
        const = np.mean([r["rows"]["const(median)"]["own/passim+l1"] for r in res])
        gts = np.mean([r["rows"]["gt+sky@max"]["own/passim+l1"] for r in res])
        ncc_gt = np.mean([r["rows"]["gt"]["own/ncc"] for r in res])
        ncc_c = np.mean([r["rows"]["const(median)"]["own/ncc"] for r in res])
        vis = np.mean([r["decomp"]["visible"]["pe"] for r in res])
        occ = np.mean([r["decomp"]["occluded"]["pe"] for r in res])
        lin = [r["fits"]["linear"] for r in res if "linear" in r["fits"]]
        fs = np.array(res[0]["fine_scales"])
        i1 = int(np.argmin(np.abs(fs - 1)))
        near = np.mean(
            [
                0.5 * (r["curves"]["own/passim+l1"][i1 - 1] + r["curves"]["own/passim+l1"][i1 + 1])
                for r in res
            ]
        )
        wins = sum(
            r["rows"]["gt"]["own/passim+l1"] < r["rows"]["const(median)"]["own/passim+l1"]
            for r in res
        )
        rows.append(
            [
                label,
                f"{gt:.4f}",
                f"{gts:.4f}",
                f"{near:.4f}",
                f"{const:.4f}",
                f"{wins}/{len(res)}",
                f"{vis:.3f}",
                f"{occ:.3f}",
                f"{ncc_gt:.4f}",
                f"{ncc_c:.4f}",
                f"{np.mean([x['gain'] for x in lin]):.3f}",
                f"{np.mean([x['offset_over_mean_y'] for x in lin]):.2f}",
                f"{np.mean([x['corr'] for x in lin]):.2f}",
            ]
        )
    print(
        fmt_table(
            [
                "render",
                "gt",
                "gt+sky",
                "gt×(0.94|1.06)",
                "const",
                "gt<const",
                "pe vis",
                "pe occl",
                "ncc gt",
                "ncc const",
                "lin gain",
                "lin b/mean",
                "lin r",
            ],
            rows,
        )
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num", type=int, default=8, help="calm-water scenes (families cycled)")
    p.add_argument("--num-default", type=int, default=3, help="scenes with default random options")
    p.add_argument("--size", default="256x128", help="WxH")
    p.add_argument("--json", default=None, help="also write all numbers here")
    p.add_argument("--overfit", type=int, default=3, help="scenes for the free-depth overfit")
    p.add_argument(
        "--no-extras",
        action="store_true",
        help="skip the pyramid and counterfactual-render sections",
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    w, h = (int(v) for v in args.size.lower().split("x"))
    t0 = time.time()
    results = []
    for name, scene in scene_list(args.num, args.num_default, w, h):
        with torch.no_grad():
            results.append(analyse(name, scene))
    report(results)
    if not args.no_extras:
        specs = scene_specs(args.num, args.num_default)
        pyr = [pyramid_curves(render_scene(seed, w, h, **o)) for _, seed, o in specs]
        report_pyramid(pyr)
        cf = {"as generated": results}
        for label, kw in (
            ("body = 0", {"body": False}),
            ("body = 0, no haze", {"body": False, "haze": False}),
            (
                "perfect mirror F=1, body=0, no haze",
                {"body": False, "haze": False, "fresnel": False},
            ),
        ):
            with torch.no_grad():
                cf[label] = [
                    analyse(name, counterfactual_scene(seed, w, h, o, **kw))
                    for name, seed, o in specs
                ]
        report_counterfactual(cf)
        if args.overfit > 0:
            report_overfit(specs, w, h, args.overfit)
    print(
        f"\n{len(results)} scenes at {w}x{h}, kernel {KERNEL}, alpha {ALPHA}, "
        f"{time.time() - t0:.1f} s"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1, default=float)


if __name__ == "__main__":
    main()
