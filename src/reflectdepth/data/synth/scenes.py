"""Scene families: random but plausible layouts of water, terrain, objects, light and sky.

A scene is drawn from one random generator in a fixed order, so a seed fixes it completely.
Families (``FAMILIES``):

* ``lake`` — a lake with a far shore at 30–90 m, hills (forested, rocky) rising behind it,
  trees and rocks along the shore, sometimes a cabin or a jetty.
* ``town`` — a river bank across the view with a stone quay wall, a row of houses (brick or
  plaster, window grids, gable or flat roofs), trees, lamp posts, sometimes mooring posts.
* ``pond`` — a small pond (shore at 10–35 m) seen from low down, rocks in and around the
  water, trees, a fence.
* ``river`` — a river running away from the camera between wooded banks, to a bend.
* ``canal`` (generator version 2 only) — a straight-ish canal between stone quays lined with
  2-10 storey buildings on both banks and across its end, often a bridge, boats, trees.

Generator versions (``GENERATOR_VERSIONS``): 1 is the generator every figure up to
December 2026 was measured on (its scenes stay bit-identical); 2 adds the canal family,
taller towns with a second row of buildings behind the first, bridges over rivers, boats,
twice as many trees along lakes and rivers, and higher hills (mountains) behind lakes.

Water covers a target fraction of the image (20–60 %): the far shore's distance is solved
from the camera's height, pitch and field of view. Everything solid lies within
``R_MAX`` metres (horizontal) of the camera, so every valid depth is below 120 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from reflectdepth.data.synth import materials as mat
from reflectdepth.data.synth import noise, structures
from reflectdepth.data.synth.camera import Camera, intrinsics, rotation_heading_from_camera
from reflectdepth.data.synth.primitives import (
    Box,
    Cone,
    Convex,
    Cylinder,
    Ellipsoid,
    Panel,
    Primitive,
    SphereCluster,
    gable_roof,
)
from reflectdepth.data.synth.sky import Sky
from reflectdepth.data.synth.terrain import Terrain

FAMILIES = ("lake", "town", "pond", "river")
"""The families of generator version 1."""
FAMILIES_V2 = (*FAMILIES, "canal")
"""The families of generator version 2."""
GENERATOR_VERSIONS = (1, 2)
R_MAX = 105.0
"""Horizontal reach of the scene (metres); with heights below ~40 m every depth is < 120 m."""
GRID_RES = 0.5
"""Terrain grid spacing (metres)."""


@dataclass
class Lighting:
    """Sun and sky light (linear RGB, radiance units shared with the sky)."""

    sunny: bool
    sun_dir: np.ndarray  # (3,) towards the sun, heading frame
    sun: np.ndarray  # (3,) direct irradiance
    sky_ambient: np.ndarray  # (3,) from above
    ground_ambient: np.ndarray  # (3,) bounced from below
    sun_elevation_deg: float
    sun_azimuth_deg: float  # relative to the camera heading, clockwise seen from above


@dataclass
class Water:
    """Water surface parameters: body colour (linear albedo), ripple slope std (rad), ripple
    wavelength (m) and wind direction (heading-frame angle about the vertical)."""

    body: np.ndarray
    ripple: float
    wavelength: float
    wind: float
    seed: float


@dataclass
class Scene:
    """Everything the renderer needs for one image."""

    family: str
    camera: Camera
    pitch_deg: float
    roll_deg: float
    yaw_deg: float
    hfov_deg: float
    prims: list[Primitive]
    terrain: Terrain
    materials: list[mat.Material]
    sky: Sky
    light: Lighting
    water: Water
    haze_distance: float
    r_max: float = R_MAX
    shore_distance: float = 0.0
    info: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- palettes

SEASONS = {
    "summer": dict(
        grass=(0.045, 0.085, 0.022),
        grass2=(0.075, 0.11, 0.03),
        forest=(0.018, 0.04, 0.014),
        forest2=(0.035, 0.06, 0.018),
        leaves=[
            ((0.035, 0.08, 0.018), (0.075, 0.13, 0.03)),
            ((0.05, 0.09, 0.02), (0.1, 0.14, 0.035)),
        ],
    ),
    "spring": dict(
        grass=(0.07, 0.14, 0.03),
        grass2=(0.1, 0.16, 0.04),
        forest=(0.03, 0.07, 0.02),
        forest2=(0.06, 0.1, 0.025),
        leaves=[((0.08, 0.16, 0.03), (0.13, 0.2, 0.05)), ((0.06, 0.12, 0.025), (0.11, 0.17, 0.04))],
    ),
    "autumn": dict(
        grass=(0.07, 0.08, 0.028),
        grass2=(0.11, 0.095, 0.04),
        forest=(0.09, 0.045, 0.014),
        forest2=(0.04, 0.045, 0.018),
        leaves=[
            ((0.32, 0.1, 0.02), (0.45, 0.2, 0.03)),
            ((0.35, 0.24, 0.03), (0.5, 0.35, 0.05)),
            ((0.18, 0.06, 0.02), (0.3, 0.09, 0.025)),
            ((0.05, 0.07, 0.02), (0.09, 0.1, 0.03)),
        ],
    ),
    "dry": dict(
        grass=(0.16, 0.13, 0.055),
        grass2=(0.11, 0.1, 0.045),
        forest=(0.03, 0.045, 0.018),
        forest2=(0.06, 0.065, 0.03),
        leaves=[
            ((0.045, 0.07, 0.02), (0.09, 0.11, 0.035)),
            ((0.07, 0.08, 0.03), (0.12, 0.12, 0.05)),
        ],
    ),
}
ROCKS = [
    ((0.13, 0.125, 0.115), (0.075, 0.072, 0.068)),  # grey granite
    ((0.14, 0.12, 0.095), (0.08, 0.07, 0.058)),  # brown sandstone
    ((0.09, 0.09, 0.092), (0.05, 0.05, 0.053)),  # dark basalt
    ((0.18, 0.17, 0.15), (0.11, 0.1, 0.09)),  # pale limestone
]
SANDS = [(0.22, 0.18, 0.12), (0.15, 0.125, 0.09), (0.09, 0.075, 0.055), (0.26, 0.22, 0.16)]
WATERS = [  # diffuse reflectance of the water body (deep water reflects 0.5-2 %)
    (0.0015, 0.004, 0.0045),  # deep teal
    (0.0025, 0.005, 0.003),  # green
    (0.0045, 0.0035, 0.0018),  # brown (peat, silt)
    (0.001, 0.0025, 0.005),  # dark blue
    (0.003, 0.0045, 0.0035),  # murky green-grey
]
BRICKS = [(0.28, 0.085, 0.05), (0.22, 0.1, 0.06), (0.35, 0.25, 0.14), (0.16, 0.06, 0.04)]
PLASTERS = [
    (0.62, 0.58, 0.5),
    (0.55, 0.45, 0.3),
    (0.45, 0.35, 0.3),
    (0.5, 0.52, 0.5),
    (0.6, 0.5, 0.4),
    (0.3, 0.33, 0.36),
    (0.55, 0.3, 0.2),
]
ROOFS = [(0.28, 0.08, 0.04), (0.06, 0.065, 0.075), (0.15, 0.07, 0.05), (0.1, 0.1, 0.09)]
WOODS = [(0.16, 0.12, 0.08), (0.1, 0.075, 0.05), (0.22, 0.2, 0.17), (0.07, 0.05, 0.035)]
BARKS = [(0.07, 0.05, 0.035), (0.1, 0.09, 0.08), (0.05, 0.04, 0.03), (0.25, 0.24, 0.22)]


_choice = structures.choice
_jitter = structures.jitter


# ----------------------------------------------------------------------------- builder


class _Builder:
    """Collects materials and primitives while a family lays out its scene."""

    def __init__(self, rng: np.random.Generator, cam_height: float):
        self.rng = rng
        self.h = cam_height
        self.materials: list[mat.Material] = []
        self.prims: list[Primitive] = []
        self.terrain: Terrain | None = None
        self.shore: np.ndarray | None = None  # signed distance grid (m), > 0 on land

    def material(self, m: mat.Material) -> int:
        self.materials.append(m)
        return len(self.materials) - 1

    def y(self, e):
        """Heading-frame y of height ``e`` above the water."""
        return self.h - e

    def ground(self, x, z) -> float:
        return float(self.terrain.height(np.float32([x]), np.float32([z]))[0])

    def shore_dist(self, x, z) -> np.ndarray:
        t = self.terrain
        return noise.remap(
            self.shore, (np.float32(x) - t.x0) / t.res, (np.float32(z) - t.z0) / t.res, False
        )

    # ---- objects
    def tree(self, x, z, season: dict, conifer: bool, scale: float = 1.0):
        rng = self.rng
        g = self.ground(x, z)
        bark = self.material(
            mat.BarkMaterial(_jitter(rng, _choice(rng, BARKS)), float(rng.uniform(0, 50)))
        )
        leaf, leaf2 = _choice(rng, season["leaves"])
        if conifer:
            leaf, leaf2 = (0.015, 0.035, 0.015), (0.03, 0.06, 0.025)
        foliage = self.material(
            mat.FoliageMaterial(
                _jitter(rng, leaf, 0.15),
                _jitter(rng, leaf2, 0.15),
                float(rng.uniform(0.35, 0.7)),
                float(rng.uniform(0, 50)),
            )
        )
        if conifer:
            height = scale * rng.uniform(6, 16)
            radius = height * rng.uniform(0.16, 0.24)
            self.prims.append(
                Cylinder(x, z, self.y(g + height * 0.5), self.y(g - 0.5), 0.04 * height**0.8, bark)
            )
            tiers = int(rng.integers(3, 6))
            bottom = g + height * rng.uniform(0.08, 0.2)
            for i in range(tiers):
                f = i / tiers
                y_base = bottom + (g + height - bottom) * f * 0.7
                r = radius * (1 - 0.7 * f) * rng.uniform(0.9, 1.1)
                apex = g + height if i == tiers - 1 else y_base + (g + height - y_base) * 0.75
                self.prims.append(
                    Cone(
                        x,
                        z,
                        self.y(apex),
                        self.y(y_base),
                        r,
                        foliage,
                        holes=rng.uniform(0.12, 0.24),
                        hole_scale=rng.uniform(2.0, 3.5),
                        core=rng.uniform(0.82, 0.9),
                        seed=rng.uniform(0, 100),
                    )
                )
        else:
            trunk_h = scale * rng.uniform(1.5, 4.0)
            crown = scale * rng.uniform(1.8, 4.5)
            cy = g + trunk_h + crown * rng.uniform(0.55, 0.8)
            self.prims.append(Cylinder(x, z, self.y(cy), self.y(g - 0.5), 0.05 * crown + 0.1, bark))
            radii = crown * np.array(
                [rng.uniform(0.85, 1.2), rng.uniform(0.7, 1.05), rng.uniform(0.85, 1.2)]
            )
            # lobes: a filling core sphere plus smaller ones spread over the crown's volume
            k = int(rng.integers(7, 14))
            dirs = rng.normal(size=(k, 3))
            dirs[:, 1] -= 0.35  # more lobes on top (y down)
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            reach = rng.uniform(0.45, 0.75, (k, 1))
            offsets = dirs * reach * radii[None, :]
            lobe_r = crown * rng.uniform(0.3, 0.5, k)
            centres = np.vstack([[0.0, 0.0, 0.0], offsets]) + np.array([x, self.y(cy), z])
            lobe_r = np.concatenate([[0.62 * crown], lobe_r])
            self.prims.append(
                SphereCluster(
                    centres,
                    lobe_r,
                    foliage,
                    holes=rng.uniform(0.12, 0.24),
                    hole_scale=rng.uniform(1.0, 1.8),
                    core=rng.uniform(0.82, 0.9),
                    seed=rng.uniform(0, 100),
                )
            )

    def rock(self, x, z, size, rock_mat: int, in_water: bool = False):
        """A boulder: faceted (random convex polyhedron) or rounded (lumpy ellipsoids)."""
        rng = self.rng
        g = 0.0 if in_water else self.ground(x, z)
        radii = size * np.array(
            [rng.uniform(0.8, 1.4), rng.uniform(0.45, 0.8), rng.uniform(0.7, 1.2)]
        )
        cy = g - radii[1] * rng.uniform(0.1, 0.45)
        yaw = rng.uniform(0, 6.3)
        if rng.random() < 0.55:
            self.prims.append(_boulder(rng, (x, self.y(cy), z), radii, yaw, rock_mat))
            return
        self.prims.append(Ellipsoid((x, self.y(cy), z), radii, rock_mat, yaw=yaw))
        for _ in range(int(rng.integers(0, 3))):  # extra lumps
            a = rng.uniform(0, 6.3)
            c2 = (
                x + 0.55 * radii[0] * np.cos(a),
                self.y(cy - radii[1] * rng.uniform(-0.2, 0.2)),
                z + 0.55 * radii[2] * np.sin(a),
            )
            self.prims.append(
                Ellipsoid(c2, radii * rng.uniform(0.45, 0.75), rock_mat, yaw=rng.uniform(0, 6.3))
            )

    def post(self, x, z, top_e, r, wood: int, bottom_e=-1.0):
        self.prims.append(Cylinder(x, z, self.y(top_e), self.y(bottom_e), r, wood))

    def house(self, centre_xz, yaw, width, depth, height, floors, rng, ground_e):
        brick = rng.random() < 0.45
        wall = _jitter(rng, _choice(rng, BRICKS if brick else PLASTERS), 0.1)
        glass = _jitter(rng, (0.025, 0.035, 0.045), 0.2)
        frame = _jitter(
            rng, _choice(rng, [(0.6, 0.6, 0.58), (0.05, 0.05, 0.05), (0.25, 0.15, 0.08)]), 0.1
        )
        spacing = rng.uniform(2.2, 3.6)
        facade = self.material(
            mat.FacadeMaterial(
                wall,
                brick,
                height / floors,
                spacing,
                spacing * rng.uniform(0.35, 0.55),
                (height / floors) * rng.uniform(0.4, 0.55),
                frame,
                glass,
                floors,
                float(rng.uniform(0, 50)),
            )
        )
        x, z = centre_xz
        base = ground_e - 0.5
        cy = self.y(base + (height + 0.5) / 2)
        self.prims.append(
            Box((x, cy, z), (width / 2, (height + 0.5) / 2, depth / 2), facade, yaw=yaw)
        )
        roof = self.material(
            mat.RoofMaterial(_jitter(rng, _choice(rng, ROOFS), 0.15), float(rng.uniform(0, 50)))
        )
        top = self.y(ground_e + height)
        if rng.random() < 0.7:
            rise = rng.uniform(0.25, 0.6) * min(width, depth) / 2 * 1.5
            if depth > width:  # ridge along the longer side
                self.prims.append(
                    gable_roof((x, top, z), depth / 2, width / 2, rise, roof, yaw + np.pi / 2)
                )
            else:
                self.prims.append(gable_roof((x, top, z), width / 2, depth / 2, rise, roof, yaw))
        else:
            self.prims.append(
                Box((x, top - 0.25, z), (width / 2 + 0.1, 0.25, depth / 2 + 0.1), roof, yaw=yaw)
            )


def _boulder(rng, centre, radii, yaw, material) -> Convex:
    """Random convex polyhedron inscribed in an ellipsoid: 9-14 facets, flatter on top."""
    k = int(rng.integers(9, 15))
    normals = rng.normal(size=(k, 3))
    normals[:, 1] -= 0.4  # more facets facing up (y down)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    support = np.sqrt(((normals * radii[None, :]) ** 2).sum(1)) * rng.uniform(0.78, 1.0, k)
    # the facets alone would leave spikes where no facet faces: clip to the ellipsoid's box
    axes = np.vstack([np.eye(3), -np.eye(3)])
    normals = np.vstack([normals, axes])
    support = np.concatenate([support, np.tile(radii, 2)])
    support[k + 1] = radii[1] * 0.9  # a flattened base (+y is down)
    rot = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    c = np.asarray(centre, float)
    n_h = normals @ rot.T
    return Convex(
        n_h, n_h @ c + support, material, c[1] + radii[1], c, float(np.linalg.norm(radii))
    )


def _grid():
    xs = np.arange(-92.0, 92.0 + 1e-6, GRID_RES, dtype=np.float32)
    zs = np.arange(-6.0, R_MAX + 2.0 + 1e-6, GRID_RES, dtype=np.float32)
    X, Z = np.meshgrid(xs, zs)
    return X, Z, float(xs[0]), float(zs[0])


def _profile(rng, s, X, Z, bank_h, bank_w, hill_amp, hill_start, hill_w, seed):
    """Heights (m above water) from the signed shore distance ``s`` (> 0 on land): a bank
    rising over ``bank_w`` metres to ``bank_h``, then rolling hills up to ``hill_amp`` (fractal,
    rounded by a blur so slopes stay natural), a little small-scale relief; under water a
    gently deepening bed."""
    r = np.hypot(X, Z)
    low = noise.fbm(X / 90 + seed, Z / 90, 4, gain=0.45, fields=1)[:, 0].reshape(X.shape)
    mid = noise.fbm(X / 20 - seed, Z / 20, 3, offset=0.5, fields=1)[:, 0].reshape(X.shape)
    small = noise.fbm(X / 4 + seed, Z / 4 - seed, 2, offset=1.1, fields=1)[:, 0].reshape(X.shape)
    land = np.clip(s, 0, None)
    bank = bank_h * (1 - np.exp(-land / bank_w)) * (1 + 0.15 * mid)
    hills = hill_amp * (0.6 + 0.4 * np.tanh(1.2 * low) + 0.05 * mid)
    hill_w = max(hill_w, 3.0 * hill_amp)  # slopes of ~1:3 at most on average
    hills = hills * _smooth(hill_start, hill_start + hill_w, land) * _smooth(0, 30, r - 15)
    height = bank + hills
    sigma = 2.0 / GRID_RES
    height = cv2.GaussianBlur(height.astype(np.float32), (0, 0), sigma)
    height = height + 0.15 * small * _smooth(0, 2, land)
    under = -0.3 + 0.15 * np.clip(s, -20, 0) + 0.1 * small
    return np.where(s > 0, np.maximum(height, 0.02), np.minimum(under, -0.05)).astype(np.float32)


def _forest(rng, family, s, X, Z, heights, seed):
    """Woodland as a canopy layer on the heightfield: patches (fractal noise) of ground a
    little behind the shore get a 5-16 m canopy of clumpy crowns. Returns the forest weight
    grid (0..1, for the material) and the heights with the canopy added."""
    levels = {  # all four are drawn, whichever the family (version 1's draws)
        "lake": rng.uniform(-0.8, 0.4),
        "river": rng.uniform(-0.8, 0.3),
        "pond": rng.uniform(-0.4, 0.8),
        "town": rng.uniform(0.6, 1.2),
    }
    level = levels["town" if family == "canal" else family]
    gap = rng.uniform(1.0, 8.0) if family not in ("town", "canal") else 25.0
    patches = noise.fbm(X / 45 + seed, Z / 45, 3, offset=3.3, fields=1)[:, 0].reshape(X.shape)
    edge = noise.fbm(X / 6 - seed, Z / 6, 2, offset=4.1, fields=1)[:, 0].reshape(X.shape)
    fw = (patches + 0.25 * edge > level) & (s + 2.0 * edge > gap) & (heights > 0.2)
    # no copses smaller than ~10 m (they would be cones of canopy), soft 2 m edges
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (21, 21))
    fw = cv2.morphologyEx(fw.astype(np.uint8), cv2.MORPH_OPEN, disc).astype(np.float32)
    fw = cv2.GaussianBlur(fw, (0, 0), 2.0 / GRID_RES)
    crowns = noise.fbm(X / 5.0 + seed, Z / 5.0, 2, gain=0.4, offset=5.7, fields=1)[:, 0].reshape(
        X.shape
    )
    stand = noise.fbm(X / 25 - seed, Z / 25, 2, offset=6.1, fields=1)[:, 0].reshape(X.shape)
    canopy_h = rng.uniform(6.0, 13.0) * np.clip(1 + 0.15 * stand, 0.7, 1.3)
    canopy = canopy_h * _smooth(0.0, 1.0, fw) * np.clip(1 + 0.1 * crowns, 0.75, 1.25)
    canopy = cv2.GaussianBlur(canopy.astype(np.float32), (0, 0), 2.0 / GRID_RES)
    return fw.astype(np.float32), np.minimum(heights + canopy, 45.0).astype(np.float32)


def _smooth(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


def _shore_distance_for_coverage(cam: Camera, pitch_deg: float, coverage: float) -> float:
    """Horizontal distance of a shoreline whose image row leaves ``coverage`` of the image
    (rows below it) to the water, for a level-roll camera."""
    fy, cy = cam.K[1, 1], cam.K[1, 2]
    v = cam.height * (1 - coverage)
    below_axis = np.arctan((v - cy) / fy)
    depression = below_axis - np.radians(pitch_deg)
    if depression <= np.radians(0.3):
        return R_MAX
    return float(cam.height_m / np.tan(depression))


def _view_points(rng, n, hfov_deg, r_lo, r_hi):
    """``n`` random horizontal points in the view wedge (plus margin), radius in [r_lo, r_hi]."""
    half = np.radians(hfov_deg / 2 + 8)
    a = rng.uniform(-half, half, n)
    r = np.sqrt(rng.uniform(r_lo**2, r_hi**2, n))
    return r * np.sin(a), r * np.cos(a)


# ----------------------------------------------------------------------------- families


def _family_camera(family: str, rng) -> float:
    lo, hi = {
        "lake": (2.0, 15.0),
        "town": (2.0, 12.0),
        "pond": (1.5, 4.0),
        "river": (1.5, 8.0),
        "canal": (1.5, 12.0),
    }[family]
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _azimuth_noise(az, freq, seed):
    """Smooth periodic noise of the azimuth (bays and headlands, no radial spikes)."""
    return noise.fbm(np.cos(az) * freq + seed, np.sin(az) * freq, 2, fields=1)[:, 0].reshape(
        az.shape
    )


def _lake(b: _Builder, rng, X, Z, d0, hfov, season, seed, version=1):
    az = np.arctan2(X, Z)
    wobble = _azimuth_noise(az, rng.uniform(1.5, 3.0), seed)
    side = rng.uniform(-0.35, 0.35)
    dist = d0 * np.exp(0.25 * wobble + side * az)
    s = np.hypot(X, Z) - dist
    heights = _profile(
        rng,
        s,
        X,
        Z,
        rng.uniform(0.5, 2.5),
        rng.uniform(2, 8),
        rng.uniform(5, 28 if version == 1 else 40),  # version 2: mountains as well
        rng.uniform(8, 35),
        rng.uniform(15, 40),
        seed,
    )
    return s, heights


def _pond(b, rng, X, Z, d0, hfov, season, seed):
    az = np.arctan2(X, Z)
    wobble = _azimuth_noise(az, rng.uniform(2.0, 4.0), -seed)
    dist = d0 * np.exp(0.25 * wobble + rng.uniform(-0.3, 0.3) * az)
    s = np.hypot(X, Z) - dist
    heights = _profile(
        rng,
        s,
        X,
        Z,
        rng.uniform(0.3, 1.2),
        rng.uniform(1, 4),
        rng.uniform(3, 15),
        rng.uniform(8, 30),
        rng.uniform(15, 40),
        seed,
    )
    return s, heights


def _town(b, rng, X, Z, d0, hfov, season, seed, beta):
    along = X * np.cos(beta) + Z * np.sin(beta)
    across = -X * np.sin(beta) + Z * np.cos(beta)
    s = across - d0
    heights = _profile(
        rng, s, X, Z, 0.1, 1.0, rng.uniform(5, 30), rng.uniform(25, 45), rng.uniform(15, 40), seed
    )
    quay_h = rng.uniform(0.8, 2.2)
    heights = np.where(s > 0, heights + quay_h, heights).astype(np.float32)
    return s, heights, quay_h, along


def _river(b, rng, X, Z, d0, hfov, season, seed):
    width = rng.uniform(14, 45)
    amp = rng.uniform(0, 10)
    phase = rng.uniform(0, 6.3)
    period = rng.uniform(30, 60)
    shift = rng.uniform(-0.3, 0.3) * width

    def centre(z):
        return amp * np.sin(np.asarray(z) / period + phase) - amp * np.sin(phase) + shift

    s_banks = np.abs(X - centre(Z)) - width / 2
    s_end = Z - d0
    s = np.maximum(s_banks, s_end)
    heights = _profile(
        rng,
        s,
        X,
        Z,
        rng.uniform(0.5, 2.0),
        rng.uniform(1.5, 5),
        rng.uniform(6, 25),
        rng.uniform(6, 25),
        rng.uniform(15, 40),
        seed,
    )
    return s, heights, dict(centre=centre, width=width)


def _canal(rng, X, Z, d0, seed):
    """Generator version 2's canal: water ``12-35`` m wide between quays, ending at ``d0``;
    flat built-up banks with hills far behind. Returns the shore distance, the heights and
    the layout (``centre``, ``width``, ``quay_h``)."""
    width = rng.uniform(12, 35)
    centre = structures.canal_centre(rng, width)
    s = np.maximum(np.abs(X - centre(Z)) - width / 2, Z - d0)
    heights = _profile(
        rng, s, X, Z, 0.1, 1.0, rng.uniform(5, 25), rng.uniform(30, 45), rng.uniform(15, 40), seed
    )
    quay_h = rng.uniform(0.8, 2.5)
    heights = np.where(s > 0, heights + quay_h, heights).astype(np.float32)
    return s, heights, dict(centre=centre, width=width, quay_h=quay_h)


def build_scene(
    rng: np.random.Generator, width: int, height: int, version: int = 1, **options
) -> Scene:
    """Draw one scene from ``rng`` with generator ``version`` (``GENERATOR_VERSIONS``).
    ``options`` override random choices: ``family``, ``camera_height``, ``pitch_deg``,
    ``roll_deg``, ``yaw_deg``, ``hfov_deg``, ``ripple`` (normal slope std in radians, 0 = calm),
    ``sunny`` (bool), ``coverage`` (target water fraction)."""
    if version not in GENERATOR_VERSIONS:
        raise ValueError(f"generator version must be one of {GENERATOR_VERSIONS}, got {version!r}")
    families = FAMILIES if version == 1 else FAMILIES_V2
    family = options.get("family") or families[int(rng.integers(len(families)))]
    if family not in families:
        raise ValueError(
            f"family must be one of {families} (generator version {version}), got {family!r}"
        )
    h = float(options.get("camera_height") or _family_camera(family, rng))
    hfov = float(options.get("hfov_deg") or rng.uniform(55, 80))
    K = intrinsics(width, height, hfov)
    vhalf = np.degrees(np.arctan((height / 2) / K[1, 1]))
    p = options.get("pitch_deg")
    pitch = float(p if p is not None else rng.uniform(-min(15.0, vhalf - 1.5), 3.0))
    coverage = float(options.get("coverage") or rng.uniform(0.22, 0.55))
    if family in ("river", "canal") and p is None:
        # the river reaches (nearly) to the horizon: place the horizon so that the water,
        # ~3/4 of the image below it, covers about the target fraction
        v_h = height * (1 - min(coverage / 0.75, 0.9))
        pitch = float(np.clip(np.degrees(np.arctan((v_h - K[1, 2]) / K[1, 1])), -15.0, 3.0))
    r = options.get("roll_deg")
    roll = float(r if r is not None else rng.uniform(-3, 3))
    yw = options.get("yaw_deg")
    yaw = float(yw if yw is not None else rng.uniform(0, 360))
    cam = Camera(K, rotation_heading_from_camera(pitch, roll), h, width, height)

    d_cov = _shore_distance_for_coverage(cam, pitch, coverage)
    season_name = _choice(rng, list(SEASONS))
    season = SEASONS[season_name]
    seed = float(rng.uniform(0, 200))
    b = _Builder(rng, h)
    X, Z, x0, z0 = _grid()

    rocks = _choice(rng, ROCKS)
    sand = _jitter(rng, _choice(rng, SANDS))
    lo, hi = {
        "lake": (30, 90),
        "town": (22, 75),
        "pond": (10, 35),
        "river": (50, 100),
        "canal": (45, 100),
    }[family]
    d0 = float(np.clip(d_cov, lo, hi))
    extra = {}
    if family == "lake":
        s, heights = _lake(b, rng, X, Z, d0, hfov, season, seed, version)
    elif family == "pond":
        s, heights = _pond(b, rng, X, Z, d0, hfov, season, seed)
    elif family == "town":
        beta = rng.uniform(-0.35, 0.35)
        s, heights, quay_h, along = _town(b, rng, X, Z, d0, hfov, season, seed, beta)
        extra = dict(beta=beta, quay_h=quay_h)
    elif family == "river":
        d0 = float(rng.uniform(lo, hi))
        s, heights, extra = _river(b, rng, X, Z, d0, hfov, season, seed)
    else:
        d0 = float(rng.uniform(lo, hi))
        s, heights, extra = _canal(rng, X, Z, d0, seed)

    forest, heights = _forest(rng, family, s, X, Z, heights, seed)
    terrain_mat = b.material(
        mat.TerrainMaterial(
            h,
            season["grass"],
            season["grass2"],
            season["forest"],
            season["forest2"],
            _jitter(rng, rocks[0]),
            sand,
            (0.04, 0.035, 0.03),
            woodland=forest,
            grid=(x0, z0, GRID_RES),
            rock_slope=float(rng.uniform(0.25, 0.45)),
            sand_height=float(rng.uniform(0.1, 0.45)),
            seed=seed,
        )
    )
    b.terrain = Terrain(heights, x0, z0, GRID_RES, h, R_MAX, terrain_mat)
    b.shore = s.astype(np.float32)
    moss = tuple(0.6 * np.asarray(season["grass"]))
    rock_mat = b.material(
        mat.RockMaterial(
            _jitter(rng, rocks[0]),
            _jitter(rng, rocks[1]),
            moss,
            h,
            seed,
            float(rng.uniform(0, 0.6)),
        )
    )
    wood = b.material(mat.WoodMaterial(_jitter(rng, _choice(rng, WOODS)), 1, seed))
    _populate(b, rng, family, hfov, d0, season, rock_mat, wood, extra, version)

    light, sky = _lighting(rng, options.get("sunny"), yaw)
    ripple = options.get("ripple")
    if ripple is None:
        ripple = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.001, 0.006))
    water = Water(
        body=np.asarray(_jitter(rng, _choice(rng, WATERS), 0.15), np.float32),
        ripple=float(ripple),
        wavelength=float(rng.uniform(0.6, 3.0)),
        wind=float(rng.uniform(0, 2 * np.pi)),
        seed=float(rng.uniform(0, 100)),
    )
    haze = float(
        np.exp(rng.uniform(np.log(800), np.log(5000)))
        if light.sunny
        else np.exp(rng.uniform(np.log(400), np.log(2000)))
    )
    scene = Scene(
        family=family,
        camera=cam,
        pitch_deg=pitch,
        roll_deg=roll,
        yaw_deg=yaw,
        hfov_deg=hfov,
        prims=b.prims,
        terrain=b.terrain,
        materials=b.materials,
        sky=sky,
        light=light,
        water=water,
        haze_distance=haze,
        shore_distance=d0,
        info=dict(season=season_name, target_coverage=coverage),
    )
    return scene


def _populate(b: _Builder, rng, family, hfov, d0, season, rock_mat, wood, extra, version=1):
    """Trees, rocks, buildings, posts and fences (version 2: bridges and boats) for the
    family."""

    def on_land(n, r_lo, r_hi, s_lo, s_hi, e_max=40.0):
        xs, zs = _view_points(rng, n * 6, hfov, r_lo, r_hi)
        sd = b.shore_dist(xs, zs)
        hgt = b.terrain.height(np.float32(xs), np.float32(zs))
        ok = (sd > s_lo) & (sd < s_hi) & (hgt > 0.05) & (hgt < e_max)
        return list(zip(xs[ok][:n], zs[ok][:n], strict=True))

    def in_water(n, r_lo, r_hi, s_lo, s_hi):
        xs, zs = _view_points(rng, n * 6, hfov, r_lo, r_hi)
        sd = b.shore_dist(xs, zs)
        ok = (sd > s_lo) & (sd < s_hi)
        return list(zip(xs[ok][:n], zs[ok][:n], strict=True))

    conifer_share = rng.uniform(0, 1) if family in ("lake", "river") else rng.uniform(0, 0.3)
    more = 1 if version == 1 else 2  # version 2: twice the trees along lakes and rivers
    if family == "lake":
        for x, z in on_land(int(rng.integers(4, 16 * more)), d0 * 0.7, R_MAX - 8, 0.5, 25):
            b.tree(x, z, season, rng.random() < conifer_share, rng.uniform(0.8, 1.4))
        for x, z in on_land(int(rng.integers(0, 5)), d0 * 0.7, R_MAX - 8, -0.5, 4):
            b.rock(x, z, rng.uniform(0.5, 2.0), rock_mat)
        for x, z in in_water(int(rng.integers(0, 4)), 6, d0 * 1.2, -10, -0.5):
            b.rock(x, z, rng.uniform(0.3, 1.3), rock_mat, in_water=True)
        if rng.random() < 0.35:
            pts = on_land(1, d0 * 0.8, d0 * 1.6, 3, 15, 8)
            for x, z in pts:
                g = b.ground(x, z)
                w, dep = rng.uniform(4, 8), rng.uniform(4, 7)
                b.house((x, z), rng.uniform(0, 6.3), w, dep, rng.uniform(3, 5), 1, rng, g)
        if rng.random() < 0.35:
            _jetty(b, rng, hfov, wood)
    elif family == "pond":
        for x, z in on_land(int(rng.integers(6, 18)), d0 * 0.6, min(d0 * 2.5, R_MAX - 5), 0.3, 30):
            b.tree(x, z, season, rng.random() < conifer_share, rng.uniform(0.6, 1.2))
        for x, z in in_water(int(rng.integers(2, 9)), 3, d0 * 1.2, -8, 0.5):
            b.rock(x, z, rng.uniform(0.25, 1.2), rock_mat, in_water=True)
        for x, z in on_land(int(rng.integers(1, 6)), d0 * 0.6, d0 * 1.5, -0.5, 5):
            b.rock(x, z, rng.uniform(0.4, 1.6), rock_mat)
        if rng.random() < 0.5:
            _fence(b, rng, hfov, d0, wood)
        if rng.random() < 0.3:
            for x, z in in_water(int(rng.integers(2, 6)), 4, d0, -8, -0.5):
                b.post(x, z, rng.uniform(0.4, 1.5), rng.uniform(0.08, 0.15), wood)
    elif family == "river":
        for x, z in on_land(int(rng.integers(8, 26 * more)), 5, R_MAX - 8, 0.5, 18):
            b.tree(x, z, season, rng.random() < conifer_share, rng.uniform(0.7, 1.4))
        for x, z in on_land(int(rng.integers(1, 6)), 5, R_MAX - 15, -0.5, 3):
            b.rock(x, z, rng.uniform(0.4, 1.8), rock_mat)
        for x, z in in_water(int(rng.integers(0, 5)), 4, 60, -6, -0.3):
            b.rock(x, z, rng.uniform(0.3, 1.2), rock_mat, in_water=True)
        if rng.random() < 0.4:
            _fence(b, rng, hfov, None, wood)
        if version >= 2 and rng.random() < 0.35:
            zb = rng.uniform(12.0, max(d0 - 10.0, 14.0))
            stone = structures.stone_material(b, rng)
            span = extra["width"] + 2.0
            structures.bridge(b, rng, float(extra["centre"](zb)), zb, span, 1.0, stone)
    elif family == "town":
        _town_layout(b, rng, hfov, d0, season, wood, extra, version)
    else:
        structures.canal_layout(
            b, rng, extra["centre"], extra["width"], d0, extra["quay_h"], season, R_MAX, d0
        )
    if version >= 2 and family in ("lake", "town", "river") and rng.random() < 0.3:
        for x, z in in_water(int(rng.integers(1, 4)), 6, d0 * 1.1, -12, -2):
            structures.boat(b, rng, x, z, d0)


def _jetty(b: _Builder, rng, hfov, wood):
    """A plank jetty on posts reaching from the shore into the water."""
    a = np.radians(rng.uniform(-hfov / 2, hfov / 2))
    deck = b.material(
        mat.WoodMaterial(_jitter(rng, _choice(rng, WOODS)), 0, rng.uniform(0, 50), plank=0.2)
    )
    # walk from the far shore towards the camera
    r_shore = None
    for r in np.arange(8, R_MAX - 10, 1.0):
        if b.shore_dist(np.sin(a) * r, np.cos(a) * r)[0] > 0.5:
            r_shore = r
            break
    if r_shore is None:
        return
    length = rng.uniform(6, min(25, r_shore - 4))
    if length < 4:
        return
    width = rng.uniform(1.5, 3)
    e = rng.uniform(0.4, 1.2)
    mid_r = r_shore - length / 2 + 1
    cx, cz = np.sin(a) * mid_r, np.cos(a) * mid_r
    yaw = np.pi / 2 - a  # local x along the jetty
    b.prims.append(Box((cx, b.y(e), cz), (length / 2, 0.08, width / 2), deck, yaw=yaw))
    for k in range(int(length // 2.5) + 1):
        rr = r_shore + 1 - k * 2.5
        for side in (-1, 1):
            px = np.sin(a) * rr + side * np.cos(a) * width / 2 * 0.9
            pz = np.cos(a) * rr - side * np.sin(a) * width / 2 * 0.9
            b.post(px, pz, e + 0.05, 0.09, wood)


def _fence(b: _Builder, rng, hfov, d0, wood):
    """A post-and-rail fence on land near the water."""
    xs, zs = _view_points(rng, 60, hfov, 8, R_MAX - 20)
    sd = b.shore_dist(xs, zs)
    ok = np.nonzero((sd > 1.0) & (sd < 6.0))[0]
    if ok.size == 0:
        return
    x, z = xs[ok[0]], zs[ok[0]]
    g = b.ground(x, z)
    ang = rng.uniform(0, np.pi)
    direction = (np.cos(ang), 0.0, np.sin(ang))
    length = rng.uniform(6, 20)
    start = (x - direction[0] * length / 2, b.y(g - 0.1), z - direction[2] * length / 2)
    b.prims.append(
        Panel(
            start,
            direction,
            length,
            rng.uniform(0.9, 1.4),
            wood,
            spacing=rng.uniform(1.5, 2.5),
            post_width=rng.uniform(0.08, 0.14),
        )
    )


def _town_layout(b: _Builder, rng, hfov, d0, season, wood, extra, version=1):
    beta, quay_h = extra["beta"], extra["quay_h"]
    along = np.array([np.cos(beta), 0.0, np.sin(beta)])
    across = np.array([-np.sin(beta), 0.0, np.cos(beta)])
    stone = structures.stone_material(b, rng)
    half_span = (d0 + 20) * np.tan(np.radians(hfov / 2 + 12)) + 10
    # quay wall along the bank (its face is the shoreline)
    mid = across * (d0 - 0.5)
    b.prims.append(
        Box(
            (mid[0], b.y((quay_h - 1.5) / 2), mid[2]),
            (half_span, (quay_h + 1.5) / 2 + 0.05, 0.6),
            stone,
            yaw=-beta,
        )
    )
    setback = rng.uniform(3, 10)
    pos = -half_span
    while pos < half_span:
        w = rng.uniform(5, 14)
        gap = rng.uniform(0, 3) if rng.random() < 0.6 else 0.0
        if rng.random() < 0.15:  # an open lot with a tree
            c = along * (pos + w / 2) + across * (d0 + setback + 2)
            b.tree(c[0], c[2], season, False, rng.uniform(0.9, 1.3))
        else:
            depth = rng.uniform(7, 12)
            floors = int(rng.integers(2, 6 if version == 1 else 10))
            height = floors * rng.uniform(2.8, 3.4)
            c = along * (pos + w / 2) + across * (d0 + setback + depth / 2 + rng.uniform(-0.5, 0.5))
            if np.hypot(c[0], c[2]) + depth < R_MAX:
                g = b.ground(c[0], c[2])
                b.house((c[0], c[2]), -beta, w, depth, height, floors, rng, g)
        pos += w + gap
    if version >= 2 and rng.random() < 0.5:  # a taller row behind the first
        back = setback + rng.uniform(14, 22)
        pos = -half_span
        while pos < half_span:
            w = rng.uniform(8, 18)
            depth = rng.uniform(8, 12)
            floors = int(rng.integers(4, 12))
            height = floors * rng.uniform(2.8, 3.4)
            c = along * (pos + w / 2) + across * (d0 + back + depth / 2)
            if np.hypot(c[0], c[2]) + depth < R_MAX:
                b.house((c[0], c[2]), -beta, w, depth, height, floors, rng, b.ground(c[0], c[2]))
            pos += w + rng.uniform(0, 6)
    # trees and lamps on the quay
    for _ in range(int(rng.integers(0, 6))):
        a = rng.uniform(-half_span, half_span)
        c = along * a + across * (d0 + rng.uniform(1.5, setback - 0.5))
        b.tree(c[0], c[2], season, False, rng.uniform(0.7, 1.1))
    if rng.random() < 0.6:
        lamp = b.material(mat.WoodMaterial((0.03, 0.03, 0.03), 1, 0.0))
        spacing = rng.uniform(10, 20)
        for a in np.arange(-half_span, half_span, spacing):
            c = along * a + across * (d0 + 1.0)
            b.prims.append(Cylinder(c[0], c[2], b.y(quay_h + 4.0), b.y(quay_h), 0.07, lamp))
            b.prims.append(Ellipsoid((c[0], b.y(quay_h + 4.1), c[2]), (0.25, 0.2, 0.25), lamp))
    if rng.random() < 0.4:  # mooring posts in front of the quay
        for a in np.arange(-half_span, half_span, rng.uniform(4, 9)):
            c = along * a + across * (d0 - rng.uniform(1.5, 3))
            b.post(c[0], c[2], quay_h + rng.uniform(-0.5, 0.5), rng.uniform(0.1, 0.18), wood)


def _lighting(rng, sunny, yaw_deg) -> tuple[Lighting, Sky]:
    sunny = bool(rng.random() < 0.65) if sunny is None else bool(sunny)
    elev = np.radians(rng.uniform(8, 60))
    az = np.radians(rng.uniform(-180, 180))  # relative to the camera heading
    sun_dir = np.array(
        [np.sin(az) * np.cos(elev), -np.sin(elev), np.cos(az) * np.cos(elev)], np.float32
    )
    warm = np.clip(1.0 - np.exp(-np.degrees(elev) / 12), 0, 1)  # low sun is warmer
    sun_col = np.array([1.0, 0.78 + 0.17 * warm, 0.55 + 0.35 * warm], np.float32)
    if sunny:
        zenith = np.array(_jitter(rng, (0.16, 0.32, 0.75), 0.15), np.float32)
        horizon = np.array(_jitter(rng, (0.62, 0.72, 0.85), 0.08), np.float32)
        horizon = horizon * (0.85 + 0.15 * warm) + (1 - warm) * np.array(
            [0.25, 0.12, 0.0], np.float32
        )
        cover = rng.uniform(0.0, 0.6)
        light = Lighting(
            True,
            sun_dir,
            sun_col * rng.uniform(2.6, 3.4),
            zenith * 0.55 + horizon * 0.45,
            np.array([0.12, 0.12, 0.09], np.float32),
            float(np.degrees(elev)),
            float(np.degrees(az)),
        )
        cloud, shade = (
            np.array([1.25, 1.22, 1.18], np.float32),
            np.array([0.55, 0.58, 0.66], np.float32),
        )
        glow = 1.0
    else:
        grey = rng.uniform(0.7, 1.1)
        zenith = np.array(_jitter(rng, (0.62, 0.65, 0.7), 0.05), np.float32) * grey
        horizon = np.array(_jitter(rng, (0.85, 0.86, 0.88), 0.04), np.float32) * grey
        cover = rng.uniform(0.75, 1.0)
        light = Lighting(
            False,
            sun_dir,
            sun_col * 0.25,
            horizon * 1.2,
            horizon * 0.2,
            float(np.degrees(elev)),
            float(np.degrees(az)),
        )
        cloud, shade = horizon * 1.05, horizon * 0.6
        glow = 0.0
    haze_col = horizon * (1.0 if sunny else 0.95)
    ridges = []
    n_ridges = int(rng.integers(1, 4))
    for i in range(n_ridges):
        far = (n_ridges - i) / n_ridges
        base = np.radians(rng.uniform(0.2, 1.5))
        amp = np.radians(rng.uniform(0.5, 5.0)) * (0.6 + 0.4 * far)
        tone = np.array(_jitter(rng, (0.1, 0.13, 0.1), 0.2), np.float32)
        colour = haze_col * (0.55 + 0.35 * far) + tone * (0.45 - 0.35 * far)
        ridges.append(
            (float(base), float(amp), float(rng.uniform(2, 6)), float(rng.uniform(0, 100)), colour)
        )
    sky = Sky(
        zenith=zenith,
        horizon=horizon,
        sun_dir=sun_dir,
        sun_color=sun_col,
        glow=glow,
        cloud_cover=float(cover),
        cloud_color=cloud,
        cloud_shade=shade,
        cloud_scale=float(rng.uniform(1500, 4000)),
        cloud_offset=rng.uniform(0, 100, 2).astype(np.float32),
        ridges=ridges,
        haze=haze_col,
    )
    return light, sky
