"""The generator's compiled kernels reproduce its NumPy references bit for bit.

``reflectdepth.data.synth.kernels`` replaces the noise octaves and the terrain march with
numba loops; a dataset must come out byte-identical either way (its accuracy tables were
measured on data rendered by the references). Checked per function on random inputs and
end to end on whole scenes of every family.
"""

from __future__ import annotations

import numpy as np
import pytest

from reflectdepth.data.synth import FAMILIES, kernels, noise, render_scene
from reflectdepth.data.synth.generate import build_scene


def _footprints(rng: np.random.Generator, n: int):
    """The footprint forms callers pass: none, a scalar, float32 and float64 per point, and
    one value broadcast."""
    return [
        None,
        float(rng.uniform(0.0, 0.5)),
        rng.uniform(0.0, 0.6, n).astype(np.float32),
        rng.uniform(0.0, 0.6, n),
        np.array([0.07], np.float32),
    ]


@pytest.mark.parametrize("trial", range(6))
def test_fbm_and_its_gradient_match_the_references_exactly(trial):
    rng = np.random.default_rng(trial)
    n = int(rng.integers(1, 3000))
    scale = rng.uniform(0.1, 400.0)
    x = (rng.standard_normal(n) * scale).astype(np.float32)
    y = (rng.standard_normal(n) * scale).astype(np.float32)
    octaves, gain, offset = int(rng.integers(1, 6)), float(rng.uniform(0.3, 0.7)), trial * 1.3
    for footprint in _footprints(rng, n):
        for fields in (1, 2, 3, 4):
            fast = noise.fbm(x, y, octaves, gain, footprint, offset, fields)
            ref = noise.fbm_reference(x, y, octaves, gain, footprint, offset, fields)
            assert fast.shape == (n, fields) and fast.dtype == np.float32
            np.testing.assert_array_equal(fast, ref)
        grad = noise.fbm_grad(x, y, octaves, gain, footprint, offset)
        np.testing.assert_array_equal(
            grad, noise.fbm_grad_reference(x, y, octaves, gain, footprint, offset)
        )
    # the 3-D noise sums three planar ones
    X = np.stack([x, y, x - y])
    np.testing.assert_array_equal(noise.solid(X, 2, fields=2), noise.solid(X, 2)[:, :2])


def test_fbm_gives_nan_for_non_finite_coordinates_like_opencv():
    x = np.array([0.3, np.nan, np.inf, -np.inf, 5.0], np.float32)
    y = np.zeros(5, np.float32)
    with np.errstate(invalid="ignore"):  # OpenCV's path reduces inf modulo the tile
        fast, ref = noise.fbm(x, y, 3), noise.fbm_reference(x, y, 3)
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref))
    assert np.isnan(fast[1:4]).all() and np.isfinite(fast[[0, 4]]).all()
    np.testing.assert_array_equal(fast[[0, 4]], ref[[0, 4]])


def test_fbm_rejects_a_bad_field_count():
    with pytest.raises(ValueError, match="fields"):
        noise.fbm(np.zeros(3), np.zeros(3), fields=5)


def test_the_switch_runs_the_references():
    x = np.linspace(-3, 3, 50, dtype=np.float32)
    assert kernels.enabled()
    with kernels.disabled():
        assert not kernels.enabled()
        off = noise.fbm(x, x, 3, footprint=np.full(50, 0.05, np.float32))
    assert kernels.enabled()
    np.testing.assert_array_equal(off, noise.fbm(x, x, 3, footprint=np.full(50, 0.05, np.float32)))


@pytest.mark.parametrize("family", ["lake", "river"])
def test_terrain_march_matches_the_reference_exactly(family):
    scene = build_scene(np.random.default_rng(3), 160, 80, family=family)
    terrain = scene.terrain
    cam = scene.camera
    v, u = np.mgrid[0:80, 0:160].astype(np.float32)
    D, _ = cam.pixel_rays(u.ravel(), v.ravel())
    t_max = np.full(D.shape[1], np.inf, np.float32)
    origin = np.zeros((3, 1), np.float32)
    fast = terrain.intersect(origin, D, t_max)
    with kernels.disabled():
        ref = terrain.intersect(origin, D, t_max)
    assert np.isfinite(fast).mean() > 0.05  # the scene's land is actually hit
    np.testing.assert_array_equal(fast, ref)
    # rays starting on the water (reflection rays: their own origins)
    hit = np.isfinite(fast) & (D[1] > 0.05)
    P = D[:, hit] * (cam.height_m / D[1, hit])
    R = D[:, hit] * np.array([[1], [-1], [1]], np.float32)
    fast_r = terrain.intersect(P, R, np.full(R.shape[1], np.inf, np.float32))
    with kernels.disabled():
        ref_r = terrain.intersect(P, R, np.full(R.shape[1], np.inf, np.float32))
    np.testing.assert_array_equal(fast_r, ref_r)


@pytest.mark.parametrize("family", FAMILIES)
def test_scenes_render_byte_identical_with_and_without_kernels(family):
    fast = render_scene(11, 128, 64, family=family)
    with kernels.disabled():
        ref = render_scene(11, 128, 64, family=family)
    for name in ("rgb", "depth", "mask", "reflection_depth"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
