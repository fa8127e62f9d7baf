"""The reflection's normal refined by geometric least squares (and a prior), from first
principles: exact mirror correspondences, Gaussian keypoint noise, the prior's two limits."""

from __future__ import annotations

import numpy as np
import pytest
from test_reflection_plane import K, angle_deg, mirror_pairs, tilted_normal

from reflectdepth.plane_refine import geometric_residuals, refine_normal
from reflectdepth.reflection_plane import _fit


def lines_of(p, q):
    ones = np.ones((len(p), 1))
    lines = np.cross(np.hstack([p, ones]), np.hstack([q, ones]))
    return lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)


def test_residuals_are_pixel_distances_from_the_epipolar_line():
    n = tilted_normal(-5.0, 2.0)
    p, q = mirror_pairs(n, 2.0, 30)
    np.testing.assert_allclose(geometric_residuals(n, p, q, K), 0.0, atol=1e-9)
    # q moved by 0.7 px across its line (perpendicular to p -> e) is 0.7 px off it
    e = K @ n
    along = e[:2] - p[0] * e[2]
    across = np.array([-along[1], along[0]]) / np.linalg.norm(along)
    moved = q.copy()
    moved[0] += 0.7 * across
    assert abs(geometric_residuals(n, p, moved, K)[0]) == pytest.approx(0.7, abs=1e-9)
    np.testing.assert_allclose(geometric_residuals(-3.0 * n, p, q, K), 0.0, atol=1e-9)


@pytest.mark.parametrize(("pitch", "roll"), [(0.0, 0.0), (-6.0, 2.0), (3.0, -3.0)])
def test_exact_correspondences_refine_to_the_plane_from_a_wrong_start(pitch, roll):
    n = tilted_normal(pitch, roll)
    p, q = mirror_pairs(n, 2.5, 40)
    start = tilted_normal(pitch + 1.5, roll - 1.0)
    refined = refine_normal(start, p, q, K)
    assert angle_deg(refined, n) < 1e-5 and refined[1] > 0
    assert angle_deg(refine_normal(start, p[:2], q[:2], K), start) < 1e-12  # 2 lines: kept


def test_with_keypoint_noise_the_geometric_fit_beats_the_algebraic_one():
    """Gaussian pixel noise on the reflections: the fit of the pixel distances is closer to
    the true plane than the algebraic fit of the lines (the gold standard, H&Z §4.2)."""
    rng = np.random.default_rng(0)
    algebraic, geometric = [], []
    for trial in range(60):
        n = tilted_normal(rng.uniform(-10, 2), rng.uniform(-3, 3))
        p, q = mirror_pairs(n, rng.uniform(1.5, 8), 25, seed=trial)
        q = q + rng.normal(0, 0.5, q.shape)
        start = _fit(lines_of(p, q), np.linalg.inv(K))
        algebraic.append(angle_deg(start, n))
        geometric.append(angle_deg(refine_normal(start, p, q, K), n))
    assert np.mean(geometric) < 0.9 * np.mean(algebraic)


def test_the_prior_is_ignored_when_vague_and_taken_when_sharp():
    n = tilted_normal(-1.0, 1.0)  # near level: the lines barely meet, the pitch is weak
    p, q = mirror_pairs(n, 2.0, 25, seed=3)
    q = q + np.random.default_rng(4).normal(0, 0.5, q.shape)
    geometric = refine_normal(n, p, q, K)
    prior = tilted_normal(2.0, -1.0)
    vague = refine_normal(n, p, q, K, prior=prior, prior_deg=1e4)
    sharp = refine_normal(n, p, q, K, prior=prior, prior_deg=1e-4)
    assert angle_deg(vague, geometric) < 1e-3
    assert angle_deg(sharp, prior) < 1e-3
    # a 3-degree prior moves the weak pitch more than the well-measured roll
    fused = refine_normal(n, p, q, K, prior=prior, prior_deg=3.0)

    def pitch_roll(m):
        return np.degrees([np.arctan2(m[2], m[1]), np.arctan2(m[0], m[1])])

    moved = np.abs(pitch_roll(fused) - pitch_roll(geometric))
    assert moved[0] > 3 * moved[1]


def test_choose_normal_fuses_a_passing_reflection_normal_with_the_pose_nets(monkeypatch):
    from reflectdepth import reflection_plane
    from reflectdepth.reflection_plane import PlaneEstimate, choose_normal

    n = tilted_normal(-4.0, 1.0)
    p, q = mirror_pairs(n, 2.0, 30, seed=5)
    q = q + np.random.default_rng(6).normal(0, 0.5, q.shape)
    geometric = refine_normal(n, p, q, K)
    network = tilted_normal(-1.0, 0.0)
    mask = np.zeros((128, 256), bool)
    mask[90:] = True  # water well below this camera's horizon
    estimate = PlaneEstimate(geometric, 30, 30, p, q)
    chosen, checks, rejected = choose_normal(estimate, mask, K, network)
    expected = refine_normal(geometric, p, q, K, prior=network,
                             prior_deg=reflection_plane.PRIOR_DEG, noise_px=0.5)  # fmt: skip
    assert checks == [] and rejected is None
    np.testing.assert_allclose(chosen, expected, atol=1e-12)
    assert 1e-4 < angle_deg(chosen, geometric) < angle_deg(network, geometric)
    # no kept inliers, or no prior: the reflection's normal as it is
    alone, _, _ = choose_normal(PlaneEstimate(geometric, 30, 30), mask, K, network)
    np.testing.assert_array_equal(alone, geometric)
    monkeypatch.setattr(reflection_plane, "PRIOR_DEG", None)
    np.testing.assert_array_equal(choose_normal(estimate, mask, K, network)[0], geometric)


def test_map_normal_takes_any_number_of_lines():
    from reflectdepth.plane_refine import map_normal

    n = tilted_normal(-4.0, 1.5)
    p, q = mirror_pairs(n, 2.0, 10, seed=7)
    prior = tilted_normal(-2.0, 0.0)
    one = map_normal(prior, p[:1], q[:1], K, prior, prior_deg=30.0, noise_px=0.5)
    assert abs(geometric_residuals(one, p[:1], q[:1], K)[0]) < 0.05  # a vague prior: on the line
    sharp = map_normal(prior, p[:1], q[:1], K, prior, prior_deg=1e-4, noise_px=0.5)
    assert angle_deg(sharp, prior) < 1e-3
    none = map_normal(prior, p[:0], q[:0], K, prior)
    assert angle_deg(none, prior) < 1e-9 and none[1] > 0
