"""Ray-surface intersection for the scene's objects, vectorised over rays.

Every primitive answers three questions for a batch of rays: where is the first hit
(:meth:`intersect`, ray parameter ``t`` along a unit direction, ``inf`` for a miss), what is
the surface there (:meth:`surface`: outward unit normal and three surface coordinates the
material uses — facade position, bark angle, "inside the canopy"...), and where is it
(:attr:`centre`, :attr:`radius`: a bounding sphere, used to cull rays per object).

Rays are structure-of-arrays: origins ``orig`` ``(3, N)`` or ``(3, 1)`` (one shared origin),
directions ``D`` ``(3, N)`` unit, float32, in the heading frame (x right, y down, z forward;
see ``camera.py``). Heights above the water are ``e = h - y``; primitives store heading-frame
``y`` values directly.

Kinds: :class:`Ellipsoid` (rocks; canopies with leafy holes and an inner core),
:class:`SphereCluster` (tree crowns: many lobes in one primitive),
:class:`Cylinder` (trunks, posts), :class:`Cone` (conifer tiers), :class:`Box` (buildings,
planks, walls; any yaw), :class:`Convex` (gable roofs: any convex polyhedron), :class:`Panel`
(fences: a vertical plane with a post-and-rail cut-out).
"""

from __future__ import annotations

import numpy as np

from reflectdepth.data.synth import noise

INF = np.float32(np.inf)


def _f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32)


def _yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about the vertical (heading-frame y) axis, local -> heading."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _cols(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Columns ``idx`` of a (3, N) array, or the array itself when it is one shared column."""
    return a if a.shape[1] == 1 else a[:, idx]


def _near(prim, orig, D, tmin) -> np.ndarray:
    """Indices of the rays that meet ``prim``'s bounding sphere ahead of ``tmin``."""
    c = prim.centre.astype(np.float32)
    ox, oy, oz = orig[0] - c[0], orig[1] - c[1], orig[2] - c[2]
    b = ox * D[0] + oy * D[1] + oz * D[2]
    disc = b * b - (ox * ox + oy * oy + oz * oz - np.float32(prim.radius**2))
    return np.nonzero((disc >= 0) & (np.sqrt(np.maximum(disc, 0)) - b > tmin))[0]


def _bounded(intersect):
    """Decorate ``intersect`` to run only on rays that meet the bounding sphere."""

    def wrapper(self, orig, D, tmin):
        t = np.full(D.shape[1], INF, np.float32)
        near = _near(self, orig, D, tmin)
        if near.size:
            t[near] = intersect(self, _cols(orig, near), D[:, near], tmin)
        return t

    wrapper.__doc__ = intersect.__doc__
    return wrapper


def _holes(prim, orig, D, t, front, core_hit) -> None:
    """Cut leafy holes into a canopy shell, in place: where the hit point of ``t`` is open
    (``prim._open``) the ray passes; if it entered through the hole (``front``) it may meet
    the inner core instead (``core_hit(indices) -> t``), otherwise nothing (the shell is
    one-sided: its inside is not a surface)."""
    idx = np.nonzero(np.isfinite(t))[0]
    if idx.size == 0:
        return
    X = _cols(orig, idx) + t[idx] * D[:, idx]
    holed = prim._open(X)
    if not holed.any():
        return
    hi = idx[holed]
    t[hi] = INF
    fr = hi[front[hi]]
    if fr.size:
        t[fr] = core_hit(fr)


class Primitive:
    """Base class: ``material`` (index into the scene's material table), bounding sphere."""

    material: int
    centre: np.ndarray  # (3,) heading frame
    radius: float

    def intersect(self, orig: np.ndarray, D: np.ndarray, tmin: float) -> np.ndarray:
        raise NotImplementedError

    def surface(self, X: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class Ellipsoid(Primitive):
    """Ellipsoid ``centre`` (3,), semi-axes ``radii`` (x, y, z before yaw), turned by ``yaw``.

    With ``holes > 0`` it is a canopy: the outer shell has holes wherever a 3-D noise of the
    surface point falls below a threshold (``holes`` = the fraction that is open), and a ray
    through a hole meets an inner core of ``core`` times the size instead (or nothing). The
    holes are a property of the surface point, so every view sees the same geometry.
    ``surface`` returns uvw = (1 for the inner core else 0, 0, 0).
    """

    def __init__(
        self,
        centre,
        radii,
        material: int,
        yaw: float = 0.0,
        holes: float = 0.0,
        hole_scale: float = 1.5,
        core: float = 0.7,
        seed: float = 0.0,
    ):
        self.c = _f32(centre)
        self.radii = _f32(radii)
        self.rot = _yaw_matrix(yaw).astype(np.float32)
        self.material = material
        self.centre = self.c.astype(np.float64)
        self.radius = float(self.radii.max())
        self.holes = holes
        # threshold on a unit-variance noise that leaves a fraction `holes` open
        self.hole_level = float(np.interp(holes, [0, 0.2, 0.35, 0.5], [-9, -0.85, -0.4, 0.0]))
        self.hole_scale = hole_scale
        self.core = core
        self.seed = seed

    def _local(self, V: np.ndarray, point: bool) -> np.ndarray:
        if point:
            V = V - self.c[:, None]
        return (self.rot.T @ V) / self.radii[:, None]

    @staticmethod
    def _roots(lo: np.ndarray, ld: np.ndarray, scale: float):
        a = (ld * ld).sum(0)
        b = (lo * ld).sum(0)
        c = (lo * lo).sum(0) - scale * scale
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0))
        inv = 1.0 / a
        return (-b - sq) * inv, (-b + sq) * inv, disc >= 0

    def _open(self, X: np.ndarray) -> np.ndarray:
        """True where the canopy shell has a hole at points ``X`` (3, n)."""
        n = noise.solid(X * np.float32(self.hole_scale) + np.float32(self.seed), 1, fields=1)
        return n[:, 0] < self.hole_level

    def _core(self, lo, ld, tmin):
        c0, _, chit = self._roots(lo, ld, self.core)
        return np.where(chit & (c0 > tmin), c0, INF)

    def intersect(self, orig, D, tmin):
        lo = self._local(orig, True)
        ld = self._local(D, False)
        t0, t1, hit = self._roots(lo, ld, 1.0)
        front = hit & (t0 > tmin)
        t = np.where(front, t0, np.where(hit & (t1 > tmin), t1, INF))
        if self.holes > 0:
            _holes(self, orig, D, t, front, lambda i: self._core(_cols(lo, i), ld[:, i], tmin))
        return t

    def surface(self, X, D):
        loc = self._local(X, True)
        n = self.rot @ (loc / self.radii[:, None])
        n /= np.linalg.norm(n, axis=0, keepdims=True)
        inner = ((loc * loc).sum(0) < (0.5 * (1.0 + self.core)) ** 2).astype(np.float32)
        z = np.zeros_like(inner)
        return n.astype(np.float32), np.stack([inner, z, z])


class SphereCluster(Primitive):
    """A union of spheres (a cauliflower tree crown) as one primitive: ``centres`` (K, 3),
    ``radii`` (K,). Intersected all at once, so K lobes cost one culling query. Leafy holes
    and an inner core (each sphere shrunk by ``core``) as in :class:`Ellipsoid`.
    uvw = (1 on the inner core, 0, 0)."""

    def __init__(
        self,
        centres,
        radii,
        material: int,
        holes: float = 0.0,
        hole_scale: float = 1.5,
        core: float = 0.85,
        seed: float = 0.0,
    ):
        self.c = _f32(centres).T.copy()  # (3, K)
        self.r = _f32(radii)
        self.material = material
        lo = (self.c - self.r[None, :]).min(1)
        hi = (self.c + self.r[None, :]).max(1)
        self.centre = 0.5 * (lo + hi).astype(np.float64)
        self.radius = float(
            np.max(
                np.linalg.norm(self.c - self.centre[:, None].astype(np.float32), axis=0) + self.r
            )
        )
        self.holes = holes
        self.hole_level = float(np.interp(holes, [0, 0.2, 0.35, 0.5], [-9, -0.85, -0.4, 0.0]))
        self.hole_scale, self.core, self.seed = hole_scale, core, seed

    _open = Ellipsoid._open

    def _first(self, orig, D, tmin, scale):
        """First crossing of the union of spheres scaled by ``scale``: (t, entering).

        Per sphere k: ``b = (o - c_k)·D``, ``q = |o - c_k|² - r_k²``, roots
        ``-b ± sqrt(b² - q)``; the (K, n) terms come from two small matrix products."""
        C = self.c.T  # (K, 3)
        rr = (self.r * np.float32(scale)) ** 2
        cc = (C * C).sum(1) - rr  # |c|² - r²
        if orig.shape[1] == 1:
            o = orig[:, 0]
            b = (o @ D)[None, :] - C @ D
            q = (o @ o - 2.0 * (C @ o) + cc)[:, None]
        else:
            b = (orig * D).sum(0)[None, :] - C @ D
            q = (orig * orig).sum(0)[None, :] - 2.0 * (C @ orig) + cc[:, None]
        disc = b * b - q
        sq = np.sqrt(np.maximum(disc, 0))
        t0 = -b - sq
        front = t0 > tmin
        t = np.where(front, t0, sq - b)
        ok = (disc >= 0) & (t > tmin)
        t_any = np.where(ok, t, INF).min(0)
        t_in = np.where(ok & front, t, INF).min(0)
        return t_any, t_in <= t_any

    @_bounded
    def intersect(self, orig, D, tmin):
        t, entering = self._first(orig, D, tmin, 1.0)
        if self.holes > 0:
            core = self.core
            _holes(
                self,
                orig,
                D,
                t,
                entering,
                lambda i: self._first(_cols(orig, i), D[:, i], tmin, core)[0],
            )
        return t

    def surface(self, X, D):
        d = X[:, None, :] - self.c[:, :, None]  # (3, K, n)
        dist = np.sqrt((d * d).sum(0)) / self.r[:, None]  # in radii
        outer = np.abs(dist - 1.0)
        inner = np.abs(dist - self.core)
        k_out, k_in = outer.argmin(0), inner.argmin(0)
        cols = np.arange(X.shape[1])
        is_inner = inner[k_in, cols] < outer[k_out, cols]
        k = np.where(is_inner, k_in, k_out)
        n = d[:, k, cols]
        n /= np.maximum(np.linalg.norm(n, axis=0, keepdims=True), 1e-6)
        z = np.zeros(X.shape[1], np.float32)
        return n.astype(np.float32), np.stack([is_inner.astype(np.float32), z, z])


class Cylinder(Primitive):
    """Vertical cylinder: axis at heading-frame ``(x, z)``, from ``y_top`` down to ``y_bottom``
    (y down, so ``y_top < y_bottom``), radius ``r``; open at the bottom (it stands in the
    ground or the water). uvw = (arc length around the axis, height above the bottom,
    1 on the top cap)."""

    def __init__(self, x, z, y_top, y_bottom, r, material: int):
        self.x, self.z = np.float32(x), np.float32(z)
        self.y0, self.y1, self.r = np.float32(y_top), np.float32(y_bottom), np.float32(r)
        self.material = material
        self.centre = np.array([x, 0.5 * (y_top + y_bottom), z], float)
        self.radius = float(np.hypot(0.5 * (y_bottom - y_top), r))

    def intersect(self, orig, D, tmin):
        ox, oy, oz = orig[0] - self.x, orig[1], orig[2] - self.z
        dx, dy, dz = D
        a = np.maximum(dx * dx + dz * dz, np.float32(1e-12))
        b = ox * dx + oz * dz
        c = ox * ox + oz * oz - self.r * self.r
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
        y = oy + t * dy
        t = np.where((disc >= 0) & (t > tmin) & (y >= self.y0) & (y <= self.y1), t, INF)
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (self.y0 - oy) / dy
        px, pz = ox + tc * dx, oz + tc * dz
        cap = (dy > 0) & (tc > tmin) & (px * px + pz * pz <= self.r * self.r)
        return np.where(cap, np.minimum(t, tc), t)

    def surface(self, X, D):
        rx, rz = X[0] - self.x, X[2] - self.z
        cap = (np.abs(X[1] - self.y0) < 1e-3 * (1 + np.abs(self.y0))) & (
            rx * rx + rz * rz < (0.999 * self.r) ** 2
        )
        inv = 1.0 / np.maximum(np.hypot(rx, rz), 1e-6)
        n = np.stack([rx * inv, np.zeros_like(rx), rz * inv])
        n[:, cap] = np.array([[0.0], [-1.0], [0.0]], np.float32)
        uvw = np.stack([np.arctan2(rz, rx) * self.r, self.y1 - X[1], cap.astype(np.float32)])
        return n.astype(np.float32), uvw.astype(np.float32)


class Cone(Primitive):
    """Vertical cone (a conifer tier): apex at ``(x, y_apex, z)``, base disc of radius ``r`` at
    ``y_base`` (> ``y_apex``; y down). With ``holes > 0`` the mantle is a leafy shell over an
    inner cone ``core`` times as wide (see :class:`Ellipsoid`). uvw = (1 on the inner core,
    height above the base, 1 on the base disc)."""

    def __init__(
        self,
        x,
        z,
        y_apex,
        y_base,
        r,
        material: int,
        holes: float = 0.0,
        hole_scale: float = 1.5,
        core: float = 0.7,
        seed: float = 0.0,
    ):
        self.x, self.z = np.float32(x), np.float32(z)
        self.ya, self.yb, self.r = np.float32(y_apex), np.float32(y_base), np.float32(r)
        self.k = np.float32((r / (y_base - y_apex)) ** 2)
        self.material = material
        self.centre = np.array([x, 0.5 * (y_apex + y_base), z], float)
        self.radius = float(np.hypot(0.5 * (y_base - y_apex), r))
        self.holes = holes
        self.hole_level = float(np.interp(holes, [0, 0.2, 0.35, 0.5], [-9, -0.85, -0.4, 0.0]))
        self.hole_scale, self.core, self.seed = hole_scale, core, seed
        self.inner = Cone(x, z, y_apex, y_base, r * core, material) if holes > 0 else None

    _open = Ellipsoid._open

    def _hit(self, orig, D, tmin):
        ox, oy, oz = orig[0] - self.x, orig[1] - self.ya, orig[2] - self.z
        dx, dy, dz = D
        k = self.k
        a = dx * dx + dz * dz - k * dy * dy
        a = np.where(np.abs(a) < 1e-9, np.float32(1e-9), a)
        b = ox * dx + oz * dz - k * oy * dy
        c = ox * ox + oz * oz - k * oy * oy
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0))
        best = np.full(dx.shape, INF, np.float32)
        entering = np.zeros(dx.shape, bool)
        h = self.yb - self.ya
        for sign in (-1.0, 1.0):
            t = (-b + np.float32(sign) * sq) / a
            y = oy + t * dy
            ok = (disc >= 0) & (t > tmin) & (y >= 0) & (y <= h)
            new = ok & (t < best)
            best = np.where(new, t, best)
            # entering the solid where the mantle's outward normal faces the ray
            nx, ny, nz = ox + t * dx, -k * y, oz + t * dz
            entering = np.where(new, nx * dx + ny * dy + nz * dz < 0, entering)
        tb = (h - oy) / dy
        px, pz = ox + tb * dx, oz + tb * dz
        base = (dy < 0) & (tb > tmin) & (px * px + pz * pz <= self.r * self.r) & (tb < best)
        return np.where(base, tb, best), entering | base

    @_bounded
    def intersect(self, orig, D, tmin):
        t, entering = self._hit(orig, D, tmin)
        if self.holes > 0:
            inner = self.inner
            _holes(
                self, orig, D, t, entering, lambda i: inner._hit(_cols(orig, i), D[:, i], tmin)[0]
            )
        return t

    def surface(self, X, D):
        rx, ry, rz = X[0] - self.x, X[1] - self.ya, X[2] - self.z
        base = np.abs(X[1] - self.yb) < 1e-3 * (1 + np.abs(self.yb))
        n = np.stack([rx, -self.k * ry, rz])
        n /= np.maximum(np.linalg.norm(n, axis=0, keepdims=True), 1e-9)
        n[:, base] = np.array([[0.0], [1.0], [0.0]], np.float32)
        r_here = np.sqrt(self.k) * np.maximum(ry, 1e-6)
        inner = (np.hypot(rx, rz) < 0.5 * (1 + self.core) * r_here) & ~base & (self.holes > 0)
        uvw = np.stack([inner.astype(np.float32), self.yb - X[1], base.astype(np.float32)])
        return n.astype(np.float32), uvw.astype(np.float32)


class Convex(Primitive):
    """Convex polyhedron ``{X : normals·X <= offsets}``: ``normals`` (P, 3) outward unit,
    ``offsets`` (P,). uvw = (along-face horizontal coordinate, height above ``y_base``,
    face index)."""

    def __init__(self, normals, offsets, material: int, y_base: float, centre, radius):
        n = np.asarray(normals, np.float64)
        self.n = _f32(n / np.linalg.norm(n, axis=1, keepdims=True))
        self.d = _f32(offsets)
        self.material = material
        self.y_base = np.float32(y_base)
        self.centre = np.asarray(centre, float)
        self.radius = float(radius)

    @_bounded
    def intersect(self, orig, D, tmin):
        num = self.d[:, None] - self.n @ orig
        den = self.n @ D
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        t_in = np.where(den < 0, t, -INF).max(0)
        t_out = np.where(den > 0, t, INF).min(0)
        parallel_out = ((den == 0) & (num < 0)).any(0)
        ok = (t_in <= t_out) & (t_in > tmin) & ~parallel_out
        return np.where(ok, t_in, INF).astype(np.float32)

    def _face(self, X):
        return np.argmax(self.n @ X - self.d[:, None], axis=0)

    def surface(self, X, D):
        face = self._face(X)
        n = self.n[face].T.copy()
        tang = np.stack([-n[2], np.zeros_like(n[0]), n[0]])
        flat = np.abs(n[1]) > 0.99
        tang[:, flat] = np.array([[1.0], [0.0], [0.0]], np.float32)
        tang /= np.maximum(np.linalg.norm(tang, axis=0, keepdims=True), 1e-6)
        s = (tang * (X - self.centre[:, None].astype(np.float32))).sum(0)
        uvw = np.stack([s, self.y_base - X[1], face.astype(np.float32)])
        return n.astype(np.float32), uvw.astype(np.float32)


class Box(Convex):
    """Box with half sizes ``half`` (x, y, z before yaw) at ``centre``, turned by ``yaw`` about
    the vertical. uvw = (position along the face from its left edge, height above the box
    bottom, face width); faces 0..3 are the walls (+x, -x, +z, -z), 4 the top, 5 the bottom."""

    def __init__(self, centre, half, material: int, yaw: float = 0.0):
        rot = _yaw_matrix(yaw)
        c = np.asarray(centre, float)
        hx, hy, hz = half
        local = np.array(
            [[1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1], [0, -1, 0], [0, 1, 0]], float
        )
        normals = local @ rot.T
        sizes = np.array([hx, hx, hz, hz, hy, hy])
        offsets = normals @ c + sizes
        super().__init__(normals, offsets, material, c[1] + hy, c, float(np.linalg.norm(half)))
        self.rot = rot.astype(np.float32)
        self.half = _f32(half)
        self.c32 = _f32(c)

    def intersect(self, orig, D, tmin):
        # slabs in the box frame (cheaper than six general planes)
        rt = self.rot.T
        lo = rt @ (orig - self.c32[:, None])
        ld = rt @ D
        t_in = np.full(D.shape[1], -INF, np.float32)
        t_out = np.full(D.shape[1], INF, np.float32)
        for i in range(3):
            inv = 1.0 / ld[i]  # +-inf for rays parallel to the slab
            a = (-self.half[i] - lo[i]) * inv
            b = (self.half[i] - lo[i]) * inv
            t_in = np.maximum(t_in, np.minimum(a, b))
            t_out = np.minimum(t_out, np.maximum(a, b))
        ok = (t_in <= t_out) & (t_in > tmin)
        return np.where(ok, t_in, INF)

    def surface(self, X, D):
        face = self._face(X)
        n = self.n[face].T.copy()
        loc = self.rot.T @ (X - self.centre[:, None].astype(np.float32))
        hx, _, hz = self.half
        # left-to-right as seen from outside the face
        s = np.select(
            [face == 0, face == 1, face == 2, face == 3],
            [hz - loc[2], loc[2] + hz, loc[0] + hx, hx - loc[0]],
            loc[0] + hx,
        )
        width = np.where(face < 2, 2 * hz, 2 * hx).astype(np.float32)
        uvw = np.stack([s, self.y_base - X[1], width])
        return n.astype(np.float32), uvw.astype(np.float32)


def gable_roof(
    centre_top, half_x: float, half_z: float, rise: float, material: int, yaw: float
) -> Convex:
    """A gable roof prism over a box top: ridge along the local x axis, eaves at heading-frame
    ``y = centre_top[1]`` (the wall top), ridge ``rise`` metres higher, 0.3 m overhang."""
    rot = _yaw_matrix(yaw)
    c = np.asarray(centre_top, float)
    hx, hz = half_x + 0.3, half_z + 0.3
    # local frame: x along the ridge, y down, z across. Sloped faces through the eave lines.
    slope = np.array([[0.0, -hz, rise], [0.0, -hz, -rise]])  # outward normals, unnormalised
    slope /= np.linalg.norm(slope, axis=1, keepdims=True)
    local_n = np.vstack([slope, [[1, 0, 0], [-1, 0, 0], [0, 1, 0]]])
    eave_pts = np.array([[0, 0, hz], [0, 0, -hz], [hx, 0, 0], [-hx, 0, 0], [0, 0, 0]])
    local_d = (local_n * eave_pts).sum(1)
    normals = local_n @ rot.T
    offsets = local_d + normals @ c
    centre = c + np.array([0.0, -rise / 2, 0.0])
    radius = float(np.linalg.norm([hx, rise, hz]))
    return Convex(normals, offsets, material, c[1], centre, radius)


class Panel(Primitive):
    """A fence: the vertical plane through ``start`` (3,) along unit horizontal ``direction``,
    ``length`` long and ``height`` tall above ``start`` (whose y is the foot), showing only
    posts (``post_width`` wide, every ``spacing`` metres) and rails (``rail_width`` tall at
    the heights in ``rails``). Zero thickness; both sides are surfaces. uvw = (position
    along, height above the foot, 1 on a rail else 0)."""

    def __init__(
        self,
        start,
        direction,
        length,
        height,
        material: int,
        spacing=2.0,
        post_width=0.12,
        rails=(0.45, 0.85),
        rail_width=0.09,
    ):
        self.o = _f32(start)
        d = np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        self.t = _f32(d)
        self.n = _f32([d[2], 0.0, -d[0]])
        self.length, self.height = np.float32(length), np.float32(height)
        self.spacing, self.pw = np.float32(spacing), np.float32(post_width)
        self.rails = _f32(rails) * np.float32(height)
        self.rw = np.float32(rail_width)
        self.material = material
        self.centre = np.asarray(start, float) + 0.5 * length * d + [0.0, -0.5 * height, 0.0]
        self.radius = float(0.5 * np.hypot(length, height))

    def _pattern(self, s, e):
        post = np.mod(s, self.spacing) < self.pw
        rail = np.zeros_like(post)
        for r in self.rails:
            rail |= np.abs(e - r) < 0.5 * self.rw
        inside = (s >= 0) & (s <= self.length) & (e >= 0) & (e <= self.height)
        return inside & (post | rail), rail & ~post

    def intersect(self, orig, D, tmin):
        den = self.n @ D
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.n @ (self.o[:, None] - orig)) / den
        X = orig + t * D
        rel = X - self.o[:, None]
        s = self.t @ rel
        e = -rel[1]
        ok, _ = self._pattern(s, e)
        return np.where(ok & (t > tmin) & np.isfinite(t), t, INF).astype(np.float32)

    def surface(self, X, D):
        rel = X - self.o[:, None]
        s = self.t @ rel
        e = -rel[1]
        _, rail = self._pattern(s, e)
        facing = np.where(self.n @ D > 0, -1.0, 1.0).astype(np.float32)
        n = self.n[:, None] * facing
        return n, np.stack([s, e, rail.astype(np.float32)]).astype(np.float32)
