"""Built structures of generator version 2: canals lined with buildings, bridges, boats.

Each function adds primitives to a scene builder (``scenes._Builder``: ``b.prims``,
``b.material(m)``, ``b.y(e)`` for the heading-frame y of a height ``e`` metres above the water,
``b.ground(x, z)``, ``b.house(...)``) and draws its random choices from ``rng`` in a fixed
order, so a seed still fixes the scene. Coordinates are the heading frame of ``scenes``:
x right, y down, z forward (metres), the camera above (0, 0).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from reflectdepth.data.synth import materials as mat
from reflectdepth.data.synth.primitives import Box

HULLS = [
    (0.5, 0.5, 0.48),
    (0.08, 0.12, 0.25),
    (0.35, 0.06, 0.04),
    (0.06, 0.06, 0.06),
    (0.2, 0.3, 0.18),
    (0.55, 0.45, 0.2),
]
"""Hull paint colours (linear albedo)."""


def choice(rng: np.random.Generator, items):
    """One of ``items``, uniformly."""
    return items[int(rng.integers(len(items)))]


def jitter(rng: np.random.Generator, colour, amount: float = 0.12) -> tuple:
    """Vary a colour's brightness by ~``amount`` (log scale) and its hue by a third of it."""
    c = np.asarray(colour) * np.exp(rng.normal(0, amount) + rng.normal(0, amount / 3, 3))
    return tuple(float(v) for v in np.clip(c, 0, 0.9))


def stone_material(b, rng: np.random.Generator) -> int:
    """A dressed-stone material (quay walls, bridges) of the builder ``b``: its index."""
    colour = jitter(rng, (0.2, 0.19, 0.17), 0.15)
    return b.material(mat.StoneMaterial(colour, b.h, rng.uniform(0, 50)))


def bridge(
    b, rng: np.random.Generator, x_mid: float, z: float, span: float, bank_e: float, stone: int
) -> None:
    """A flat stone bridge across the water along x at distance ``z`` (m): a deck 1-4 m above
    the banks (height ``bank_e`` above the water), parapets, and piers every 8-15 m standing in
    the water when the span (``span`` m of water) needs them."""
    deck_e = bank_e + rng.uniform(1.0, 4.0)
    thick = rng.uniform(0.6, 1.3)
    deck_w = rng.uniform(5.0, 12.0)
    half_len = span / 2 + rng.uniform(6.0, 15.0)
    b.prims.append(
        Box((x_mid, b.y(deck_e - thick / 2), z), (half_len, thick / 2, deck_w / 2), stone)
    )
    parapet = rng.uniform(0.8, 1.3)
    for side in (-1, 1):
        centre = (x_mid, b.y(deck_e + parapet / 2), z + side * (deck_w / 2 - 0.15))
        b.prims.append(Box(centre, (half_len, parapet / 2, 0.15), stone))
    piers = int(span // rng.uniform(8.0, 15.0))
    pier_half = rng.uniform(0.5, 1.1)
    bottom, top = -2.0, deck_e - thick
    for k in range(1, piers + 1):
        x = x_mid - span / 2 + span * k / (piers + 1)
        centre = (x, b.y((top + bottom) / 2), z)
        b.prims.append(Box(centre, (pier_half, (top - bottom) / 2, deck_w / 2 * 0.9), stone))


def boat(b, rng: np.random.Generator, x: float, z: float, seed: float) -> None:
    """A small boat afloat at (x, z): a painted hull 3-9 m long, 0.4-1 m above the water and
    0.5 m below it, and sometimes a cabin."""
    length = rng.uniform(3.0, 9.0)
    beam = length * rng.uniform(0.28, 0.4)
    free = rng.uniform(0.4, 1.0)
    yaw = rng.uniform(0.0, 2 * np.pi)
    hull = b.material(mat.WoodMaterial(jitter(rng, choice(rng, HULLS), 0.15), 0, seed, plank=0.3))
    b.prims.append(
        Box((x, b.y((free - 0.5) / 2), z), (length / 2, (free + 0.5) / 2, beam / 2), hull, yaw=yaw)
    )
    if rng.random() < 0.5:
        cabin = b.material(mat.WoodMaterial(jitter(rng, choice(rng, HULLS), 0.15), 1, seed + 7))
        ch = rng.uniform(0.9, 1.8)
        offset = rng.uniform(-0.2, 0.2) * length
        cx, cz = x + np.cos(yaw) * offset, z - np.sin(yaw) * offset
        b.prims.append(
            Box(
                (cx, b.y(free + ch / 2), cz),
                (length * rng.uniform(0.15, 0.25), ch / 2, beam * 0.4),
                cabin,
                yaw=yaw,
            )
        )


def canal_centre(rng: np.random.Generator, width: float) -> Callable[[np.ndarray], np.ndarray]:
    """A gently bending canal's centre line x(z) (m), x(0) near 0."""
    amp = rng.uniform(0.0, 4.0)
    phase = rng.uniform(0.0, 6.3)
    period = rng.uniform(40.0, 80.0)
    shift = rng.uniform(-0.25, 0.25) * width
    return lambda z: amp * np.sin(np.asarray(z) / period + phase) - amp * np.sin(phase) + shift


def canal_layout(
    b,
    rng: np.random.Generator,
    centre,
    width: float,
    d0: float,
    quay_h: float,
    season: dict,
    r_max: float,
    seed: float,
) -> None:
    """Quay walls on both banks of a canal (centre line ``centre(z)``, ``width`` m of water,
    ending in a cross quay at ``d0`` m), rows of 2-10 storey buildings on both banks and
    across the end, sometimes a bridge, boats, and trees on the quays."""
    stone = stone_material(b, rng)
    wall_half = (quay_h + 1.5) / 2 + 0.05
    wall_y = b.y((quay_h - 1.5) / 2)
    for z0 in np.arange(-6.0, d0 + 1.0, 8.0):
        zm = min(z0 + 4.0, d0)
        for side in (-1, 1):
            x = float(centre(zm)) + side * (width / 2 + 0.5)
            b.prims.append(Box((x, wall_y, zm), (0.6, wall_half, 4.1), stone))
    end_x = float(centre(d0))
    b.prims.append(Box((end_x, wall_y, d0 + 0.5), (width / 2 + 1.0, wall_half, 0.6), stone))
    for side in (-1, 1):  # building rows along the banks, facades facing the water
        setback = rng.uniform(1.0, 6.0)
        pos = rng.uniform(-8.0, 2.0)
        while pos < d0 + 10:
            w = rng.uniform(6.0, 16.0)
            depth = rng.uniform(8.0, 14.0)
            floors = int(rng.integers(2, 11))
            height = floors * rng.uniform(2.8, 3.4)
            zc = pos + w / 2
            xc = float(centre(min(zc, d0))) + side * (width / 2 + setback + depth / 2)
            if np.hypot(xc, zc) + depth < r_max and zc > -4:
                b.house((xc, zc), np.pi / 2, w, depth, height, floors, rng, b.ground(xc, zc))
            pos += w + (rng.uniform(0, 3) if rng.random() < 0.4 else 0.0)
    setback = rng.uniform(2.0, 8.0)  # the row across the end
    pos = end_x - width / 2 - rng.uniform(5.0, 20.0)
    while pos < end_x + width / 2 + 20:
        w = rng.uniform(6.0, 16.0)
        depth = rng.uniform(8.0, 12.0)
        floors = int(rng.integers(2, 11))
        height = floors * rng.uniform(2.8, 3.4)
        xc, zc = pos + w / 2, d0 + 1 + setback + depth / 2
        if np.hypot(xc, zc) + depth < r_max:
            b.house((xc, zc), 0.0, w, depth, height, floors, rng, b.ground(xc, zc))
        pos += w
    if rng.random() < 0.55:
        zb = rng.uniform(12.0, max(d0 - 8.0, 14.0))
        bridge(b, rng, float(centre(zb)), zb, width + 1.0, quay_h, stone)
    for _ in range(int(rng.integers(0, 6)) if rng.random() < 0.5 else 0):
        zb = rng.uniform(6.0, d0 - 3.0)
        side = 1 if rng.random() < 0.5 else -1
        xb = float(centre(zb)) + side * (width / 2 - rng.uniform(1.5, 3.5))
        boat(b, rng, xb, zb, seed)
    for _ in range(int(rng.integers(0, 8))):
        zt = rng.uniform(4.0, d0)
        side = 1 if rng.random() < 0.5 else -1
        xt = float(centre(zt)) + side * (width / 2 + rng.uniform(1.5, 3.0))
        b.tree(xt, zt, season, False, rng.uniform(0.6, 1.0))
