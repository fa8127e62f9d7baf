"""The shoreline's depth (reflectdepth.shoreline) against first principles: a wall standing
in the water touches the plane along its foot, so the observations there are its depth."""

from __future__ import annotations

import numpy as np
import pytest

from reflectdepth.intrinsics import pixel_rays
from reflectdepth.shoreline import plane_bound, shoreline_depth

H, W = 96, 128
K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])


def _normal(pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """The plane's normal (camera → water) of a camera pitched down by ``pitch_deg``."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    n = np.array([0.0, np.cos(p), -np.sin(p)])  # pitched down (p < 0): n_z > 0, the horizon rises
    c, s = np.cos(r), np.sin(r)
    return np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]])


def _wall_scene(normal: np.ndarray, distance: float, wall_z: float) -> np.ndarray:
    """Water mask of a plane seen up to a wall at z-depth ``wall_z`` facing the camera: a
    pixel is water where its ray meets the plane before the wall."""
    rays = pixel_rays(K, H, W)
    denom = np.einsum("c,chw->hw", normal, rays)
    plane_z = np.where(denom > 1e-9, distance / np.maximum(denom, 1e-9), np.inf)
    return plane_z < wall_z


@pytest.mark.parametrize("pitch, roll", [(0.0, 0.0), (-8.0, 0.0), (3.0, 2.0)])
def test_wall_foot_gives_the_wall_depth(pitch: float, roll: float) -> None:
    normal, distance, wall_z = _normal(pitch, roll), 2.5, 20.0
    water = _wall_scene(normal, distance, wall_z)
    assert water.any() and (~water).any()
    shore = shoreline_depth(water, K, normal, distance, min_angle_deg=0.5)
    got = shore[shore > 0]
    assert got.size >= W * 0.9  # one observation per column
    # the first dry pixel's ray meets the plane just beyond the wall: within one row's change
    assert np.all(got >= wall_z * 0.999)
    assert np.all(got <= wall_z * 1.12)
    assert abs(np.median(got) / wall_z - 1) < 0.06


def test_observation_sits_gap_rows_above_the_edge() -> None:
    normal, distance = _normal(-5.0), 1.0
    water = _wall_scene(normal, distance, 12.0)
    one = shoreline_depth(water, K, normal, distance, gap=0, min_angle_deg=0.5)
    three = shoreline_depth(water, K, normal, distance, gap=3, min_angle_deg=0.5)
    rows0, cols0 = np.nonzero(one)
    rows3, cols3 = np.nonzero(three)
    np.testing.assert_array_equal(cols0, cols3)
    np.testing.assert_array_equal(rows0 - 3, rows3)
    np.testing.assert_array_equal(one[rows0, cols0], three[rows3, cols3])
    assert not water[rows0, cols0].any()
    assert water[rows0 + 1, cols0].all()


def test_thin_dry_strip_and_water_above_dry_give_nothing() -> None:
    normal = _normal(-5.0)
    water = np.zeros((H, W), bool)
    water[60:] = True
    water[58] = True  # a one-row dry strip at row 59 between water: no gap rows of land
    shore = shoreline_depth(water, K, normal, 1.0, gap=2, min_angle_deg=0.5)
    assert (shore[:57] > 0).any()  # the upper edge, at row 58, with land above it
    assert not (shore[57:] > 0).any()
    # an edge with water above and land below (a near wall at the bottom) is not a shore
    flipped = np.zeros((H, W), bool)
    flipped[:60] = True
    assert not shoreline_depth(flipped, K, normal, 1.0).any()


def test_rays_near_the_horizon_are_left_out() -> None:
    normal, distance = _normal(0.0), 1.0  # level camera: the horizon is the row cy
    water = np.zeros((H, W), bool)
    water[49:] = True  # the edge at row 48, 0.3 deg below the horizon
    assert not shoreline_depth(water, K, normal, distance).any()
    water = np.zeros((H, W), bool)
    water[55:] = True  # the edge 3.1-3.7 deg below the horizon: out by default (5 deg), in at 2
    assert not shoreline_depth(water, K, normal, distance).any()
    assert shoreline_depth(water, K, normal, distance, min_angle_deg=2.0).any()
    water = np.zeros((H, W), bool)
    water[60:] = True  # row 59: atan(11.5 / 100) = 6.6 deg
    shore = shoreline_depth(water, K, normal, distance)
    np.testing.assert_allclose(shore[58], distance * 100.0 / 11.5, rtol=1e-5)


@pytest.mark.parametrize("fill", [False, True])
def test_all_water_or_all_land_gives_nothing(fill: bool) -> None:
    water = np.full((H, W), fill)
    assert not shoreline_depth(water, K, _normal(-5.0), 1.0).any()


def test_plane_bound_limits_dry_depth_below_the_horizon_to_the_planes() -> None:
    normal, distance = _normal(0.0), 2.0  # level camera: the horizon is the row cy = 47.5
    water = np.zeros((H, W), bool)
    water[80:, :64] = True
    depth = np.full((H, W), 1000.0, np.float32)
    depth[:, 100:] = 0.0  # no depth: left as it is
    got, moved = plane_bound(depth, water, K, normal, distance)
    rays = pixel_rays(K, H, W)  # (3, H, W), unit z
    denom = np.einsum("c,chw->hw", normal, rays)
    plane_z = np.where(denom > 0, distance / np.maximum(denom, 1e-12), np.inf)
    below = np.degrees(np.arcsin(denom / np.linalg.norm(rays, axis=0)))  # the ray's depression
    take = (~water) & (depth > 0)
    np.testing.assert_allclose(got[take & (below >= 5.01)], plane_z[take & (below >= 5.01)],
                               rtol=1e-5)  # fmt: skip
    np.testing.assert_array_equal(got[below < 4.99], depth[below < 4.99])  # near or above
    assert np.all(got[water] == 1000.0) and np.all(got[:, 100:] == 0.0)
    assert moved == int((got != depth).sum()) > 0
    # a depth already before the plane is kept; slack scales the limit
    near = np.full((H, W), 1.0, np.float32)
    assert plane_bound(near, water, K, normal, distance)[1] == 0
    loose, _ = plane_bound(depth, water, K, normal, distance, slack=1.5)
    sel = take & (below >= 5.01)
    np.testing.assert_allclose(loose[sel], 1.5 * plane_z[sel], rtol=1e-5)


def test_rendered_dry_land_lies_before_the_water_plane() -> None:
    from reflectdepth.data.synth import render_scene

    for seed in (1, 4, 8):  # a town and two ponds, with their true plane and metric depth
        scene = render_scene(seed, 256, 128)
        plane = (scene.mask, scene.K, scene.plane_normal, scene.plane_distance)
        _, moved = plane_bound(scene.depth, *plane)
        # the pixels the bound reaches: the dry pixels with depth, far enough below the horizon
        reached = plane_bound(np.where(scene.depth > 0, np.float32(1e9), 0), *plane)[1]
        assert reached > 500
        # physics: no dry surface beyond the water along its ray (silhouette pixels aside)
        assert moved <= 0.002 * reached


# --------------------------------------------------------------------------------------------
# in the predictors


def _shore_level_ratio(prediction) -> float:
    """Median plane / network depth over the prediction's shoreline pixels (1 = level)."""
    shore = shoreline_depth(prediction.mask, prediction.K, prediction.normal, prediction.distance)
    sel = (shore > 0) & (prediction.network_depth > 0)
    return float(np.exp(np.median(np.log(shore[sel]) - np.log(prediction.network_depth[sel]))))


@pytest.mark.parametrize("runtime", ["torch", "onnx"])
def test_photo_with_the_networks_plane_takes_the_shoreline_level(
    tiny_model, tmp_path, monkeypatch, runtime
):
    from reflectdepth import lean
    from reflectdepth.data.synth import render_scene
    from reflectdepth.predictor import Predictor

    monkeypatch.setenv(lean.CACHE_ENV, str(tmp_path / "cache"))
    scene = render_scene(3, 128, 64)
    options = {"plane": "network", "level": "stereo", "fuse": "stereo", "tta": "none"}
    make = Predictor.from_weights if runtime == "torch" else lean.LeanPredictor.from_weights
    on = make(tiny_model, shoreline="on", **options)
    off = make(tiny_model, shoreline="off", **options)
    assert (on.describe()["shoreline"], off.describe()["shoreline"]) == ("on", "off")
    got = on.predict(scene.rgb, K=scene.K, mask=scene.mask)
    before = off.predict(scene.rgb, K=scene.K, mask=scene.mask)
    assert (got.level_source, before.level_source) == ("shoreline", "photometric")
    assert got.fused_pixels == before.fused_pixels == 0  # no stereo behind the network's plane
    # the level puts the dry depth on the plane where the two meet; the sweep did not
    assert abs(_shore_level_ratio(got) - 1) < 1e-4
    assert abs(_shore_level_ratio(before) - 1) > 1e-3
    # only the level differs: the same network depth up to one factor
    ratio = got.network_depth / before.network_depth
    np.testing.assert_allclose(ratio, np.median(ratio), rtol=1e-5)
    np.testing.assert_allclose(got.depth[scene.mask], before.depth[scene.mask], rtol=1e-6)


def test_shoreline_levels_and_joins_the_stereo_depth_of_a_given_plane(tiny_model):
    from reflectdepth.data.synth import render_scene
    from reflectdepth.predictor import Predictor

    scene = render_scene(5, 128, 64)  # its waterline is >= 5 deg below the horizon
    options = {"level": "stereo", "fuse": "stereo", "tta": "none"}
    kwargs = {"K": scene.K, "mask": scene.mask, "plane_normal": scene.plane_normal}
    on = Predictor.from_weights(tiny_model, shoreline="on", **options).predict(scene.rgb, **kwargs)
    off = Predictor.from_weights(tiny_model, shoreline="off", **options).predict(
        scene.rgb, **kwargs
    )
    assert (on.level_source, off.level_source) == ("shoreline", "stereo")
    # before any fusion, the level puts the land on the plane at the waterline
    level_only = Predictor.from_weights(
        tiny_model, shoreline="on", level="stereo", fuse="none", tta="none"
    ).predict(scene.rgb, **kwargs)
    assert level_only.level_source == "shoreline"
    assert abs(_shore_level_ratio(level_only) - 1) < 1e-4
    shore = shoreline_depth(scene.mask, on.K, on.normal, on.distance)
    assert on.fused_pixels > off.fused_pixels  # the shoreline's pixels were fused too
    assert on.fused_pixels <= off.fused_pixels + int((shore > 0).sum())


def test_bundles_default_to_the_shoreline(tiny_model, tmp_path):
    from helpers import bundle_with_predict

    from reflectdepth.errors import UserError
    from reflectdepth.predictor import Predictor

    assert Predictor.from_weights(tiny_model).shoreline == "on"
    bundle = bundle_with_predict(tiny_model, tmp_path / "off.safetensors", {"shoreline": "off"})
    assert Predictor.from_weights(bundle).shoreline == "off"
    assert Predictor.from_weights(bundle, shoreline="on").shoreline == "on"
    with pytest.raises(UserError, match="shoreline must be one of off, on"):
        Predictor.from_weights(tiny_model, shoreline="yes")
