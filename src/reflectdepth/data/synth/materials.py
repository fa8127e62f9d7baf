"""Surface appearance: procedural albedo textures and shading normals, in linear RGB.

A material turns hit points into ``(albedo (3, n), normal (3, n), occlusion (n,))``: the
albedo carries the texture (grass patches, rock strata, bricks with mortar and per-brick
tint, plaster with stains, window grids with frames and sky-tinted glass, roof tiles, bark
furrows, wood grain, leafy clusters), the normal a bump perturbation, the occlusion a cheap
ambient-occlusion term (canopy interiors, wall bases, window recesses). Textures come from
``noise.fbm`` with the pixel footprint (metres per pixel at the hit) so distant texture fades
to its mean instead of aliasing. All colours are linear-light albedos in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflectdepth.data.synth import noise


@dataclass
class Hits:
    """Hit points to shade (n of them), heading frame.

    ``X`` (3, n) points, ``N`` (3, n) geometric normals, ``uvw`` (3, n) surface coordinates
    from the primitive, ``fp`` (n,) footprint (metres per pixel), ``D`` (3, n) ray directions.
    """

    X: np.ndarray
    N: np.ndarray
    uvw: np.ndarray
    fp: np.ndarray
    D: np.ndarray


def _c(rgb) -> np.ndarray:
    return np.asarray(rgb, np.float32)[:, None]


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Linear blend of colours a, b ((3, 1) or (3, n)) by weights w (n,)."""
    return a * (1 - w)[None, :] + b * w[None, :]


def _smooth(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


def _tint(col: np.ndarray, v: np.ndarray, amount: float) -> np.ndarray:
    """Multiply a colour by ``exp(amount·v)`` (v ~ unit noise): brightness variation."""
    return col * np.exp(np.float32(amount) * v)[None, :]


def _bump(N: np.ndarray, g3: np.ndarray, strength: float) -> np.ndarray:
    """Perturb unit normals ``N`` (3, n) by the tangential part of vectors ``g3`` (3, n)."""
    g = g3 - (g3 * N).sum(0, keepdims=True) * N
    n = N + np.float32(strength) * g
    return (n / np.linalg.norm(n, axis=0, keepdims=True)).astype(np.float32)


def _cover(f: np.ndarray, lo, hi, w: np.ndarray) -> np.ndarray:
    """Fraction of the box ``[f - w/2, f + w/2]`` inside ``[lo, hi]``: an anti-aliased pulse
    (``w`` = pixel footprint in the units of ``f``)."""
    w = np.maximum(w, 1e-6)
    return np.clip((np.minimum(f + 0.5 * w, hi) - np.maximum(f - 0.5 * w, lo)) / w, 0, 1)


def _periodic_cover(x: np.ndarray, period: float, lo: float, hi: float, w: np.ndarray):
    """Anti-aliased coverage of ``[lo, hi]`` (fractions of a cell) in a pattern repeating
    every ``period``, for positions ``x`` and footprints ``w`` (same units as ``x``); fades to
    the mean coverage when a cell shrinks below a pixel."""
    f = np.mod(x / period, 1.0)
    wn = w / period
    k = np.clip((wn - 0.25) * 3.0, 0, 1)  # cells of 4 px keep their pattern, 1.7 px none
    return (1 - k) * _cover(f, lo, hi, wn) + k * (hi - lo)


def _detail(fp: np.ndarray, size: float) -> np.ndarray:
    """1 while features of ``size`` metres span >= 4 pixels, fading to 0 at 1.5."""
    return np.clip((size / np.maximum(fp, 1e-6) - 1.5) * 0.4, 0, 1)


def _solid_noise(
    X: np.ndarray, scale: float, fp: np.ndarray, octaves: int, seed: float, fields: int = 4
):
    """3-D noise of points ``X`` (metres) with features ``scale`` metres apart: (n, fields)."""
    s = np.float32(1.0 / scale)
    return noise.solid(X * s + np.float32(seed), octaves, footprint=fp * s, fields=fields)


class Material:
    """Base class; ``shade(hits) -> (albedo, normal, occlusion)``."""

    def shade(self, h: Hits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError


@dataclass
class TerrainMaterial(Material):
    """Ground: wet band and sand/mud at the waterline, grass (two tones, patches, fine
    variation), woodland (dark, clumpy crowns) where the terrain carries its canopy layer,
    rock on steep slopes. ``cam_height`` converts heading-frame y to height."""

    cam_height: float
    grass: tuple
    grass2: tuple
    forest: tuple
    forest2: tuple
    rock: tuple
    sand: tuple
    wet: tuple
    woodland: np.ndarray  # (nz, nx) weight grid 0..1 of the terrain's canopy layer
    grid: tuple  # (x0, z0, res) of the forest grid, heading frame
    rock_slope: float  # 1 - n_up above which rock shows
    sand_height: float
    seed: float

    def shade(self, h):
        X, N, fp = h.X, h.N, h.fp
        e = self.cam_height - X[1]
        slope = 1 + N[1]  # 1 - n_up
        big = noise.fbm(X[0] / 35 + self.seed, X[2] / 35, 3, footprint=fp / 35, fields=3)
        mid = noise.fbm(X[0] / 4 - self.seed, X[2] / 4, 3, footprint=fp / 4, offset=0.3)
        fine = noise.fbm(X[0] / 1.2 - self.seed, X[2] / 1.2, 4, footprint=fp / 1.2, offset=1.7)
        # grass: two tones in patches, variation at 4 m, 1 m and below
        col = _mix(_c(self.grass), _c(self.grass2), _smooth(-0.8, 1.0, big[:, 1] + 0.4 * mid[:, 0]))
        blades = noise.fbm(X[0] / 0.25 + self.seed, X[2] / 0.25, 3, footprint=fp / 0.25, fields=1)
        col = _tint(col, 0.15 * mid[:, 1] + 0.18 * fine[:, 0] + 0.22 * blades[:, 0], 1.0)
        # woodland: the canopy layer of the heightfield (dark, clumpy crowns, leafy bumps)
        x0, z0, res = self.grid
        fw = noise.remap(self.woodland, (X[0] - x0) / res, (X[2] - z0) / res, False)
        fw = _smooth(0.0, 0.3, fw)  # wherever the canopy layer has some height
        occ = np.ones_like(e)
        bump = np.zeros((2, e.size), np.float32)
        fi = np.nonzero(fw > 0.01)[0]
        if fi.size:
            # 3-D noise: the canopy's edges are steep, planar noise would streak there
            crowns = _solid_noise(X[:, fi], 1.6, fp[fi], 3, self.seed + 2.1, fields=3)
            fcol = _mix(_c(self.forest), _c(self.forest2), _smooth(-1.0, 1.0, big[fi, 2]))
            fcol = _tint(fcol, 0.8 * crowns[:, 0] + 0.3 * fine[fi, 1], 0.45)
            col[:, fi] = _mix(col[:, fi], fcol, fw[fi])
            occ[fi] = 1 - 0.45 * fw[fi] * np.clip(0.5 - 0.5 * crowns[:, 0], 0, 1)
            bump[:, fi] = (0.35 * fw[fi])[None, :] * crowns[:, 1:3].T
        # rock on steep ground
        rw = _smooth(self.rock_slope, self.rock_slope + 0.12, slope + 0.08 * mid[:, 3]) * (1 - fw)
        ri = np.nonzero(rw > 0.01)[0]
        if ri.size:  # 3-D texture: planar (x, z) noise would streak down steep faces
            rn = _solid_noise(X[:, ri], 1.5, fp[ri], 3, self.seed + 7.7, fields=2)
            rcol = _tint(_c(self.rock), 0.35 * rn[:, 0] + 0.2 * rn[:, 1], 1.0)
            col[:, ri] = _mix(col[:, ri], rcol, rw[ri])
        # sand / mud strip at the shoreline, wet darkening just above the water
        sw = 1 - _smooth(self.sand_height * 0.6, self.sand_height * 1.4, e + 0.15 * mid[:, 1])
        scol = _tint(_c(self.sand), 0.2 * fine[:, 3] + 0.15 * mid[:, 2], 1.0)
        col = _mix(col, scol, sw)
        wet = 1 - _smooth(0.04, 0.3, e)
        col = _mix(col, _c(self.wet), 0.8 * wet)
        # fine ground roughness
        bump += 0.04 * noise.fbm_grad(X[0] / 0.4, X[2] / 0.4, 2, footprint=fp / 0.4).T
        n = _bump(N, np.stack([bump[0], np.zeros_like(bump[0]), bump[1]]), 1.0)
        return col, n, occ.astype(np.float32)


@dataclass
class FoliageMaterial(Material):
    """Leaves: clusters (~``scale`` m) that vary in colour and are bumped strongly, so the sun
    picks out lumps; fine leaf texture with dark gaps; a dark interior (the inner core of a
    canopy primitive)."""

    leaf: tuple
    leaf2: tuple
    scale: float
    seed: float

    def shade(self, h):
        inner = h.uvw[0]
        cl = _solid_noise(h.X, self.scale, h.fp, 2, self.seed)
        lf = _solid_noise(h.X, 0.11, h.fp, 2, self.seed + 5.3)
        col = _mix(
            _c(self.leaf), _c(self.leaf2), _smooth(-1.2, 1.2, 0.6 * cl[:, 1] + 0.6 * lf[:, 2])
        )
        col = _tint(col, 0.2 * cl[:, 0] + 0.3 * lf[:, 0], 1.0)
        gaps = _smooth(-0.4, -1.1, lf[:, 1]) * _detail(h.fp, 0.11)
        g = np.stack(
            [cl[:, 2] + 0.5 * lf[:, 2], cl[:, 3] + 0.5 * lf[:, 3], cl[:, 0] + 0.5 * lf[:, 1]]
        )
        n = _bump(h.N, g, 0.55)
        occ = (
            (1 - 0.65 * gaps)
            * np.where(inner > 0.5, 0.65, 1.0)
            * (0.7 + 0.3 * _smooth(-1.0, 1.0, cl[:, 0]))
        )
        return col, n, occ.astype(np.float32)


@dataclass
class BarkMaterial(Material):
    """Tree bark: vertical furrows (noise stretched along the trunk)."""

    colour: tuple
    seed: float

    def shade(self, h):
        s, e = h.uvw[0], h.uvw[1]
        f = noise.fbm(s / 0.06 + self.seed, e / 0.6, 3, footprint=h.fp / 0.06)
        col = _tint(_c(self.colour), 0.5 * f[:, 0] + 0.2 * f[:, 1], 1.0)
        n = _bump(h.N, np.stack([f[:, 2], np.zeros_like(s), f[:, 3]]), 0.3)
        occ = 0.75 + 0.25 * _smooth(0.0, 1.5, e)
        return col, n, occ.astype(np.float32)


@dataclass
class RockMaterial(Material):
    """Rock: strata and blotches at two scales, dark cracks, moss on top, a dark wet band at
    the waterline."""

    colour: tuple
    colour2: tuple
    moss: tuple
    cam_height: float
    seed: float
    moss_amount: float = 0.3

    def shade(self, h):
        X, N, fp = h.X, h.N, h.fp
        big = _solid_noise(X, 1.0, fp, 3, self.seed)
        mid = _solid_noise(X, 0.3, fp, 2, self.seed + 3.1)
        col = _mix(
            _c(self.colour), _c(self.colour2), _smooth(-0.8, 0.8, big[:, 0] + 0.3 * mid[:, 0])
        )
        col = _tint(col, 0.25 * big[:, 1] + 0.15 * mid[:, 1], 1.0)
        crack = _smooth(0.06, 0.0, np.abs(mid[:, 2])) * _smooth(0.0, 0.8, big[:, 2])
        crack = crack * _detail(fp, 0.1)
        up = -N[1]
        mw = _smooth(0.4, 0.9, up + 0.35 * big[:, 3]) * self.moss_amount
        col = _mix(col, _tint(_c(self.moss), mid[:, 3], 0.3), mw)
        e = self.cam_height - X[1]
        col = col * (1 - 0.5 * (1 - _smooth(0.0, 0.3, e)))[None, :]
        g = np.stack(
            [big[:, 1] + 0.6 * mid[:, 1], big[:, 3] + 0.6 * mid[:, 3], big[:, 2] + 0.6 * mid[:, 0]]
        )
        n = _bump(N, g, 0.35)
        return col, n, (1 - 0.6 * crack).astype(np.float32)


@dataclass
class WoodMaterial(Material):
    """Weathered wood (posts, fences, jetty decks): grain along ``uvw[1]`` (height) for posts,
    along ``uvw[0]`` for planks; planks separated by dark gaps."""

    colour: tuple
    along: int  # 0: grain along uvw[0] (horizontal planks); 1: along uvw[1] (posts)
    seed: float
    plank: float = 0.0  # plank width (m) for decks; 0 = no gaps

    def shade(self, h):
        a, b = h.uvw[self.along], h.uvw[1 - self.along]
        if self.along == 0 and h.uvw.shape[0] > 2:
            b = np.where(np.abs(h.N[1]) > 0.7, h.X[2], b)
        f = noise.fbm(a / 0.8 + self.seed, b / 0.03, 3, footprint=h.fp / 0.03, fields=2)
        col = _tint(_c(self.colour), 0.35 * f[:, 0] + 0.15 * f[:, 1], 1.0)
        occ = np.ones_like(a)
        if self.plank > 0:
            occ = 0.35 + 0.65 * _periodic_cover(b, self.plank, 0.06, 0.94, h.fp)
        return col, h.N, occ.astype(np.float32)


@dataclass
class FacadeMaterial(Material):
    """Building wall: brick (courses, half-brick bond, mortar, per-brick tint) or plaster
    (stains, grime towards the base), with a window grid per floor — frames, sills, glass of
    varying darkness — and doors on the ground floor. Every pattern is filtered by the pixel
    footprint (coverage of a pixel-sized box), so it neither aliases nor differs between two
    views of the wall."""

    wall: tuple
    brick: bool
    floor_height: float
    window_spacing: float
    window_w: float
    window_h: float
    frame: tuple
    glass: tuple
    floors: int
    seed: float
    mortar: tuple = (0.45, 0.43, 0.40)

    def shade(self, h):
        s, e, width = h.uvw
        fp = h.fp
        n3 = noise.fbm(s / 3 + self.seed, e / 3, 3, footprint=fp / 3, fields=2)
        col = _c(self.wall) * np.ones_like(s)[None, :]
        if self.brick:
            bh, bw = 0.075, 0.23
            row = np.floor(e / bh)
            off = np.where(np.mod(row, 2) == 0, 0.0, 0.5 * bw)
            tint = noise.hash01(
                row, np.floor((s + off) / bw), np.full_like(row, int(self.seed * 100))
            )
            col = col * (1 + (0.5 * tint - 0.25) * _detail(fp, bh))[None, :]
            brick = _periodic_cover(s + off, bw, 0.05, 0.95, fp) * _periodic_cover(
                e, bh, 0.1, 0.9, fp
            )
            col = _mix(_c(self.mortar), col, brick)
        # weathering: patches, stains and vertical rain streaks
        stain = noise.fbm(s / 0.7 - self.seed, e / 0.7, 3, footprint=fp / 0.7, offset=0.4, fields=1)
        streak = noise.fbm(
            s / 0.35 + self.seed, e / 4.0, 3, footprint=fp / 0.35, offset=1.3, fields=1
        )
        col = _tint(col, 0.15 * n3[:, 0] + 0.1 * stain[:, 0] + 0.08 * streak[:, 0], 1.0)
        grime = (
            1
            - 0.3 * _smooth(1.5, 0.0, e)
            - 0.15 * _smooth(-0.5, 1.5, n3[:, 1]) * _smooth(2, 0, np.mod(e, self.floor_height))
        )
        col = col * grime[None, :]
        # windows: a centred grid on each wall face, floors 1.., doors on the ground floor
        wall_face = (np.abs(h.N[1]) < 0.5).astype(np.float32)
        sp, fh = self.window_spacing, self.floor_height
        nwin = np.maximum(np.floor(width / sp), 1)
        margin = 0.5 * (width - nwin * sp)
        ws = s - margin
        floor_i = np.floor(e / fh)
        in_grid = ((ws >= 0) & (ws < nwin * sp)).astype(np.float32) * wall_face
        hw = 0.5 * self.window_w / sp
        v0, v1 = 0.3, 0.3 + self.window_h / fh
        upper = ((floor_i >= 1) & (floor_i < self.floors)).astype(np.float32)
        fr_u, fr_v = 0.07 / sp, 0.07 / fh
        win = _periodic_cover(ws, sp, 0.5 - hw, 0.5 + hw, fp) * _periodic_cover(e, fh, v0, v1, fp)
        glass = _periodic_cover(ws, sp, 0.5 - hw + fr_u, 0.5 + hw - fr_u, fp) * _periodic_cover(
            e, fh, v0 + fr_v, v1 - fr_v, fp
        )
        win, glass = win * in_grid * upper, glass * in_grid * upper
        lit = noise.hash01(np.floor(ws / sp), floor_i, np.full_like(ws, int(self.seed * 37)))
        lit = 0.6 + 0.8 * (0.5 + (lit - 0.5) * _detail(fp, sp))
        gcol = _c(self.glass) * lit[None, :] * (0.8 + 0.4 * np.mod(e, fh) / fh)[None, :]
        col = _mix(col, _c(self.frame), win - glass)
        col = _mix(col, gcol, glass)
        door = _periodic_cover(ws, sp, 0.3, 0.7, fp) * _periodic_cover(e, fh, 0.0, 0.75, fp)
        door = door * in_grid * (floor_i == 0) * (lit > 1.0)
        col = _mix(col, _c(self.glass) * 0.6, door)
        occ = 1 - 0.35 * glass - 0.4 * door
        return col.astype(np.float32), h.N, occ.astype(np.float32)


@dataclass
class RoofMaterial(Material):
    """Roof tiles or slates: courses across the slope, per-tile tint, moss/grime noise."""

    colour: tuple
    seed: float

    def shade(self, h):
        s, e = h.uvw[0], h.uvw[1]
        row = np.floor(e / 0.18)
        tint = noise.hash01(
            row, np.floor((s + 0.15 * np.mod(row, 2)) / 0.3), np.full_like(row, int(self.seed * 77))
        )
        n3 = noise.fbm(s / 2 + self.seed, e / 2, 3, footprint=h.fp / 2, fields=1)
        col = _c(self.colour) * (1 + (0.45 * tint - 0.22) * _detail(h.fp, 0.18))[None, :]
        col = _tint(col, 0.25 * n3[:, 0], 1.0)
        course = _periodic_cover(e, 0.18, 0.18, 1.0, h.fp)
        occ = 0.6 + 0.4 * course
        return col.astype(np.float32), h.N, occ.astype(np.float32)


@dataclass
class StoneMaterial(Material):
    """Dressed stone blocks (quay walls, bridge piers): large blocks, joints, weathering,
    dark wet band at the waterline."""

    colour: tuple
    cam_height: float
    seed: float

    def shade(self, h):
        s, e = h.uvw[0], h.uvw[1]
        bh, bw = 0.45, 0.9
        row = np.floor(e / bh)
        off = np.where(np.mod(row, 2) == 0, 0.0, 0.5 * bw)
        tint = noise.hash01(row, np.floor((s + off) / bw), np.full_like(row, int(self.seed * 13)))
        n3 = noise.fbm(s / 0.7 + self.seed, e / 0.7, 4, footprint=h.fp / 0.7, fields=2)
        col = _c(self.colour) * (1 + (0.35 * tint - 0.17) * _detail(h.fp, bh))[None, :]
        col = _tint(col, 0.25 * n3[:, 0], 1.0)
        block = _periodic_cover(s + off, bw, 0.03, 0.97, h.fp) * _periodic_cover(
            e, bh, 0.05, 0.95, h.fp
        )
        occ = 0.5 + 0.5 * block
        height = self.cam_height - h.X[1]
        wet = 1 - _smooth(0.0, 0.5 + 0.2 * n3[:, 1], height)
        col = col * (1 - 0.6 * wet)[None, :]
        return col.astype(np.float32), h.N, occ.astype(np.float32)
