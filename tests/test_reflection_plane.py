"""The water-plane normal from the reflection: epipole geometry from first principles, and on
rendered scenes against the generator's exact plane."""

from __future__ import annotations

import numpy as np
import pytest

from reflectdepth.data.synth.camera import rotation_heading_from_camera
from reflectdepth.data.synth.generate import render_scene
from reflectdepth.evaluation import ConstantDepthPredictor
from reflectdepth.reflection_plane import (
    MAX_ABOVE_HORIZON,
    MAX_DISAGREEMENT_DEG,
    MAX_ROLL_DEG,
    _two_nearest,
    above_horizon_fraction,
    check_plane_normal,
    estimate_plane_normal,
    normal_from_correspondences,
    plane_roll_deg,
    reflection_correspondences,
    reflection_keypoints,
)

K = np.array([[180.0, 0.0, 127.5], [0.0, 180.0, 63.5], [0.0, 0.0, 1.0]])


def angle_deg(a, b):
    return float(np.degrees(np.arccos(min(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), 1))))


def tilted_normal(pitch_deg, roll_deg):
    """The water normal (camera → water) of a camera pitched and rolled over level water."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    n = np.array([0.0, np.cos(p), np.sin(p)])  # pitched down: the water comes up the image
    c, s = np.cos(r), np.sin(r)
    return np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]])


def mirror_pairs(n, d, num, seed=0):
    """Pixels of random scene points above the plane ``n·X = d`` and of their reflections."""
    rng = np.random.default_rng(seed)
    X = np.stack([rng.uniform(-8, 8, num), rng.uniform(-3, 0.9 * d, num), rng.uniform(6, 40, num)])
    X = X[:, n @ X < d - 0.1]  # strictly above the water
    mirrored = X + 2 * (d - n @ X)[None, :] * n[:, None]  # X' = X + 2(d − n·X) n
    project = lambda P: (K @ P)[:2] / (K @ P)[2]  # noqa: E731
    return project(X).T, project(mirrored).T


@pytest.mark.parametrize(("pitch", "roll"), [(0.0, 0.0), (7.0, 0.0), (-4.0, 3.0), (12.0, -6.0)])
def test_exact_correspondences_give_the_plane_whatever_the_depths(pitch, roll):
    n = tilted_normal(pitch, roll)
    p, q = mirror_pairs(n, 2.5, 60)
    estimate, inliers = normal_from_correspondences(p, q, K)
    assert inliers.all()
    assert angle_deg(estimate, n) < 1e-6 and estimate[1] > 0  # camera → water


def test_outliers_are_rejected():
    n = tilted_normal(6.0, 2.0)
    p, q = mirror_pairs(n, 1.5, 80, seed=1)
    rng = np.random.default_rng(2)
    bad = rng.random(len(p)) < 0.35
    q = q.copy()
    q[bad, 0] += rng.choice([-1, 1], bad.sum()) * rng.uniform(4, 25, bad.sum())
    estimate, inliers = normal_from_correspondences(p, q, K)
    assert angle_deg(estimate, n) < 1e-6
    np.testing.assert_array_equal(inliers, ~bad)
    again, _ = normal_from_correspondences(p, q, K)
    np.testing.assert_array_equal(again, estimate)  # deterministic (seeded RANSAC)


def test_few_correspondences_give_the_level_plane_or_none():
    level, _ = normal_from_correspondences(np.zeros((1, 2)), np.ones((1, 2)), K)
    np.testing.assert_array_equal(level, [0.0, 1.0, 0.0])
    flat = np.full((64, 128, 3), 120, np.uint8)  # no texture: no matches
    mask = np.zeros((64, 128), bool)
    mask[40:] = True
    found = estimate_plane_normal(flat, mask, K)
    assert found.normal is None and found.matches == 0
    p, q = reflection_correspondences(flat, np.zeros((64, 128), bool))
    assert p.shape == (0, 2) and q.shape == (0, 2)


def test_rendered_scenes_recover_the_pitch_and_roll():
    """Calm water, a tilted camera: the reflection's epipole gives the generator's exact plane
    far better than the level plane does (the pose net's answer, findings §9)."""
    errors, level = [], []
    for seed, family in [(1, "town"), (2, "pond"), (3, "river"), (3, "lake")]:
        s = render_scene(seed, 256, 128, family=family, pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
        found = estimate_plane_normal(s.rgb, s.mask, s.K)
        assert found.normal is not None and found.inliers >= 20
        assert found.p.shape == found.q.shape == (found.inliers, 2)  # kept for the fusion
        p, q = reflection_correspondences(s.rgb, s.mask)
        assert np.all(q[:, 1] > p[:, 1])  # the reflection lies below its source
        errors.append(angle_deg(found.normal, s.plane_normal))
        level.append(angle_deg(np.array([0.0, 1.0, 0.0]), s.plane_normal))
    assert max(errors) < 1.0 and min(level) > 6.0


def test_keypoints_of_the_dry_part_and_of_the_flipped_water_lie_where_they_belong():
    """The dry keypoints lie on dry pixels and the water ones, mapped back from the flipped
    photo, on water pixels; an all-dry or all-water mask gives none."""
    s = render_scene(1, 256, 128, family="town", pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
    keys = reflection_keypoints(s.rgb, s.mask)
    assert keys is not None and len(keys.dry) >= 20 and len(keys.water) >= 20
    assert keys.dry_descriptors.shape == (len(keys.dry), 128) and keys.width == 256
    for points, water in ((keys.dry, False), (keys.water, True)):
        u, v = np.round(points).astype(int).T
        assert np.mean(s.mask[v.clip(0, 127), u.clip(0, 255)] == water) > 0.95
    assert reflection_keypoints(s.rgb, np.zeros_like(s.mask)) is None
    assert reflection_keypoints(s.rgb, np.ones_like(s.mask)) is None


def test_two_nearest_matches_a_brute_force_search():
    rng = np.random.default_rng(0)
    queries, items = rng.random((300, 128), np.float32), rng.random((200, 128), np.float32)
    index, dist = _two_nearest(queries, items, chunk=64)
    full = np.linalg.norm(queries[:, None].astype(np.float64) - items[None], axis=2)
    np.testing.assert_array_equal(index, np.argsort(full, axis=1)[:, :2])
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :2], rtol=1e-4)


def test_constant_baseline_with_the_reflection_plane():
    s = render_scene(2, 256, 128, family="pond", pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
    pred = ConstantDepthPredictor(10.0, plane="reflection").predict(s.rgb, K=s.K, mask=s.mask)
    assert pred.plane_source == "reflection" and angle_deg(pred.normal, s.plane_normal) < 1.0
    level = ConstantDepthPredictor(10.0, plane="level").predict(s.rgb, K=s.K, mask=s.mask)
    water = s.mask & (s.depth > 0)
    err = lambda d: np.mean(np.abs(d[water] - s.depth[water]) / s.depth[water])  # noqa: E731
    height = s.camera_height  # the baseline's plane is one camera height down
    assert err(pred.depth * height) < 0.05 < err(level.depth * height)
    given = ConstantDepthPredictor(10.0, plane="level").predict(
        s.rgb, K=s.K, mask=s.mask, plane_normal=s.plane_normal
    )
    assert given.plane_source == "given" and err(given.depth * height) < 1e-4  # the exact plane


# ------------------------------------------------------------------ plausibility check


def camera_normal(pitch_deg, roll_deg):
    """The water normal of the generator's camera (``data/synth/camera.py``: pitch negative =
    looking down, roll positive = the horizon rises to the right): world down, camera frame."""
    return rotation_heading_from_camera(pitch_deg, roll_deg).T @ np.array([0.0, 1.0, 0.0])


def bottom_half():
    mask = np.zeros((128, 256), bool)  # K's image: 256 x 128, principal point row 63.5
    mask[64:] = True
    return mask


@pytest.mark.parametrize("roll", [-7.0, 0.0, 2.5, 9.0])
def test_the_roll_of_a_plane_is_the_cameras_roll(roll):
    assert plane_roll_deg(camera_normal(-12.0, roll)) == pytest.approx(roll, abs=1e-9)
    assert check_plane_normal(camera_normal(-12.0, roll), bottom_half(), K).passed


def test_a_normal_rolled_15_degrees_is_rejected_for_its_roll():
    # pitched 15 deg down, the horizon (row 63.5 - 180 tan 15 = 15 at the centre, +-34 rows
    # at the edges) stays above the bottom-half water: only the roll fails
    n = camera_normal(-15.0, 15.0)
    check = check_plane_normal(n, bottom_half(), K)
    assert not check.passed and len(check.reasons) == 1
    assert check.reasons[0].startswith("roll") and "15.0 deg" in check.reasons[0]
    assert check.roll_deg == pytest.approx(15.0) and check.above_horizon == 0.0
    assert not check_plane_normal(camera_normal(-15.0, -15.0), bottom_half(), K).passed


def test_a_horizon_through_the_water_is_rejected():
    # pitched the wrong way (looking up 8 deg): the horizon drops to row
    # 63.5 + 180 tan 8 = 88.8, so rows 64..88 of the water (39 %) never meet the plane
    n = camera_normal(8.0, 0.0)
    check = check_plane_normal(n, bottom_half(), K)
    assert len(check.reasons) == 1 and check.reasons[0].startswith("horizon")
    rows_above = np.floor(63.5 + 180.0 * np.tan(np.radians(8.0))) - 64 + 1
    assert check.above_horizon == pytest.approx(rows_above / 64)
    assert abs(check.roll_deg) < 1e-9


def test_a_level_plane_with_bottom_half_water_passes():
    check = check_plane_normal(np.array([0.0, 1.0, 0.0]), bottom_half(), K)
    assert check.passed and check.reasons == ()
    assert check.roll_deg == 0.0 and check.above_horizon == 0.0 and check.disagreement_deg is None
    ragged = bottom_half()
    ragged[63, :4] = True  # a few stray pixels above the horizon are tolerated
    assert 0 < above_horizon_fraction(np.array([0.0, 1.0, 0.0]), ragged, K) < MAX_ABOVE_HORIZON
    assert check_plane_normal(np.array([0.0, 1.0, 0.0]), ragged, K).passed


def test_above_horizon_fraction_is_the_rays_that_miss_the_plane():
    rng = np.random.default_rng(3)
    mask = rng.random((128, 256)) < 0.3
    n = camera_normal(4.0, -6.0)
    v, u = np.nonzero(mask)
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)])  # r = K^-1 [u, v, 1]
    assert above_horizon_fraction(n, mask, K) == pytest.approx(np.mean(n @ rays <= 0))
    assert above_horizon_fraction(n, np.zeros((128, 256), bool), K) == 0.0


def test_disagreement_with_the_reference_normal():
    level = np.array([0.0, 1.0, 0.0])
    near = camera_normal(-(MAX_DISAGREEMENT_DEG - 1.0), 0.0)
    far = camera_normal(-(MAX_DISAGREEMENT_DEG + 1.0), 0.0)
    ok = check_plane_normal(near, bottom_half(), K, reference=level)
    assert ok.passed and ok.disagreement_deg == pytest.approx(MAX_DISAGREEMENT_DEG - 1.0)
    bad = check_plane_normal(far, bottom_half(), K, reference=level)
    assert [r.split(":")[0] for r in bad.reasons] == ["disagreement"]
    assert bad.disagreement_deg == pytest.approx(MAX_DISAGREEMENT_DEG + 1.0)
    # a roll beyond the limit, checked alone and with the reference: both reasons
    both = check_plane_normal(camera_normal(-20.0, MAX_ROLL_DEG + 10.0), bottom_half(), K, level)
    assert [r.split(":")[0] for r in both.reasons] == ["roll", "disagreement"]


def test_the_generators_planes_pass_with_their_masks():
    """Physics: rendered water lies wholly below its true horizon, whatever the tilt."""
    for seed, (pitch, roll) in enumerate([(-12.0, 3.0), (2.0, -3.0), (-5.0, 0.0)]):
        s = render_scene(seed, 256, 128, pitch_deg=pitch, roll_deg=roll)
        check = check_plane_normal(s.plane_normal, s.mask, s.K)
        assert check.passed and check.above_horizon == 0.0
        assert check.roll_deg == pytest.approx(roll, abs=1e-6)


def test_the_horizon_check_discounts_mask_errors_the_reference_shares():
    """A blob of dry land taken for water far above every horizon (here 30 % of the mask)
    does not condemn a normal: with a reference, only the excess over the reference counts."""
    mask = bottom_half()
    mask[:30, :] = True  # rows 0..29: 30 of the 94 mask rows, far above the level horizon
    level = np.array([0.0, 1.0, 0.0])
    assert above_horizon_fraction(level, mask, K) > MAX_ABOVE_HORIZON
    assert not check_plane_normal(level, mask, K).passed  # no reference: absolute
    assert check_plane_normal(level, mask, K, reference=level).passed
    # a normal pitched the wrong way still fails against the same reference
    wrong = check_plane_normal(camera_normal(12.0, 0.0), mask, K, reference=level)
    assert any(r.startswith("horizon") for r in wrong.reasons)
