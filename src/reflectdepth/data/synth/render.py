"""The renderer: ray casting of primary and reflection rays, shading, water, tone mapping.

For every pixel ray: the first hit among the scene's primitives, the terrain and the water
plane (``tracer.trace``). A solid hit is shaded (procedural texture, Lambert sun with cast
shadows, hemispherical sky light, ambient occlusion, aerial haze); a ray that escapes shows
the sky (depth 0). A water hit gets the plane's depth and mask 1, and the colour
``F(θ)·L_reflected + (1 - F(θ))·body``: ``L_reflected`` comes from a second ray that starts at
the water point, reflected about the (optionally rippled) normal and traced through the same
scene with the same tracer; ``F`` is Schlick's Fresnel for water (n = 1.33, 2 % at normal
incidence, rising towards grazing angles); ``body`` is the dark water colour lit by the sky.
For calm water the reflection is therefore exactly the virtual camera's view of DESIGN.md §2.
Ripples tilt the reflection normal by a smooth noise field (slope std ``Water.ripple``), so
the reflection drifts by a few pixels while the GT depth stays the flat plane.

Silhouette pixels (where the hit object differs from a neighbour's, in the image or in its
reflection) are re-rendered with four sub-pixel rays and averaged (edge anti-aliasing); depth
and mask come from the pixel centre. Linear radiance is exposed from the image's log-average
luminance, rolled off above 0.8 and encoded as sRGB.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from reflectdepth.data.synth import noise
from reflectdepth.data.synth.materials import FoliageMaterial, Hits
from reflectdepth.data.synth.scenes import Scene
from reflectdepth.data.synth.tracer import MISS, WATER, occluded, trace

MAX_DEPTH = 120.0
WATER_R0 = ((1.33 - 1.0) / (1.33 + 1.0)) ** 2
"""Fresnel reflectance of water at normal incidence (Schlick's R0 for n = 1.33, ~0.02)."""
_PIXEL_CELL = 8.0  # bin size (pixels) for culling primary and reflection rays
AA_SAMPLES = 2
"""Extra rays per silhouette pixel (besides its centre) for edge anti-aliasing."""


@dataclass
class _Pass:
    """Per-ray results of one batch of pixel rays (flat arrays, length n)."""

    radiance: np.ndarray  # (3, n) linear
    depth: np.ndarray  # (n,) z-depth, 0 = sky
    reflection_depth: np.ndarray  # (n,) virtual-camera z of the reflected point, 0 = none
    water: np.ndarray  # (n,) bool
    key: np.ndarray  # (n,) int: what the pixel shows (object id, or reflected id for water)
    extra: dict = field(default_factory=dict)


def _groups(ids: np.ndarray):
    """Yield ``(id, indices)`` for each distinct value of ``ids``."""
    if ids.size == 0:
        return
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    cuts = np.nonzero(np.diff(sorted_ids))[0] + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [ids.size]])
    for s, e in zip(starts, ends, strict=True):
        yield int(sorted_ids[s]), order[s:e]


@functools.lru_cache(maxsize=1)
def _ripple_grad_std() -> float:
    g = np.mgrid[0:200, 0:200].reshape(2, -1).astype(np.float32) * 0.173
    return float(noise.fbm_grad(g[0], g[1], 3, 0.55).std())


def ripple_normals(scene: Scene, X: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Unit water normals ``(3, n)`` (upward, heading frame) at water points ``X`` (3, n);
    ``footprint`` (n,) metres per pixel there. Calm water gives exactly (0, -1, 0)."""
    n = X.shape[1]
    w = scene.water
    normal = np.zeros((3, n), np.float32)
    normal[1] = -1.0
    if w.ripple <= 0 or n == 0:
        return normal
    c, s = np.float32(np.cos(w.wind)), np.float32(np.sin(w.wind))
    la, lb = np.float32(0.6 * w.wavelength), np.float32(1.6 * w.wavelength)
    a = (c * X[0] + s * X[2]) / la + w.seed
    b = (-s * X[0] + c * X[2]) / lb
    g = noise.fbm_grad(a, b, 3, 0.55, footprint=footprint / la)
    ga, gb = g[:, 0], g[:, 1] * (la / lb)
    k = np.float32(w.ripple / _ripple_grad_std())
    normal[0] = -k * (c * ga - s * gb)
    normal[2] = -k * (s * ga + c * gb)
    return normal / np.linalg.norm(normal, axis=0, keepdims=True)


def _bounds(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    if not scene.prims:
        return np.zeros((3, 0)), np.zeros(0)
    centres = np.stack([p.centre for p in scene.prims], 1)
    radii = np.array([p.radius for p in scene.prims])
    return centres, radii


def _shade(scene: Scene, X, D, hid, t_seg, t_total, shadows: bool) -> np.ndarray:
    """Radiance (3, n) of solid hits ``X`` seen along ``D``, hazed over ``t_seg``."""
    n = X.shape[1]
    rad = np.zeros((3, n), np.float32)
    if n == 0:
        return rad
    N = np.zeros((3, n), np.float32)
    uvw = np.zeros((3, n), np.float32)
    mat_id = np.zeros(n, np.int32)
    n_prims = len(scene.prims)
    for pid, idx in _groups(hid):
        if pid == n_prims:
            N[:, idx] = scene.terrain.normal(X[:, idx])
            mat_id[idx] = scene.terrain.material
        else:
            prim = scene.prims[pid]
            N[:, idx], uvw[:, idx] = prim.surface(X[:, idx], D[:, idx])
            mat_id[idx] = prim.material
    facing = (N * D).sum(0)
    N = np.where(facing[None, :] > 0, -N, N)
    f = scene.camera.K[0, 0]
    # footprint (m/pixel), widened towards grazing views, where a pixel covers a long strip
    fp = (t_total / f / np.sqrt(np.maximum(np.abs(facing), 0.15))).astype(np.float32)
    albedo = np.zeros((3, n), np.float32)
    Ns = np.zeros((3, n), np.float32)
    occ = np.ones(n, np.float32)
    wrap = np.zeros(n, np.float32)
    for mid, idx in _groups(mat_id):
        m = scene.materials[mid]
        a, ns, o = m.shade(Hits(X[:, idx], N[:, idx], uvw[:, idx], fp[idx], D[:, idx]))
        albedo[:, idx], Ns[:, idx], occ[idx] = a, ns, o
        if isinstance(m, FoliageMaterial):
            wrap[idx] = 0.4
    light = scene.light
    L = light.sun_dir.astype(np.float32)
    ndl = (Ns * L[:, None]).sum(0)
    ndl = np.clip((ndl + wrap) / (1 + wrap), 0, 1)
    # geometric normal must face the sun too (no light through solid walls)
    ndl = np.where((N * L[:, None]).sum(0) > -0.2 * wrap, ndl, 0.0)
    if shadows and light.sunny:
        lit = np.nonzero(ndl > 0)[0]
        if lit.size:
            ndl[lit] *= 1.0 - 0.92 * _shadowed(scene, X[:, lit], N[:, lit])
    up = -Ns[1]
    amb = light.sky_ambient[:, None] * (0.55 + 0.45 * up) + light.ground_ambient[:, None] * (
        0.45 - 0.45 * up
    )
    rad = albedo * (light.sun[:, None] * ndl[None, :] + amb * occ[None, :])
    return _haze(scene, rad, t_seg)


def _shadowed(scene: Scene, X, N) -> np.ndarray:
    """1.0 where the sun is blocked by a primitive (terrain casts no shadows), else 0."""
    L = scene.light.sun_dir.astype(np.float64)
    e1 = np.cross(L, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(L, e1)
    # offset off the surface; a function of the point only, so both views agree
    bias = (0.02 + 0.002 * np.linalg.norm(X, axis=0)).astype(np.float32)
    orig = X + N * bias[None, :]
    D = np.broadcast_to(L.astype(np.float32)[:, None], X.shape)
    basis = np.stack([e1, e2]).astype(np.float32)
    cull = basis @ orig
    centres, radii = _bounds(scene)
    if radii.size == 0:
        return np.zeros(X.shape[1], np.float32)
    cc = basis.astype(np.float64) @ centres
    boxes = np.stack([cc[0] - radii, cc[0] + radii, cc[1] - radii, cc[1] + radii], 1)
    # only objects on the sun's side can block: drop boxes behind every point
    return occluded(scene.prims, orig, np.ascontiguousarray(D), cull, boxes, cell=0.25).astype(
        np.float32
    )


def _haze(scene: Scene, rad: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.exp(-np.asarray(t, np.float32) / np.float32(scene.haze_distance))[None, :]
    return rad * T + scene.sky.haze[:, None] * (1 - T)


def _render_rays(scene: Scene, u: np.ndarray, v: np.ndarray, shadows: bool) -> _Pass:
    """Trace, shade and compose pixel rays through (u, v) (flat float arrays)."""
    cam = scene.camera
    D, dz = cam.pixel_rays(u, v)
    n = D.shape[1]
    h = np.float32(cam.height_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_w = np.where(D[1] > 1e-6, h / D[1], np.inf).astype(np.float32)
        reach = np.hypot(t_w * D[0], t_w * D[2]) <= scene.r_max
    t_w = np.where(reach, t_w, np.inf).astype(np.float32)
    id0 = np.where(np.isfinite(t_w), WATER, MISS).astype(np.int32)
    centres, radii = _bounds(scene)
    cull = np.stack([np.asarray(u, np.float32).ravel(), np.asarray(v, np.float32).ravel()])
    boxes = cam.bboxes(centres, radii)
    origin = np.zeros((3, 1), np.float32)
    t, hid = trace(scene.prims, scene.terrain, origin, D, cull, boxes, t_w, id0, _PIXEL_CELL)

    rad = np.zeros((3, n), np.float32)
    key = hid.astype(np.int64)
    sky = hid == MISS
    f = cam.K[0, 0]
    if sky.any():
        rad[:, sky] = scene.sky.radiance(D[:, sky], 1.0 / f)
    solid = np.nonzero(~sky & (hid != WATER))[0]
    X = D[:, solid] * t[solid]
    rad[:, solid] = _shade(scene, X, D[:, solid], hid[solid], t[solid], t[solid], shadows)

    wi = np.nonzero(hid == WATER)[0]
    extra: dict = {}
    refl_depth = np.zeros(n, np.float32)
    if wi.size:
        Dw = D[:, wi]
        P = Dw * t[wi]
        cos_flat = np.clip(Dw[1], 1e-4, 1)
        fp_w = t[wi] / f / np.sqrt(cos_flat)
        nrm = ripple_normals(scene, P, fp_w)
        cos_i = np.clip(-(Dw * nrm).sum(0), 0, 1)
        R = Dw + 2 * cos_i[None, :] * nrm
        R[1] = np.minimum(R[1], -2e-3)
        R /= np.linalg.norm(R, axis=0, keepdims=True)
        cy = cam.K[1, 2]
        cull_r = np.stack([cull[0, wi], np.float32(2 * cy) - cull[1, wi]])
        vboxes = cam.virtual_bboxes(centres, radii)
        if scene.water.ripple > 0:
            far = cam.virtual_pixels(P + 1e4 * R)
            drift = np.abs(far - cull_r)
            margin = float(np.nanmax(drift)) if np.isfinite(drift).any() else 0.0
            margin = min(margin, 0.25 * cam.width) + 1.0
            vboxes = vboxes + np.array([-margin, margin, -margin, margin])
        inf = np.full(wi.size, np.inf, np.float32)
        miss = np.full(wi.size, MISS, np.int32)
        t_r, hid_r = trace(scene.prims, scene.terrain, P, R, cull_r, vboxes, inf, miss, _PIXEL_CELL)
        L = np.zeros((3, wi.size), np.float32)
        rs = hid_r == MISS
        if rs.any():
            L[:, rs] = scene.sky.radiance(R[:, rs], 1.0 / f)
        rsol = np.nonzero(~rs)[0]
        if rsol.size:
            Xr = P[:, rsol] + R[:, rsol] * t_r[rsol]
            refl_depth[wi[rsol]] = cam.virtual_depth(Xr)
            L[:, rsol] = _shade(
                scene, Xr, R[:, rsol], hid_r[rsol], t_r[rsol], t_r[rsol] + t[wi[rsol]], shadows
            )
        fresnel = WATER_R0 + (1 - WATER_R0) * (1 - cos_i) ** 5
        light = scene.light
        body_light = light.sky_ambient.mean() + 0.3 * light.sun.mean() * max(
            np.sin(np.radians(light.sun_elevation_deg)), 0.0
        ) * float(light.sunny)
        body = scene.water.body[:, None] * np.float32(body_light)
        water_rad = fresnel[None, :] * L + (1 - fresnel[None, :]) * body
        rad[:, wi] = _haze(scene, water_rad, t[wi])
        key[wi] = 100000 + hid_r
        extra = dict(fresnel=fresnel, reflected_id=hid_r)

    depth = np.where(hid == MISS, 0.0, t * dz).astype(np.float32)
    depth[depth > MAX_DEPTH] = 0.0
    return _Pass(rad, depth, refl_depth, hid == WATER, key, extra)


def _edges(key: np.ndarray, lum: np.ndarray, contrast: float = 0.06) -> np.ndarray:
    """Pixels (H, W) bool next to a 4-neighbour that shows a different object *and* differs
    in log-luminance by more than ``contrast`` (edges between similar colours need no
    anti-aliasing)."""
    e = np.zeros(key.shape, bool)
    loglum = np.log(lum + 1e-3)
    dv = (key[1:] != key[:-1]) & (np.abs(loglum[1:] - loglum[:-1]) > contrast)
    du = (key[:, 1:] != key[:, :-1]) & (np.abs(loglum[:, 1:] - loglum[:, :-1]) > contrast)
    e[1:] |= dv
    e[:-1] |= dv
    e[:, 1:] |= du
    e[:, :-1] |= du
    return e


def _tonemap(rad: np.ndarray, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H, W, 3) -> sRGB uint8 with a soft shoulder above 0.8 and dither."""
    x = rad * np.float32(exposure)
    over = x > 0.7
    x = np.where(over, 0.7 + 0.3 * (1 - np.exp(-(x - 0.7) / 0.3)), x)
    x = np.clip(x, 0, 1)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    srgb = srgb * 255.0 + rng.uniform(-0.5, 0.5, srgb.shape).astype(np.float32)
    return np.clip(np.rint(srgb), 0, 255).astype(np.uint8)


def render(
    scene: Scene,
    rng: np.random.Generator,
    antialias: bool = True,
    shadows: bool = True,
    blur: float = 0.6,
):
    """Render ``scene``: returns ``(rgb uint8 (H, W, 3), depth float32 (H, W), mask bool
    (H, W), info dict)``."""
    cam = scene.camera
    H, W = cam.height, cam.width
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    main = _render_rays(scene, u.ravel(), v.ravel(), shadows)
    rad = main.radiance.T.reshape(H, W, 3).copy()
    info: dict = {"edge_fraction": 0.0}
    if antialias:
        lum0 = rad @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        edges = _edges(main.key.reshape(H, W), lum0).ravel()
        ei = np.nonzero(edges)[0]
        info["edge_fraction"] = float(ei.size / edges.size)
        if ei.size:
            # with the centre, three distinct offsets along both axes (a rotated grid)
            offsets = np.array([[-1 / 3, 1 / 6], [1 / 3, -1 / 6], [-1 / 6, -1 / 3], [1 / 6, 1 / 3]])
            offsets = offsets[:AA_SAMPLES]
            k = len(offsets)
            su = (u.ravel()[ei][None, :] + offsets[:, :1].astype(np.float32)).ravel()
            sv = (v.ravel()[ei][None, :] + offsets[:, 1:].astype(np.float32)).ravel()
            sub = _render_rays(scene, su, sv, shadows).radiance.reshape(3, k, ei.size)
            flat = rad.reshape(-1, 3)
            flat[ei] = ((main.radiance[:, ei] + sub.sum(1)) / (k + 1)).T
    lum = rad @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    key = float(np.exp(np.mean(np.log(lum + 1e-3))))
    exposure = float(np.clip(0.13 / key, 0.3, 6.0))
    if blur > 0:  # the lens and sensor's point spread: real photos are not point-sampled
        rad = cv2.GaussianBlur(rad, (0, 0), blur)
    rgb = _tonemap(rad, exposure, rng)
    depth = main.depth.reshape(H, W)
    mask = main.water.reshape(H, W)
    info["exposure"] = exposure
    info["reflection_depth"] = main.reflection_depth.reshape(H, W)
    return rgb, depth, mask, info
