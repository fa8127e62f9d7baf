"""Closest-hit and any-hit ray tracing over a scene's primitives and terrain, with culling.

Each ray carries 2-D *cull coordinates*: its pixel in the image of the camera it belongs to
(the real camera for primary rays, the mirrored virtual camera for reflection rays, an
orthographic sun view for shadow rays). Each primitive's bounding sphere is boxed in the same
coordinates, and only rays inside the box (found through a coarse grid of bins, one radix sort
per pass) are intersected with it. Coherent rays thus cost about their depth complexity, not
rays × objects. The terrain is marched for all rays with a non-empty land interval, after the
primitives, up to the closest hit found so far.
"""

from __future__ import annotations

import numpy as np

from reflectdepth.data.synth.primitives import Primitive
from reflectdepth.data.synth.terrain import Terrain

MISS = -1
"""Hit id of rays that meet nothing (sky)."""
WATER = -2
"""Hit id of primary rays that meet the water plane first."""


class Bins:
    """Rays sorted into a grid of square bins over their cull coordinates ``(2, N)``."""

    def __init__(self, cull: np.ndarray, cell: float, max_bins: int = 65000):
        self.n = cull.shape[1]
        finite = np.isfinite(cull).all(0)
        if self.n == 0 or not finite.any():
            self.lo = np.zeros(2)
            self.nb = (1, 1)
            self.cell = float(cell)
            self.order = np.zeros(0, np.int64)
            self.starts = np.zeros(2, np.int64)
            self.cull = cull
            return
        all_finite = bool(finite.all())
        ok = cull if all_finite else cull[:, finite]
        lo = ok.min(1).astype(np.float64)
        hi = ok.max(1).astype(np.float64)
        span = np.maximum(hi - lo, 1e-6)
        cell = max(float(cell), float(np.sqrt(span[0] * span[1] / max_bins)) * 1.01)
        nbx = int(span[0] // cell) + 1
        nby = int(span[1] // cell) + 1
        if not all_finite:
            cull = np.where(finite[None, :], cull, lo[:, None]).astype(np.float32)
        bx = np.clip((cull[0] - np.float32(lo[0])) * np.float32(1 / cell), 0, nbx - 1)
        by = np.clip((cull[1] - np.float32(lo[1])) * np.float32(1 / cell), 0, nby - 1)
        keys = by.astype(np.int32) * np.int32(nbx) + bx.astype(np.int32)
        if nbx * nby <= 65535:
            keys = keys.astype(np.uint16)  # radix sort
        self.order = np.argsort(keys, kind="stable")
        self.starts = np.zeros(nbx * nby + 1, np.int64)
        np.cumsum(np.bincount(keys, minlength=nbx * nby), out=self.starts[1:])
        self.lo, self.cell, self.nb = lo, cell, (nbx, nby)
        self.cull = cull

    def query(self, box: np.ndarray) -> np.ndarray:
        """Indices of rays whose cull coordinates fall in ``box`` = (x0, x1, y0, y1)."""
        if self.order.size == 0:
            return self.order
        nbx, nby = self.nb
        x0 = int(np.floor((box[0] - self.lo[0]) / self.cell))
        x1 = int(np.floor((box[1] - self.lo[0]) / self.cell))
        y0 = int(np.floor((box[2] - self.lo[1]) / self.cell))
        y1 = int(np.floor((box[3] - self.lo[1]) / self.cell))
        if x1 < 0 or y1 < 0 or x0 >= nbx or y0 >= nby:
            return self.order[:0]
        x0, x1 = max(x0, 0), min(x1, nbx - 1)
        y0, y1 = max(y0, 0), min(y1, nby - 1)
        rows = np.arange(y0, y1 + 1) * nbx
        s = self.starts[rows + x0]
        e = self.starts[rows + x1 + 1]
        if x0 == 0 and x1 == nbx - 1 or s.size == 1:  # one contiguous run
            idx = self.order[s[0] : e[-1]]
        else:  # the runs [s_i, e_i) of every bin row, gathered without a Python loop
            lengths = e - s
            total = int(lengths.sum())
            if total == 0:
                return self.order[:0]
            ends = np.cumsum(lengths)
            pos = np.arange(total) + np.repeat(s - (ends - lengths), lengths)
            idx = self.order[pos]
        if idx.size > 512:
            c = self.cull[:, idx]
            keep = (c[0] >= box[0]) & (c[0] <= box[1]) & (c[1] >= box[2]) & (c[1] <= box[3])
            idx = idx[keep]
        return idx


def trace(
    prims: list[Primitive],
    terrain: Terrain | None,
    orig: np.ndarray,
    D: np.ndarray,
    cull: np.ndarray,
    boxes: np.ndarray,
    t_init: np.ndarray,
    id_init: np.ndarray,
    cell: float,
    tmin: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Closest hits of rays ``orig`` (3, N|1), unit ``D`` (3, N) among ``prims`` and ``terrain``.

    Args:
        cull: (2, N) cull coordinates; ``boxes`` (len(prims), 4) the primitives' boxes in them.
        t_init, id_init: (N,) a hit already known (e.g. the water plane) or ``inf``/``MISS``.
        cell: bin size in cull units.

    Returns:
        ``t`` (N,) float32 ray parameter of the closest hit (``inf`` = none) and ``hit_id``
        (N,) int32: index into ``prims``, ``len(prims)`` for the terrain, or ``id_init``.
    """
    t = t_init.astype(np.float32).copy()
    hid = id_init.astype(np.int32).copy()
    bins = Bins(cull, cell)
    shared = orig.shape[1] == 1
    with np.errstate(all="ignore"):
        for k, prim in enumerate(prims):
            idx = bins.query(boxes[k])
            if idx.size == 0:
                continue
            tk = prim.intersect(orig if shared else orig[:, idx], D[:, idx], tmin)
            better = tk < t[idx]
            if better.any():
                sel = idx[better]
                t[sel] = tk[better]
                hid[sel] = k
        if terrain is not None:
            tt = terrain.intersect(orig, D, t, tmin)
            better = tt < t
            t[better] = tt[better]
            hid[better] = len(prims)
    return t, hid


def occluded(
    prims: list[Primitive],
    orig: np.ndarray,
    D: np.ndarray,
    cull: np.ndarray,
    boxes: np.ndarray,
    cell: float,
    tmin: float = 1e-3,
) -> np.ndarray:
    """Any-hit test (shadow rays): ``(N,)`` bool, True where a primitive blocks the ray."""
    n = D.shape[1]
    hit = np.zeros(n, bool)
    bins = Bins(cull, cell)
    shared = orig.shape[1] == 1
    with np.errstate(all="ignore"):
        for k, prim in enumerate(prims):
            idx = bins.query(boxes[k])
            if idx.size == 0:
                continue
            idx = idx[~hit[idx]]
            if idx.size == 0:
                continue
            tk = prim.intersect(orig if shared else orig[:, idx], D[:, idx], tmin)
            hit[idx[np.isfinite(tk)]] = True
    return hit
