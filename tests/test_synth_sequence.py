"""Synthetic videos (reflectdepth.data.synth.sequence): one scene, a camera that only turns."""

import cv2
import numpy as np
import pytest

from reflectdepth.data.synth.camera import rotation_heading_from_camera
from reflectdepth.data.synth.sequence import boat_path, render_sequence, tripod_path

W, H = 96, 48


@pytest.fixture(scope="module")
def boat():
    pitch, roll = boat_path(3, fps=2.0, pitch0_deg=-5.0)  # big steps: 0.5 s apart
    return render_sequence(3, W, H, pitch, roll, fps=2.0, family="lake", ripple=0.0)


def test_paths():
    pitch, roll = boat_path(49, 12.0, pitch0_deg=-4.0)
    t = np.arange(49) / 12.0
    np.testing.assert_allclose(roll, 1.5 * np.sin(2 * np.pi * t / 4.0))
    np.testing.assert_allclose(pitch, -4.0 + 0.8 * np.sin(2 * np.pi * t / 5.0))
    assert roll[48] == pytest.approx(0.0, abs=1e-12)  # four seconds: one roll period
    p, r = tripod_path(5, -3.0, 0.2)
    assert (p == -3.0).all() and (r == 0.2).all()


def test_each_frame_normal_is_the_world_up_seen_from_that_camera(boat):
    assert boat.rgb.shape == (3, H, W, 3) and boat.depth.shape == (3, H, W)
    for i in range(3):
        R_hc = rotation_heading_from_camera(boat.pitch_deg[i], boat.roll_deg[i])
        down = np.array([0.0, 1.0, 0.0])  # heading frame: y down, the water at y = h
        np.testing.assert_allclose(boat.normal[i], R_hc.T @ down, atol=1e-12)
    assert np.degrees(np.arccos(boat.normal[0] @ boat.normal[1])) > 0.5  # the boat moved


def test_the_water_depth_is_the_plane_depth_of_each_frames_normal(boat):
    Kinv = np.linalg.inv(boat.K)
    v, u = np.mgrid[0:H, 0:W]
    rays = Kinv @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    for i in range(3):
        plane = boat.camera_height / (boat.normal[i] @ rays)
        water = boat.mask[i].ravel() & (boat.depth[i].ravel() > 0)
        assert water.sum() > 100
        np.testing.assert_allclose(boat.depth[i].ravel()[water], plane[water], rtol=1e-4)


def test_a_fixed_world_point_keeps_its_depth_across_frames(boat):
    """Frame 0's dry points, moved into frame 2's camera (rotation only: the camera centre
    stays), land where frame 2's depth is their z-depth there."""
    Kinv = np.linalg.inv(boat.K)
    R0 = rotation_heading_from_camera(boat.pitch_deg[0], boat.roll_deg[0])
    R2 = rotation_heading_from_camera(boat.pitch_deg[2], boat.roll_deg[2])
    v, u = np.mgrid[4 : H - 4, 4 : W - 4]
    z0 = boat.depth[0, 4 : H - 4, 4 : W - 4]
    keep = (z0 > 0) & ~boat.mask[0, 4 : H - 4, 4 : W - 4]
    X0 = (Kinv @ np.stack([u[keep], v[keep], np.ones(keep.sum())])) * z0[keep]
    X2 = R2.T @ (R0 @ X0)
    p2 = boat.K @ X2
    u2, v2 = (p2[:2] / p2[2]).astype(np.float32)
    sampled = cv2.remap(boat.depth[2], u2[None], v2[None], cv2.INTER_LINEAR)[0]
    # only where frame 2's depth is smooth around the sample (no occlusion edge)
    grad = np.hypot(*np.gradient(boat.depth[2]))
    smooth = cv2.remap(grad, u2[None], v2[None], cv2.INTER_NEAREST)[0] < 0.02 * sampled
    inside = (u2 > 1) & (u2 < W - 2) & (v2 > 1) & (v2 < H - 2) & smooth & (sampled > 0)
    assert inside.sum() > 200
    rel = np.abs(sampled[inside] - X2[2, inside]) / X2[2, inside]
    assert np.median(rel) < 2e-3 and np.mean(rel < 0.02) > 0.95


def test_a_tripod_differs_only_by_noise_and_the_same_call_repeats():
    pitch, roll = tripod_path(2, -5.0, 0.5)
    a = render_sequence(4, 64, 32, pitch, roll, family="pond", noise=2.0)
    b = render_sequence(4, 64, 32, pitch, roll, family="pond", noise=2.0)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.depth[0], a.depth[1]) and np.array_equal(a.mask[0], a.mask[1])
    diff = a.rgb[0].astype(float) - a.rgb[1].astype(float)
    assert 0 < np.abs(diff).mean() < 6
    with pytest.raises(ValueError, match="one entry per frame"):
        render_sequence(4, 64, 32, [0.0, 1.0], [0.0])
