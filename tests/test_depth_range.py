"""The dry region's depth range (reflectdepth.depth_range) and how adapt uses it."""

import numpy as np
import pytest
import torch

from reflectdepth.depth_range import (
    MIN_SLOPE_PHOTOS,
    SLOPE_LIMITS,
    folder_slope,
    photo_slopes,
    stereo_log_slope,
    with_log_slope,
)
from reflectdepth.training.adapt_data import PreparedPhotos


def _scene(seed=0, shape=(64, 96)):
    rng = np.random.default_rng(seed)
    depth = np.exp(rng.uniform(np.log(2.0), np.log(80.0), shape)).astype(np.float32)
    dry = np.ones(shape, bool)
    dry[-16:] = False  # "water" rows
    return depth, dry


@pytest.mark.parametrize("slope", [0.6, 1.0, 1.3])
def test_stereo_log_slope_recovers_a_power_law_at_any_scale(slope):
    depth, dry = _scene()
    stereo = 3.7 * depth.astype(np.float64) ** slope  # another unit and another range
    stereo[::3] = 0.0  # unmatched pixels
    found, pixels = stereo_log_slope(depth, stereo, dry)
    assert pixels == int(((stereo > 0) & dry).sum())
    assert found == pytest.approx(slope, rel=1e-6)


def test_stereo_log_slope_ignores_water_and_needs_enough_varied_pixels():
    depth, dry = _scene()
    stereo = depth.astype(np.float64) ** 0.7
    stereo[~dry] = 1e6  # wrong "matches" on the water are not used
    assert stereo_log_slope(depth, stereo, dry)[0] == pytest.approx(0.7, rel=1e-6)
    few = np.zeros_like(stereo)
    few[0, :10] = 5.0
    assert stereo_log_slope(depth, few, dry) == (None, 10)
    flat = np.full_like(depth, 7.0)
    assert stereo_log_slope(flat, stereo, dry)[0] is None


def test_with_log_slope_scales_the_log_depth_about_its_median():
    depth, dry = _scene(1)
    depth[0, 0] = 0.0  # undefined stays undefined
    out = with_log_slope(depth, 0.5, where=dry)
    assert out[0, 0] == 0.0
    sel = dry & (depth > 0)
    log_m = np.median(np.log(depth[sel].astype(np.float64)))
    np.testing.assert_allclose(
        np.log(out[depth > 0]), log_m + 0.5 * (np.log(depth[depth > 0]) - log_m), atol=1e-5
    )
    assert np.median(out[sel]) == pytest.approx(np.median(depth[sel]), rel=1e-5)
    # its own slope against the original is the one applied
    assert stereo_log_slope(depth, out, dry)[0] == pytest.approx(0.5, rel=1e-4)
    np.testing.assert_array_equal(with_log_slope(depth, 1.0), depth)


def test_folder_slope_is_a_clipped_median_of_enough_photos():
    assert folder_slope([0.6] * (MIN_SLOPE_PHOTOS - 1) + [None, None]) is None
    assert folder_slope([0.5, 0.7, 0.6, None, 2.0, -0.3, 0.65, 0.55]) == pytest.approx(0.6)
    assert folder_slope([0.1] * MIN_SLOPE_PHOTOS) == SLOPE_LIMITS[0]
    assert folder_slope([9.0] * MIN_SLOPE_PHOTOS) == SLOPE_LIMITS[1]


def test_photo_slopes_move_from_the_folders_towards_each_photos_own():
    got = photo_slopes([0.4, None, 1.0, float("nan"), 9.0], folder=0.6, fraction=0.25)
    assert got == pytest.approx([0.55, 0.6, 0.7, 0.6, SLOPE_LIMITS[1]])
    assert photo_slopes([0.4, 1.2], 0.7, 0.0) == [0.7, 0.7]
    assert photo_slopes([0.4, 1.2], 0.7, 1.0) == pytest.approx([0.4, 1.2])


def test_prepared_photos_scale_only_their_prior():
    depth, dry = _scene(2, (32, 48))
    tensors = {
        "prior": torch.from_numpy(np.stack([depth, depth * 2])[:, None]),
        "mask": torch.from_numpy(np.stack([~dry, ~dry])[:, None].astype(np.uint8)),
        "stereo": torch.ones(2, 1, 32, 48),
    }
    prepared = PreparedPhotos(tensors, ["a", "b"], [], [{}, {}])
    assert prepared.with_prior_slope(1.0) is prepared
    scaled = prepared.with_prior_slope(0.6)
    assert scaled.tensors["stereo"] is tensors["stereo"]
    assert torch.equal(prepared.tensors["prior"], tensors["prior"])  # the original is kept
    for i in range(2):
        found, _ = stereo_log_slope(
            tensors["prior"][i, 0].numpy(), scaled.tensors["prior"][i, 0].numpy(), dry
        )
        assert found == pytest.approx(0.6, rel=1e-4)
    each = prepared.with_prior_slope([0.5, 1.0])  # one slope per photo
    np.testing.assert_array_equal(each.tensors["prior"][1], tensors["prior"][1])
    found, _ = stereo_log_slope(
        tensors["prior"][0, 0].numpy(), each.tensors["prior"][0, 0].numpy(), dry
    )
    assert found == pytest.approx(0.5, rel=1e-4)
    assert prepared.with_prior_slope([1.0, 1.0]) is prepared
    with pytest.raises(ValueError, match="3 slopes for 2 photos"):
        prepared.with_prior_slope([0.5, 0.5, 0.5])


def test_the_predictor_scales_the_network_depth_by_its_depth_slope(tiny_model):
    from reflectdepth.data.synth import render_scene
    from reflectdepth.errors import UserError
    from reflectdepth.predictor import Predictor

    scene = render_scene(4, 64, 32)  # the network's own size: no resizing between the steps
    options = {"plane": "network", "level": "network", "fuse": "none"}
    plain = Predictor.from_weights(tiny_model, **options)
    sloped = Predictor.from_weights(tiny_model, depth_slope=0.5, **options)
    assert plain.depth_slope == 1.0 and sloped.describe()["depth_slope"] == 0.5
    want = plain.predict(scene.rgb, K=scene.K, mask=scene.mask)
    got = sloped.predict(scene.rgb, K=scene.K, mask=scene.mask)
    expected = with_log_slope(want.network_depth, 0.5, where=~want.mask)
    np.testing.assert_allclose(got.network_depth, expected, rtol=1e-5)
    dry = ~want.mask
    spread = np.std(np.log(want.network_depth[dry]))
    assert spread > 1e-3  # a depth that varies, so that the slope shows
    assert np.std(np.log(got.network_depth[dry])) == pytest.approx(0.5 * spread, rel=1e-3)
    # the water keeps the plane's depth (but where its rays miss the plane, above the horizon)
    assert np.mean(got.depth[want.mask] == want.depth[want.mask]) > 0.99
    for bad in (0.0, -1.0, float("nan"), "x"):
        with pytest.raises(UserError, match="depth slope"):
            Predictor.from_weights(tiny_model, depth_slope=bad)
