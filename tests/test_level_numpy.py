"""The photometric level in NumPy (reflectdepth.level_numpy) against its torch original
(reflectdepth.reflection_level and the warp and losses it is built on)."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from reflectdepth import constants, geometry, level_numpy, losses, reflection_level, warp
from reflectdepth.data.synth import render_scene


@pytest.fixture(scope="module")
def scenes():
    return [render_scene(seed, 128, 64) for seed in (3, 5, 8)]


def _image(scene):
    return scene.rgb.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0)


def test_the_shared_constants_are_the_torch_modules():
    assert geometry.Z_EPS == constants.Z_EPS and losses.SQRT_EPS == constants.SQRT_EPS
    assert losses.PASSIM_EPS == constants.PASSIM_EPS
    assert reflection_level.LEVEL_RANGE == constants.LEVEL_RANGE


@pytest.mark.parametrize(
    "config",
    [{}, {"level_range": [0.5, 50.0], "level_hypotheses": 9, "level_downscale": 1,
          "pe_cap": 0.2, "loss": "ssim+l1", "kernel": 3, "gaussian": True, "occlusion": False},
     {"pe_cap": "auto", "alpha": 0.85}],
)  # fmt: skip
def test_sweep_options_read_a_config_as_the_torch_sweep_does(config):
    got, want = level_numpy.sweep_options(config), reflection_level.sweep_options(config)
    assert got.keys() == want.keys()
    assert np.array_equal(got.pop("levels"), want.pop("levels").numpy())
    assert got == want


def test_area_resize_and_mirror_pose_equal_torch():
    rng = np.random.default_rng(0)
    for h, w in ((64, 128), (67, 131)):  # an exact factor and a ragged one
        x = rng.random((3, h, w), dtype=np.float32)
        want = F.interpolate(torch.from_numpy(x)[None], size=(h // 2, w // 2), mode="area")
        np.testing.assert_allclose(level_numpy.area_resize(x, h // 2, w // 2), want[0].numpy(),
                                   atol=1e-6)  # fmt: skip
    n = np.array([0.03, 0.98, 0.2], np.float32)
    n /= np.linalg.norm(n)
    R, t = level_numpy.mirror_pose(n, 1.7)
    R_t, t_t = geometry.mirror_pose(torch.from_numpy(n)[None], torch.tensor([1.7]))
    np.testing.assert_allclose(R, R_t[0].numpy(), atol=1e-7)
    np.testing.assert_allclose(t, t_t[0].numpy(), atol=1e-6)


@pytest.mark.parametrize("variant", constants.PHOTOMETRIC_VARIANTS)
@pytest.mark.parametrize("gaussian", [False, True])
def test_photometric_error_equals_torch(variant, gaussian):
    rng = np.random.default_rng(1)
    x = rng.random((2, 3, 20, 30), dtype=np.float32)
    y = np.clip(0.6 * x + 0.2 * rng.random(x.shape, dtype=np.float32), 0, 1).astype(np.float32)
    y[1, :, :8] = 0.0  # a flat, dark patch
    got = level_numpy.photometric_error(x, y, variant, 0.75, 5, gaussian)
    want = losses.photometric_error(torch.from_numpy(x), torch.from_numpy(y), variant, 0.75, 5,
                                    gaussian)  # fmt: skip
    want = want[:, 0].numpy()
    np.testing.assert_allclose(got[0], want[0], atol=2e-5)
    np.testing.assert_allclose(got[1, 8:], want[1, 8:], atol=2e-5)
    # inside the flat patch PASSIM's variance is float32 noise (losses.passim), which the
    # square root amplifies: the two summation orders agree there to 2e-3
    np.testing.assert_allclose(got[1, :8], want[1, :8], atol=2e-3)
    with pytest.raises(ValueError, match="unknown photometric variant"):
        level_numpy.photometric_error(x, y, "l2")


@pytest.mark.parametrize("occlusion", [False, True])
def test_reflection_warp_equals_torch(scenes, occlusion):
    scene = scenes[0]
    x, water = _image(scene), scene.mask.astype(bool)
    n = np.asarray(scene.plane_normal, np.float32)
    R, t = level_numpy.mirror_pose(n, 1.0)
    depths = np.array([3.0, 9.0, 40.0], np.float32)
    warped, valid = level_numpy.reflection_warp(x, depths, scene.K, R, t, water, occlusion)
    h, w = water.shape
    seen = 0
    for i, d in enumerate(depths):
        want_w, want_v = warp.reflection_warp(
            torch.from_numpy(x)[None], torch.full((1, 1, h, w), float(d)),
            torch.from_numpy(np.asarray(scene.K, np.float32))[None], torch.from_numpy(R)[None],
            torch.from_numpy(t)[None], torch.from_numpy(water)[None, None], occlusion=occlusion,
        )  # fmt: skip
        want_v = want_v[0, 0].numpy() > 0.5
        assert (valid[i] == want_v).mean() > 0.999
        seen += int(want_v.sum())
        both = valid[i] & want_v
        np.testing.assert_allclose(warped[i][:, both], want_w[0].numpy()[:, both], atol=1e-4)
    assert seen > 0.1 * water.size  # the test saw valid samples


def _torch_level(x, water, K, n, config):
    R, t = geometry.mirror_pose(torch.from_numpy(n)[None], torch.ones(1))
    return reflection_level.photometric_level(
        torch.from_numpy(x)[None], torch.from_numpy(water)[None, None].float(),
        torch.from_numpy(np.asarray(K, np.float32))[None], R, t,
        **reflection_level.sweep_options(config),
    )  # fmt: skip


@pytest.mark.parametrize(
    "config", [{}, {"occlusion": False}, {"pe_cap": 0.15, "level_downscale": 1}]
)
def test_photometric_level_and_factor_equal_torch(scenes, config):
    rng = np.random.default_rng(2)
    for scene in scenes:
        x, water = _image(scene), scene.mask.astype(bool)
        for tilt in (0.0, 0.03):  # the true plane and one a little off
            n = np.asarray(scene.plane_normal, np.float32) + np.float32(tilt) * np.array(
                [1.0, 0.0, -1.0], np.float32
            )
            n /= np.linalg.norm(n)
            got = level_numpy.photometric_level(
                x, water, scene.K, n, **level_numpy.sweep_options(config)
            )
            want = _torch_level(x, water, scene.K, n, config)
            assert got.fallback == bool(want.fallback[0])
            assert got.level == pytest.approx(float(want.level[0]), rel=1e-6)
            assert (got.support == want.support[0, 0].numpy()).mean() > 0.999
            depth = rng.uniform(1.0, 30.0, water.shape).astype(np.float32)
            factor = level_numpy.level_factor(depth, water, got.level * 2.5, got.support)
            want_f = reflection_level.level_factors(
                torch.from_numpy(depth)[None, None], torch.from_numpy(water)[None, None].float(),
                want.level * 2.5, want.supports(),
            )  # fmt: skip
            assert factor == pytest.approx(float(want_f[0]), rel=1e-5)


def test_a_photo_with_no_match_falls_back_to_the_lowest_mean_cost():
    rng = np.random.default_rng(3)
    x = rng.random((3, 32, 64), dtype=np.float32)  # noise: its reflection matches nothing
    water = np.zeros((32, 64), bool)
    water[20:] = True
    n = np.array([0.0, 1.0, 0.0], np.float32)
    K = np.array([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]])
    config = {"pe_cap": 1e-4, "level_downscale": 1}  # no cost falls under the cap
    got = level_numpy.photometric_level(x, water, K, n, **level_numpy.sweep_options(config))
    want = _torch_level(x, water, K, n, config)
    assert got.fallback and bool(want.fallback[0]) and not got.support.any()
    assert got.level == pytest.approx(float(want.level[0]), rel=1e-6)
    # no support: the factor is taken over all dry pixels, as torch's level_factors does
    depth = rng.uniform(1.0, 5.0, (32, 64)).astype(np.float32)
    want_f = reflection_level.level_factors(
        torch.from_numpy(depth)[None, None], torch.from_numpy(water)[None, None].float(),
        want.level, want.supports(),
    )  # fmt: skip
    assert level_numpy.level_factor(depth, water, got.level, None) == pytest.approx(
        float(want_f[0]), rel=1e-5
    )
    with pytest.raises(ValueError, match="downscale"):
        level_numpy.photometric_level(x, water, K, n, np.array([1.0, 2.0]), downscale=0)
    with pytest.raises(ValueError, match="level grid"):
        level_numpy.level_grid(2.0, 1.0, 5)
