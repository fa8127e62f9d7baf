"""Heightfield terrain: ground around the water, ray-marched in a vectorised way.

The terrain is a height grid ``H`` (metres above the water, negative under it) over the
heading frame's horizontal plane, bilinearly interpolated (``cv2.remap``). A ray is marched
only over the part of its path that can meet land (between the land's bounding heights and
radii), with ``steps`` uniform samples at once for every ray, then the first crossing is
refined by bisection. Heights beyond ``r_max`` (horizontal distance from the camera) are
"nothing" (far below the water), so all terrain depth stays within ~120 m; rays that pass over
the far edge see the distant landscape of the sky model (depth 0).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from reflectdepth.data.synth import kernels
from reflectdepth.data.synth.noise import remap

NOWHERE = -1000.0
"""Grid height of cells outside the terrain (no ray can go below it)."""
STEP_BUCKETS = (6, 12, 20, 32)
AZ_BIN = np.radians(0.5)


def _previous_bucket(s: int) -> int:
    i = STEP_BUCKETS.index(s)
    return STEP_BUCKETS[i - 1] if i else 0


AZ_SLACK = 3


class Terrain:
    """Height grid ``heights`` (nz, nx) float32 metres above the water over
    ``x = x0 + i·res``, ``z = z0 + j·res`` (heading frame), seen from a camera ``cam_height``
    above the water. ``material`` indexes the scene's material table."""

    def __init__(self, heights, x0, z0, res, cam_height, r_max, material: int):
        h = np.asarray(heights, np.float32).copy()
        h[0, :] = h[-1, :] = h[:, 0] = h[:, -1] = NOWHERE
        self.heights = h
        self.x0, self.z0, self.res = np.float32(x0), np.float32(z0), np.float32(res)
        self.cam_height = np.float32(cam_height)
        self.r_max = float(r_max)
        self.material = material
        gz, gx = np.gradient(np.where(h > NOWHERE / 2, h, 0.0).astype(np.float32), res)
        self.grad = np.stack([gx, gz], -1).astype(np.float32)
        land = h > 0
        self.h_max = float(h[land].max()) if land.any() else 0.0
        zz, xx = np.mgrid[0 : h.shape[0], 0 : h.shape[1]]
        gx, gz = x0 + xx * res, z0 + zz * res
        r = np.hypot(gx, gz)
        self.r_min = float(r[land].min()) if land.any() else np.inf
        # Per-azimuth bounds (seen from the camera): nearest land and highest land in each
        # AZ_BIN-wide sector, widened by the angular size of a cell at the nearest land, plus
        # AZ_SLACK bins for reflection rays whose azimuth drifts (ripples).
        nb = int(np.ceil(2 * np.pi / AZ_BIN))
        b = ((np.arctan2(gx, gz) + np.pi) / AZ_BIN).astype(np.int64) % nb
        r_bin = np.full(nb, np.inf)
        h_bin = np.zeros(nb)
        tan_c = np.full(nb, -np.inf)
        tan_v = np.full(nb, -np.inf)
        rl = np.maximum(r[land], 1e-3)
        np.minimum.at(r_bin, b[land], r[land])
        np.maximum.at(h_bin, b[land], h[land])
        # steepest elevation slope of land seen from the camera and from its mirror image
        # (the virtual camera, 2h below it), for culling rays that pass above all land
        np.maximum.at(tan_c, b[land], (h[land] - cam_height + 0.5 * res) / rl)
        np.maximum.at(tan_v, b[land], (h[land] + cam_height + 0.5 * res) / rl)
        k = int(np.ceil(0.75 * res / max(self.r_min, res) / AZ_BIN)) + AZ_SLACK
        self.az_rmin = minimum_filter1d(r_bin, 2 * k + 1, mode="wrap").astype(np.float32)
        self.az_hmax = maximum_filter1d(h_bin, 2 * k + 1, mode="wrap").astype(np.float32)
        self.az_tan_cam = maximum_filter1d(tan_c, 2 * k + 1, mode="wrap").astype(np.float32)
        self.az_tan_virt = maximum_filter1d(tan_v, 2 * k + 1, mode="wrap").astype(np.float32)

    def height(self, x: np.ndarray, z: np.ndarray, exact: bool = False) -> np.ndarray:
        """Interpolated height (metres above the water) at heading-frame ``(x, z)``.

        ``cv2.remap`` (fast) quantises the position to 1/32 cell, which leaves terraces of a
        few centimetres on steep ground; ``exact=True`` interpolates in float (used to refine
        hits, so hit points lie on the smooth bilinear surface)."""
        gx = (x - self.x0) / self.res
        gz = (z - self.z0) / self.res
        if not exact:
            return remap(self.heights, gx, gz, False)
        nz, nx = self.heights.shape
        gx = np.clip(np.asarray(gx, np.float32).ravel(), 0, nx - 1.001)
        gz = np.clip(np.asarray(gz, np.float32).ravel(), 0, nz - 1.001)
        ix, iz = gx.astype(np.int64), gz.astype(np.int64)
        fx, fz = gx - ix, gz - iz
        flat = self.heights.ravel()
        i00 = iz * nx + ix
        top = flat[i00] * (1 - fx) + flat[i00 + 1] * fx
        bottom = flat[i00 + nx] * (1 - fx) + flat[i00 + nx + 1] * fx
        return top * (1 - fz) + bottom * fz

    def gradient(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``(N, 2)`` = (dH/dx, dH/dz), interpolated."""
        return remap(self.grad, (x - self.x0) / self.res, (z - self.z0) / self.res, False)

    def normal(self, X: np.ndarray) -> np.ndarray:
        """Outward (upward) unit normals ``(3, N)`` at surface points ``X`` (3, N)."""
        g = self.gradient(X[0], X[2])
        n = np.stack([-g[:, 0], -np.ones(len(g), np.float32), -g[:, 1]])
        return (n / np.linalg.norm(n, axis=0, keepdims=True)).astype(np.float32)

    def _interval(self, orig: np.ndarray, D: np.ndarray, t_max: np.ndarray):
        """Per ray, the parameter range that can meet land: below the highest land and beyond
        the nearest land of the ray's azimuth sector (conservative), within ``r_max``, below
        ``t_max``. Rays must start at the camera or on the water in the same vertical plane
        through the camera as their direction, up to ``AZ_SLACK`` bins (reflection rays)."""
        h = self.cam_height
        shape = D[1].shape
        nb = self.az_rmin.size
        az_d = np.arctan2(D[0], D[2])
        if (
            orig.shape[1] == 1 and float(np.hypot(orig[0, 0], orig[2, 0])) <= 1e-3
        ):  # all at the camera
            oy = orig[1]
            o_r = np.zeros(shape, np.float32)
            at_camera = np.ones(shape, bool)
            sector = at_camera
            start = az_d
        else:
            ox, oy, oz = (np.broadcast_to(orig[i], shape) for i in range(3))
            o_r = np.hypot(ox, oz)
            at_camera = o_r <= 1e-3
            # azimuth sector: that of the start point (reflection rays) or of the direction
            start = np.where(at_camera, az_d, np.arctan2(ox, oz))
            drift = az_d - start
            drift = np.abs(
                drift - np.float32(2 * np.pi) * np.floor(drift / np.float32(2 * np.pi) + 0.5)
            )
            sector = at_camera | (drift < (AZ_SLACK - 1) * AZ_BIN)
        b = ((start + np.float32(np.pi)) * np.float32(1 / AZ_BIN)).astype(np.int64) % nb
        r_near = np.where(sector, self.az_rmin[b], np.float32(self.r_min))
        h_top = np.where(sector, self.az_hmax[b], np.float32(self.h_max))
        dy = D[1]
        y_top = h - h_top  # heading-frame y of the highest land in the sector
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = (y_top - oy) / dy  # crossing of the top of the land
            t_water = (h - oy) / dy
        above = oy < y_top
        down = dy > 0
        lo = np.where(above, np.where(down, t_top, np.inf), 0.0)
        hi = np.where(down, t_water, np.where(above, -np.inf, np.where(dy < 0, t_top, np.inf)))
        d_r = np.maximum(np.hypot(D[0], D[2]), 1e-6)
        # Rays above every land point of the sector: from the camera, a ray of slope σ meets
        # land only if σ <= (H - h)/r somewhere; from the water (a reflection ray), only if
        # min(σ, h/r_start) <= (H + h)/r (its points seen from the virtual camera).
        slope = -dy / d_r
        on_water = ~at_camera & (np.abs(oy - h) < 1e-2)
        slope_v = np.minimum(slope, h / np.maximum(o_r, 1e-3))
        above_land = sector & (
            (at_camera & (slope > self.az_tan_cam[b]))
            | (on_water & (slope_v > self.az_tan_virt[b]))
        )
        lo = np.where(above_land, np.inf, lo)
        lo = np.maximum(lo, (r_near - o_r) / d_r)
        hi = np.minimum(hi, (self.r_max + o_r) / d_r)
        hi = np.minimum(hi, t_max)
        return np.maximum(lo, 0.0).astype(np.float32), hi.astype(np.float32)

    def _gap(self, orig, D, t, exact: bool = False):
        """Ray height above the terrain at parameters ``t`` (same shape as ``D[0]``)."""
        x = orig[0] + t * D[0]
        y = orig[1] + t * D[1]
        z = orig[2] + t * D[2]
        return (self.cam_height - y) - self.height(x, z, exact).reshape(t.shape)

    def _march(self, orig, D, lo, hi, todo, s, t_out):
        """March rays ``todo`` with ``s`` uniform steps over [lo, hi], bisect the first
        crossing, write hits into ``t_out``: ``kernels.terrain_march``, compiled and
        bit-identical to :meth:`_march_reference`."""
        if not kernels.enabled():
            return self._march_reference(orig, D, lo, hi, todo, s, t_out)
        kernels.terrain_march(
            self.heights, self.x0, self.z0, self.res, self.cam_height,
            np.ascontiguousarray(orig, np.float32), np.ascontiguousarray(D, np.float32),
            lo, hi, todo, s, t_out,
        )  # fmt: skip

    def _march_reference(self, orig, D, lo, hi, todo, s, t_out):
        """:meth:`_march` in NumPy, all rays of a chunk stepped at once (the reference)."""
        frac = (np.arange(s + 1, dtype=np.float32) / s)[None, :]
        for start in range(0, todo.size, 8192):
            idx = todo[start : start + 8192]
            Oi = orig if orig.shape[1] == 1 else orig[:, idx]
            Di = D[:, idx]
            a, b = lo[idx], hi[idx]
            ts = a[:, None] + (b - a)[:, None] * frac  # (m, s+1)
            gap = self._gap(Oi[:, :, None], Di[:, :, None], ts)
            below = gap < 0
            first = np.argmax(below, axis=1)
            hit = below[np.arange(idx.size), first]
            if not hit.any():
                continue
            rows = np.nonzero(hit)[0]
            k = first[rows]
            t_hi = ts[rows, k]
            t_lo = ts[rows, np.maximum(k - 1, 0)]
            Oh = Oi if Oi.shape[1] == 1 else Oi[:, rows]
            Dh = Di[:, rows]
            for _ in range(7):
                mid = 0.5 * (t_lo + t_hi)
                under = self._gap(Oh, Dh, mid, exact=True) < 0
                t_hi = np.where(under, mid, t_hi)
                t_lo = np.where(under, t_lo, mid)
            t_out[idx[rows]] = t_hi

    def intersect(self, orig: np.ndarray, D: np.ndarray, t_max: np.ndarray, tmin: float = 1e-3):
        """First terrain hit ``t`` (N,) along unit rays (``inf`` if none before ``t_max``)."""
        n = D.shape[1]
        t_out = np.full(n, np.inf, np.float32)
        lo, hi = self._interval(orig, D, t_max)
        lo = np.maximum(lo, tmin)
        todo = np.nonzero(hi > lo)[0]
        if todo.size == 0:
            return t_out
        # march step: ~4 % of the distance (0.5 .. 4 m); rays go in buckets of equal step count
        length = hi[todo] - lo[todo]
        step = np.clip(0.04 * (lo[todo] + 0.5 * length), 0.5, 4.0)
        need = np.ceil(length / step)
        for s in STEP_BUCKETS:
            last = s == STEP_BUCKETS[-1]
            sel = (
                todo[(need <= s) & (need > _previous_bucket(s))]
                if not last
                else todo[need > _previous_bucket(s)]
            )
            if sel.size:
                self._march(orig, D, lo, hi, sel, s, t_out)
        return t_out
