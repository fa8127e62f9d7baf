"""Tests for reflectdepth.geometry: known values, first-principles properties and a ray-traced
water scene (numpy float64) that the reflection warp must reproduce."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from reflectdepth import geometry as G


def _random_planes(batch: int, dtype=torch.float32):
    """Unit normals pointing roughly down (tilted up to ~30 degrees), distances in [0.5, 5]."""
    n = torch.randn(batch, 3, dtype=torch.float64).clamp(-2, 2) * 0.3
    n[:, 1] = 1.0
    n[:, 2] = n[:, 2].abs()  # cameras look level or down
    n = F.normalize(n, dim=1)
    d = torch.rand(batch, dtype=torch.float64) * 4.5 + 0.5
    return n.to(dtype), d.to(dtype)


def _mirror_map(R, t, X):
    """M(X) = F(R X + t): the mirror image of X (B, 3, N) in the real camera's frame."""
    flip = torch.tensor([1.0, -1.0, 1.0], dtype=X.dtype)[None, :, None]
    return flip * (R @ X + t[:, :, None])


# ----------------------------------------------------------------------------- poses


def test_mirror_pose_is_rotation_and_inverts_to_plane():
    n, d = _random_planes(16)
    R, t = G.mirror_pose(n, d)
    assert R.shape == (16, 3, 3) and t.shape == (16, 3)
    eye = torch.eye(3).expand(16, 3, 3)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(16), atol=1e-6, rtol=0)
    centre = -(R.transpose(1, 2) @ t[:, :, None])[:, :, 0]
    torch.testing.assert_close(centre, 2 * d[:, None] * n, atol=1e-5, rtol=1e-5)
    n2, d2 = G.plane_from_pose(R, t)
    torch.testing.assert_close(n2, n, atol=1e-6, rtol=0)
    torch.testing.assert_close(d2, d, atol=1e-6, rtol=1e-6)


def test_mirror_pose_level_camera():
    d = torch.tensor([1.0, 2.5])
    n = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    R, t = G.mirror_pose(n, d)
    torch.testing.assert_close(R, torch.eye(3).expand(2, 3, 3), atol=0, rtol=0)
    torch.testing.assert_close(t, torch.tensor([[0.0, -2.0, 0.0], [0.0, -5.0, 0.0]]))


def test_mirror_map_twice_is_identity_and_fixes_the_plane():
    n, d = _random_planes(8, torch.float64)
    R, t = G.mirror_pose(n, d)
    X = torch.randn(8, 3, 50, dtype=torch.float64) * 10
    torch.testing.assert_close(_mirror_map(R, t, _mirror_map(R, t, X)), X, atol=1e-10, rtol=0)
    # the mirror map is M(X) = X - 2(n·X - d) n
    expected = X - 2 * ((n[:, :, None] * X).sum(1, keepdim=True) - d[:, None, None]) * n[..., None]
    torch.testing.assert_close(_mirror_map(R, t, X), expected, atol=1e-10, rtol=0)
    # points on the plane are fixed
    on_plane = X - ((n[:, :, None] * X).sum(1, keepdim=True) - d[:, None, None]) * n[..., None]
    torch.testing.assert_close(_mirror_map(R, t, on_plane), on_plane, atol=1e-10, rtol=0)


def test_pose_from_axis_angle():
    zero = torch.zeros(2, 3)
    R, t = G.pose_from_axis_angle(zero, torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))
    torch.testing.assert_close(R, torch.eye(3).expand(2, 3, 3), atol=1e-7, rtol=0)
    torch.testing.assert_close(t, torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))

    theta = 0.7
    R, _ = G.pose_from_axis_angle(torch.tensor([[0.0, 0.0, theta]]), torch.zeros(1, 3))
    c, s = math.cos(theta), math.sin(theta)
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(R[0], rz, atol=1e-6, rtol=0)

    # a general axis against Rodrigues' formula written out by hand (float64 numpy)
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    angle = 1.1
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rod = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    R, _ = G.pose_from_axis_angle(
        torch.from_numpy(axis[None] * angle), torch.zeros(1, 3, dtype=torch.float64)
    )
    np.testing.assert_allclose(R[0].numpy(), rod, atol=1e-12)


# ----------------------------------------------------------------------------- plane depth


def test_plane_depth_matches_ray_plane_intersection():
    b, h, w = 3, 24, 40
    n, d = _random_planes(b)
    n[0] = torch.tensor([0.0, 1.0, 0.0])  # level camera: horizon exactly at the centre row
    K = G.default_intrinsics(w, h, b)
    K[1, 0, 0], K[1, 1, 1], K[1, 0, 2], K[1, 1, 2] = 30.0, 33.0, 17.2, 9.6
    depth = G.plane_depth(n, d, K, h, w)
    assert depth.shape == (b, 1, h, w) and depth.dtype == torch.float32

    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    for i in range(b):
        k = K[i].double().numpy()
        r = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
        nr = r @ n[i].double().numpy()
        dist = float(d[i])
        z = depth[i, 0].double().numpy()
        hit = nr > 1e-5
        assert hit.sum() > 0.2 * h * w
        # float precision: the inverse depth n·r / d is accurate to ~1e-7 |r| / d
        np.testing.assert_allclose(dist / z[hit], nr[hit], atol=1e-6 * np.abs(r).max(), rtol=0)
        np.testing.assert_allclose(z[hit], dist / nr[hit], rtol=2e-6 / nr[hit].min())
        assert (z[nr <= 0] == 0).all()
    assert (depth[0, 0, : (h // 2)] == 0).all()  # level: rows above and at the horizon
    assert (depth[0, 0, h // 2 :] > 0).all()


def test_backprojected_plane_depth_lies_on_plane():
    b, h, w = 4, 16, 20
    n, d = _random_planes(b)
    K = G.default_intrinsics(w, h, b)
    depth = G.plane_depth(n, d, K, h, w)
    X = G.backproject(depth, K)
    hit = depth[:, 0] > 0
    nx = (n[:, :, None, None] * X).sum(1)
    err = (nx - d[:, None, None]).abs()
    tol = 1e-6 * X.norm(dim=1) + 1e-6 * d[:, None, None]
    assert hit.sum() > 0.3 * b * h * w
    assert (err[hit] <= tol[hit]).all()
    assert (X[:, :, ~hit[0]][0] == 0).all()  # no hit -> depth 0 -> camera centre


def test_metric_scale():
    n, _ = _random_planes(2)
    K = G.default_intrinsics(12, 8, 2)
    unit = G.plane_depth(n, torch.ones(2), K, 8, 12)
    heights = torch.tensor([1.7, 4.0])
    scale = G.metric_scale(torch.ones(2), heights)
    torch.testing.assert_close(scale, heights)
    metric = G.plane_depth(n, heights, K, 8, 12)
    torch.testing.assert_close(unit * scale[:, None, None, None], metric)
    torch.testing.assert_close(G.metric_scale(torch.tensor([2.0]), 3.0), torch.tensor([1.5]))


# ----------------------------------------------------------------------------- intrinsics


def test_default_intrinsics():
    K = G.default_intrinsics(100, 50, 2)
    assert K.shape == (2, 3, 3) and K.dtype == torch.float32
    torch.testing.assert_close(
        K[1], torch.tensor([[58.0, 0.0, 49.5], [0.0, 58.0, 24.5], [0.0, 0.0, 1.0]])
    )


@pytest.mark.parametrize("size", [(20, 12), (6, 10), (33, 17)])
def test_scale_intrinsics_follows_interpolate(size):
    """A 3-D point lands at the same scene location in the resized image: the image is a linear
    ramp of the original pixel coordinates (bilinear resize and sampling are exact on it)."""
    h, w = 16, 24
    new_w, new_h = size
    K = torch.tensor([[[30.0, 0.0, 11.0], [0.0, 28.0, 7.5], [0.0, 0.0, 1.0]]])
    u, v = torch.meshgrid(
        torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32), indexing="xy"
    )
    ramp = torch.stack([u, v], 0)[None]  # channels hold the original (u, v)
    resized = F.interpolate(ramp, size=(new_h, new_w), mode="bilinear", align_corners=False)
    K2 = G.scale_intrinsics(K, new_w / w, new_h / h)
    torch.testing.assert_close(K2[0, 0, 0], torch.tensor(30.0 * new_w / w))
    torch.testing.assert_close(K2[0, 0, 2], torch.tensor((11.0 + 0.5) * new_w / w - 0.5))
    torch.testing.assert_close(K2[0, 1, 2], torch.tensor((7.5 + 0.5) * new_h / h - 0.5))

    # points whose projections stay 2 px away from the border (the resize clamps there)
    uv = torch.tensor([[4.3, 3.1], [12.0, 8.0], [19.6, 12.7], [7.7, 10.2]])
    z = torch.tensor([2.0, 5.0, 1.5, 9.0])
    X = torch.stack([(uv[:, 0] - 11.0) / 30.0 * z, (uv[:, 1] - 7.5) / 28.0 * z, z], 0)
    uv_new, _ = G.project(X.reshape(1, 3, 1, 4), K2)
    sampled = G.grid_sample_pixels(resized, uv_new)[0, :, 0].T
    torch.testing.assert_close(sampled, uv, atol=1e-4, rtol=0)
    # the principal point of the default intrinsics stays centred; fx = 0.58 W scales with W
    scaled = G.scale_intrinsics(G.default_intrinsics(w, h), new_w / w, new_h / h)
    default = G.default_intrinsics(new_w, new_h)
    torch.testing.assert_close(scaled[:, [0, 0, 1], [0, 2, 2]], default[:, [0, 0, 1], [0, 2, 2]])


def test_crop_intrinsics():
    K = G.default_intrinsics(30, 20, 2)
    K2 = G.crop_intrinsics(K, 7, 3)
    torch.testing.assert_close(K2[:, 0, 2], K[:, 0, 2] - 7)
    torch.testing.assert_close(K2[:, 1, 2], K[:, 1, 2] - 3)
    torch.testing.assert_close(K2[:, :2, :2], K[:, :2, :2])
    image = torch.rand(2, 1, 20, 30)
    X = torch.tensor([[0.4, -0.2, 3.0], [-0.1, 0.3, 2.0]]).T.reshape(1, 3, 1, 2).expand(2, 3, 1, 2)
    uv, _ = G.project(X.contiguous(), K)
    uv2, _ = G.project(X.contiguous(), K2)
    torch.testing.assert_close(
        G.grid_sample_pixels(image, uv), G.grid_sample_pixels(image[..., 3:, 7:], uv2)
    )


# ----------------------------------------------------------------------------- pixels


@pytest.mark.parametrize("shape", [(2, 5, 7), (1, 1, 6), (1, 6, 1), (1, 1, 1)])
def test_backproject_project_round_trip(shape):
    b, h, w = shape
    K = G.default_intrinsics(w, h, b)
    K[:, 0, 0] += torch.arange(b) * 3.0
    K[:, 0, 1] = 0.7  # skew: backproject inverts it in closed form
    depth = torch.rand(b, 1, h, w) * 10 + 0.5
    X = G.backproject(depth, K)
    assert X.shape == (b, 3, h, w)
    torch.testing.assert_close(X[:, 2:], depth)
    uv, z = G.project(X, K)
    torch.testing.assert_close(z, depth)
    torch.testing.assert_close(uv, G.pixel_grid(h, w)[:2].expand(b, 2, h, w), atol=1e-4, rtol=0)


def test_pixel_grid_is_cached_and_safe_across_modes():
    assert G._pixel_grid_cached(5, 4, torch.device("cpu"), torch.float32) is G._pixel_grid_cached(
        5, 4, torch.device("cpu"), torch.float32
    )
    grid = G.pixel_grid(3, 2)
    torch.testing.assert_close(grid[:, 2, 1], torch.tensor([1.0, 2.0, 1.0]))
    grid.zero_()  # a copy: the cache is untouched
    assert G.pixel_grid(3, 2)[0, 0, 1] == 1.0
    # a grid first built in inference mode must still work under autograd later
    with torch.inference_mode():
        G.backproject(torch.ones(1, 1, 7, 3), G.default_intrinsics(3, 7))
    depth = torch.ones(1, 1, 7, 3, requires_grad=True)
    G.backproject(depth, G.default_intrinsics(3, 7)).sum().backward()
    assert torch.isfinite(depth.grad).all()


def test_grid_sample_pixels_convention():
    image = torch.rand(2, 3, 9, 13)
    uv = torch.rand(2, 2, 4, 5) * torch.tensor([14.0, 10.0])[None, :, None, None] - 0.5
    ref = F.grid_sample(
        image,
        torch.stack([2 * uv[:, 0] / 12 - 1, 2 * uv[:, 1] / 8 - 1], -1),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    torch.testing.assert_close(G.grid_sample_pixels(image, uv), ref, atol=1e-5, rtol=0)
    # integer coordinates hit pixel centres exactly
    at = torch.tensor([[[[4.0]], [[2.0]]]]).expand(2, 2, 1, 1)
    torch.testing.assert_close(G.grid_sample_pixels(image, at)[:, :, 0, 0], image[:, :, 2, 4])
    # a width-1 image: u = 0 is the pixel, u = 1 is outside (zeros), u = 0.25 is 3/4 of it
    column = torch.arange(1.0, 5.0).reshape(1, 1, 4, 1)
    uv1 = torch.tensor([[0.0, 1.0, 0.25], [2.0, 2.0, 2.0]]).reshape(1, 2, 1, 3)
    torch.testing.assert_close(
        G.grid_sample_pixels(column, uv1), torch.tensor([[[[3.0, 0.0, 2.25]]]])
    )
    # infinite coordinates (e.g. from dividing by z = 0) give zeros, not NaN
    far = torch.tensor([[math.inf, -math.inf], [1e30, math.inf]]).reshape(1, 2, 1, 2)
    assert torch.equal(G.grid_sample_pixels(column, far), torch.zeros(1, 1, 1, 2))
    with pytest.raises(ValueError, match="padding_mode"):
        G.grid_sample_pixels(image, uv, padding_mode="reflection")


def test_flip_vertical_centred_is_row_flip():
    for h, w in [(8, 5), (1, 4), (7, 1)]:
        image = torch.rand(2, 3, h, w)
        K = G.default_intrinsics(w, h, 2)
        assert torch.equal(G.flip_vertical(image, K), torch.flip(image, dims=[2]))


def test_flip_vertical_off_centre_is_sampled():
    h, w = 10, 6
    v = torch.arange(h, dtype=torch.float32).reshape(1, 1, h, 1).expand(2, 2, h, w)
    ramp = 2.0 * v + 1.0  # linear in v: bilinear sampling is exact
    K = G.default_intrinsics(w, h, 2)
    K[0, 1, 2] = 5.25
    K[1, 1, 2] = 3.0
    flipped = G.flip_vertical(ramp, K)
    rows = torch.arange(h, dtype=torch.float32)
    for i, cy in enumerate([5.25, 3.0]):
        src = 2 * cy - rows
        inside = (src >= 0) & (src <= h - 1)
        expected = torch.where(inside, 2.0 * src + 1.0, torch.zeros(()))
        torch.testing.assert_close(flipped[i, 0, :, 2][inside], expected[inside])
        assert (flipped[i, :, src > h - 1 + 1, :] == 0).all()  # fully outside -> zeros
    torch.testing.assert_close(flipped[1, 0, :, 0][:7], torch.tensor([13.0, 11, 9, 7, 5, 3, 1]))


# ----------------------------------------------------------------------------- warp


def test_level_camera_vertical_disparity():
    b, h, w = 2, 20, 16
    d = torch.tensor([1.0, 1.8])
    R, t = G.mirror_pose(torch.tensor([[0.0, 1.0, 0.0]] * 2), d)
    K = G.default_intrinsics(w, h, b)
    depth = torch.rand(b, 1, h, w) * 20 + 4.0
    uv, z = G.project(
        (R @ G.backproject(depth, K).reshape(b, 3, -1) + t[..., None]).reshape(b, 3, h, w), K
    )
    grid = G.pixel_grid(h, w)
    fy = K[:, 1, 1].reshape(b, 1, 1)
    torch.testing.assert_close(uv[:, 0], grid[0].expand(b, h, w), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        grid[1] - uv[:, 1], 2 * fy * d.reshape(b, 1, 1) / depth[:, 0], atol=1e-4, rtol=1e-5
    )
    torch.testing.assert_close(z, depth)

    # the warp samples the ORIGINAL image at row 2cy - v' (a ramp in v makes that exact)
    image = grid[1].expand(b, 1, h, w).contiguous()
    warped, valid = G.reflection_warp(image, depth, K, R, t, torch.ones(b, 1, h, w))
    expected = 2 * K[:, 1, 2].reshape(b, 1, 1) - uv[:, 1]
    ok = valid[:, 0] > 0
    assert ok.sum() > 0.3 * b * h * w and (~ok).sum() > 0
    torch.testing.assert_close(warped[:, 0][ok], expected[ok], atol=1e-4, rtol=0)
    assert (expected[~ok] > h - 1).all()  # invalid here only because the sample left the image


def _scene(rng, width=96, height=64):
    """Ray-trace a textured wall standing on water (numpy float64, camera frame).

    Returns the real image (reflection = 0.6 × the wall's texture), z-depth, water mask, the
    wall and reflected-wall indicators, the plane (n, d) and K.
    """
    cam_h = rng.uniform(2.0, 6.0)
    pitch, roll = np.deg2rad(rng.uniform(-10.0, 2.0)), np.deg2rad(rng.uniform(-3.0, 3.0))
    rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    n = rz @ np.array([0.0, np.cos(pitch), -np.sin(pitch)])
    d = cam_h
    m = np.array([0.0, 0.0, 1.0]) - n[2] * n  # the wall faces the camera, perpendicular to water
    m /= np.linalg.norm(m)
    a = np.cross(n, m)  # horizontal direction along the wall
    dist, wall_h = cam_h * rng.uniform(3.0, 4.0), cam_h * rng.uniform(0.9, 1.3)
    f = 0.58 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    lam_s, lam_y = 20 * dist / f, 12 * dist / f  # texture wavelengths: ~20 px and ~12 px
    phase = rng.uniform(0, 2 * np.pi, (2, 3))

    def texture(P):
        s, y = P @ a, d - P @ n
        return np.stack(
            [
                0.5
                + 0.2 * np.sin(2 * np.pi * s / lam_s + phase[0, c])
                + 0.2 * np.sin(2 * np.pi * y / lam_y + phase[1, c])
                for c in range(3)
            ]
        )

    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3), unit z
    mr, nr = r @ m, r @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        P = np.where(mr[..., None] > 0, dist / mr[..., None], np.nan) * r
        y = d - P @ n
        wall = (mr > 0) & (y >= 0) & (y <= wall_h)
        water = (nr > 0) & ~wall
        Q = (d / np.where(water, nr, 1.0))[..., None] * r
        r_refl = r - 2 * nr[..., None] * n
        s = (dist - Q @ m) / (r_refl @ m)
        P_refl = Q + s[..., None] * r_refl
        y_refl = d - P_refl @ n
    refl_wall = water & (s > 0) & (y_refl >= 0) & (y_refl <= wall_h)
    sky = np.array([0.7, 0.8, 0.95])[:, None, None]
    image = np.where(wall, np.nan_to_num(texture(P)), sky)
    image = np.where(water, 0.6 * sky, image)
    image = np.where(refl_wall, 0.6 * np.nan_to_num(texture(P_refl)), image)
    depth = np.where(wall, P[..., 2], np.where(water, Q[..., 2], 0.0))
    return dict(image=image, depth=depth, mask=water, wall=wall, refl_wall=refl_wall, n=n, d=d, K=K)


def _batch(scenes, key):
    x = np.stack([s[key] for s in scenes]).astype(np.float32)
    return torch.from_numpy(x if x.ndim == 4 else x[:, None])


def _warp_error(image, depth, K, n, d, mask, refl_wall, wall):
    """Mean |warped / 0.6 - real| per image on valid wall pixels whose four bilinear
    neighbours all show the reflected wall; also the valid fraction of wall pixels."""
    R, t = G.mirror_pose(n, d)
    warped, valid = G.reflection_warp(image, depth, K, R, t, mask)
    through, _ = G.reflection_warp(refl_wall, depth, K, R, t, mask)
    ok = (valid > 0) & (wall > 0) & (through >= 1 - 1e-5)
    err = ((warped / 0.6 - image).abs().mean(1, keepdim=True) * ok).sum((1, 2, 3))
    count = ok.sum((1, 2, 3))
    frac = ((valid > 0) & (wall > 0)).sum((1, 2, 3)) / (wall > 0).sum((1, 2, 3))
    return err / count.clamp(min=1), count, frac


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reflection_warp_reproduces_ray_traced_wall(seed):
    rng = np.random.default_rng(seed)
    scenes = [_scene(rng), _scene(rng)]  # a batch of two different cameras
    image, depth = _batch(scenes, "image"), _batch(scenes, "depth")
    mask, wall, refl = _batch(scenes, "mask"), _batch(scenes, "wall"), _batch(scenes, "refl_wall")
    K = torch.from_numpy(np.stack([s["K"] for s in scenes]).astype(np.float32))
    n = torch.from_numpy(np.stack([s["n"] for s in scenes]).astype(np.float32))
    d = torch.tensor([s["d"] for s in scenes], dtype=torch.float32)
    assert (wall.sum((1, 2, 3)) > 800).all()

    err, count, frac = _warp_error(image, depth, K, n, d, mask, refl, wall)
    assert (frac > 0.3).all(), frac
    assert (count > 200).all(), count
    assert (err < 0.02).all(), err

    err_wrong, count_wrong, _ = _warp_error(image, depth, K, n, 1.3 * d, mask, refl, wall)
    assert (count_wrong > 20).all(), count_wrong
    assert (err_wrong > 5 * err).all() and (err_wrong > 0.03).all(), (err, err_wrong)

    # the plane recovered from the true mirror pose gives the water its true depth
    water = (mask > 0) & (depth < 100)  # beyond, float32 n·r loses relative precision
    n2, d2 = G.plane_from_pose(*G.mirror_pose(n, d))
    completed = G.plane_depth(n2, d2, K, 64, 96)
    torch.testing.assert_close(completed[water], depth[water], rtol=1e-4, atol=0)


def test_reflection_warp_validity_rules():
    b, h, w = 1, 12, 10
    K = G.default_intrinsics(w, h)
    R, t = G.mirror_pose(torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([0.5]))
    image = torch.rand(b, 3, h, w)
    depth = torch.full((b, 1, h, w), 6.0)
    depth[..., 3, 4] = 0.0
    mask = torch.ones(b, 1, h, w, dtype=torch.bool)
    warped, valid = G.reflection_warp(image, depth, K, R, t, mask)
    assert valid.dtype == torch.float32 and set(valid.unique().tolist()) == {0.0, 1.0}
    assert valid[0, 0, 3, 4] == 0 and valid[0, 0, 3, 5] == 1  # depth 0 is invalid
    assert (valid[0, 0, 0] == 0).all()  # the top row's reflection lies below the image
    # with a free pose, depth 0 (the camera centre) could project inside: still invalid
    ahead = torch.tensor([[0.0, 0.0, 5.0]])
    _, valid_zero = G.reflection_warp(
        image, torch.zeros_like(depth), K, torch.eye(3)[None], ahead, mask
    )
    _, valid_one = G.reflection_warp(
        image, torch.ones_like(depth), K, torch.eye(3)[None], ahead, mask
    )
    assert valid_zero.sum() == 0 and valid_one.sum() == h * w
    assert (warped[valid.expand_as(warped) == 0] == 0).all()
    # no water where the reflection lands -> invalid
    _, valid_dry = G.reflection_warp(image, depth, K, R, t, torch.zeros(b, 1, h, w))
    assert valid_dry.sum() == 0
    # in front of the virtual camera by less than eps: invalid, though the centre pixel of an
    # odd-sized image would project inside; by more than eps: valid
    K9 = G.default_intrinsics(9, 7)
    depth9, ones9 = torch.full((1, 1, 7, 9), 2.0), torch.ones(1, 1, 7, 9)
    image9 = torch.rand(1, 3, 7, 9)
    for dz, expect in [(5e-4, 0.0), (0.01, 1.0)]:
        _, v9 = G.reflection_warp(
            image9, depth9, K9, torch.eye(3)[None], torch.tensor([[0.0, 0.0, -2.0 + dz]]), ones9
        )
        assert v9[0, 0, 3, 4] == expect and v9.sum() == expect
    # behind the virtual camera -> invalid
    _, valid_behind = G.reflection_warp(
        image, depth, K, torch.eye(3)[None], torch.tensor([[0.0, 0.0, -7.0]]), mask.float()
    )
    assert valid_behind.sum() == 0
    # a width-1 / height-1 image works
    for hh, ww in [(1, 5), (6, 1)]:
        warped1, valid1 = G.reflection_warp(
            torch.rand(1, 3, hh, ww),
            torch.full((1, 1, hh, ww), 3.0),
            G.default_intrinsics(ww, hh),
            R,
            t,
            torch.ones(1, 1, hh, ww),
        )
        assert warped1.shape == (1, 3, hh, ww) and valid1.shape == (1, 1, hh, ww)


# ----------------------------------------------------------------------------- gradients


def test_gradcheck_plane_depth():
    n, d = _random_planes(2, torch.float64)
    n.requires_grad_(True)
    d.requires_grad_(True)
    K = G.default_intrinsics(5, 6, 2, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda n_, d_: G.plane_depth(n_, d_, K, 6, 5), (n, d))


def test_gradcheck_reflection_warp():
    h, w = 6, 7
    K = G.default_intrinsics(w, h, dtype=torch.float64)
    u, v = G.pixel_grid(h, w, dtype=torch.float64)[:2]
    image = torch.stack([torch.sin(0.9 * u + 0.4 * v), torch.cos(0.5 * u - 0.7 * v)])[None]
    mask = torch.ones(1, 1, h, w, dtype=torch.float64)
    depth = (torch.rand(1, 1, h, w, dtype=torch.float64) * 3 + 4).requires_grad_(True)
    axis_angle = torch.tensor([[0.02, -0.01, 0.03]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[0.01, -0.8, 0.02]], dtype=torch.float64, requires_grad=True)

    def warp(depth_, axis_angle_, t_):
        R, t2 = G.pose_from_axis_angle(axis_angle_, t_)
        return G.reflection_warp(image, depth_, K, R, t2, mask)[0]

    R0, _ = G.pose_from_axis_angle(axis_angle, t)
    _, valid = G.reflection_warp(image, depth, K, R0, t, mask)
    assert valid.sum() > 0.4 * h * w
    assert torch.autograd.gradcheck(warp, (depth, axis_angle, t))


def test_warp_gradients_finite_near_zero_depth_in_virtual_camera():
    h, w = 8, 9
    K = G.default_intrinsics(w, h)
    image = torch.rand(1, 3, h, w)
    depth = 2.0 + (torch.rand(1, 1, h, w) - 0.5) * 0.004
    depth[..., ::2, ::3] = 2.0  # z_v exactly 0 there
    depth.requires_grad_(True)
    R = torch.eye(3)[None].requires_grad_(True)
    t = torch.tensor([[0.0, 0.0, -2.0]], requires_grad=True)  # z_v spans about ±2e-3
    warped, valid = G.reflection_warp(image, depth, K, R, t, torch.ones(1, 1, h, w))
    assert torch.isfinite(warped).all()
    (warped.sum() + ((warped - image).abs() * valid).sum()).backward()
    for g in (depth.grad, R.grad, t.grad):
        assert torch.isfinite(g).all()


# ----------------------------------------------------------------------------- errors


def test_shape_errors_are_readable():
    with pytest.raises(ValueError, match=r"normal must have shape \(B, 3\), got \(2, 2\)"):
        G.mirror_pose(torch.zeros(2, 2), torch.ones(2))
    with pytest.raises(ValueError, match=r"distance has B=3 .* earlier argument has B=2"):
        G.mirror_pose(torch.zeros(2, 3), torch.ones(3))
    with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\), got \(3, 3\)"):
        G.plane_depth(torch.zeros(1, 3), torch.ones(1), torch.eye(3), 4, 4)
    image, K = torch.rand(1, 3, 8, 8), G.default_intrinsics(8, 8)
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    with pytest.raises(ValueError, match=r"depth has H=7 .* earlier argument has H=8"):
        G.reflection_warp(image, torch.ones(1, 1, 7, 8), K, R, t, torch.ones(1, 1, 8, 8))
    with pytest.raises(ValueError, match=r"depth must have shape \(B, 1, H, W\)"):
        G.reflection_warp(image, torch.ones(1, 8, 8), K, R, t, torch.ones(1, 1, 8, 8))
    with pytest.raises(ValueError, match="image must be a floating-point tensor"):
        G.flip_vertical(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), K)
    with pytest.raises(ValueError, match="points must be a torch.Tensor"):
        G.project(np.zeros((1, 3, 2, 2)), K)
    with pytest.raises(ValueError, match="height and width must be >= 1"):
        G.plane_depth(torch.zeros(1, 3), torch.ones(1), K, 0, 4)


def test_device_agnostic_on_meta_tensors():
    """No function creates tensors on a fixed device: everything runs on the meta device."""
    meta = torch.device("meta")
    K = G.default_intrinsics(8, 6, 2, device=meta)
    n, d = torch.randn(2, 3, device=meta), torch.ones(2, device=meta)
    R, t = G.mirror_pose(n, d)
    outputs = [
        *G.plane_from_pose(R, t),
        G.plane_depth(n, d, K, 6, 8),
        *G.reflection_warp(
            torch.rand(2, 3, 6, 8, device=meta),
            torch.rand(2, 1, 6, 8, device=meta),
            K,
            R,
            t,
            torch.ones(2, 1, 6, 8, device=meta),
        ),
        G.scale_intrinsics(K, 2.0, 0.5),
        G.crop_intrinsics(K, 1, 2),
        *G.pose_from_axis_angle(n, n),
        G.metric_scale(d, 2.0),
        G.pixel_grid(6, 8, device=meta),
    ]
    assert all(x.device == meta for x in outputs)
    assert outputs[2].shape == (2, 1, 6, 8) and outputs[3].shape == (2, 3, 6, 8)


def test_normal_from_pitch_roll_rotates_the_level_normal():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    pitch = torch.tensor([0.0, 0.2, -0.1, 0.05])
    roll = torch.tensor([0.0, 0.0, 0.04, -0.03])
    n = G.normal_from_pitch_roll(pitch, roll)
    rz = axis_angle_to_rotation_matrix(torch.stack([0 * roll, 0 * roll, roll], 1))
    # a right-handed rotation about +x takes +y towards +z: positive pitch tilts n forward
    rx = axis_angle_to_rotation_matrix(torch.stack([pitch, 0 * pitch, 0 * pitch], 1))
    level = torch.tensor([0.0, 1.0, 0.0]).expand(4, 3)[..., None]
    torch.testing.assert_close(n, (rx @ rz @ level)[..., 0], rtol=0, atol=1e-6)
    torch.testing.assert_close(n.norm(dim=1), torch.ones(4))
    with pytest.raises(ValueError):
        G.normal_from_pitch_roll(pitch, roll[:2])


# ----------------------------------------------------------------------------- visibility


def _board_scene(pitch_deg: float, board_x: tuple[float, float], h: int = 96, w: int = 128):
    """A wall at z = 20 and a board at z = 6 (x in ``board_x``, 1.5 m above to 0.5 m below the
    camera), 2 m above the water; returns depth, K, n, d, the above-water pixels and the
    analytic occlusion: the segment from the virtual centre ``C_v = 2dn`` to a wall point
    crosses the board."""
    K = G.default_intrinsics(w, h)
    n = G.normal_from_pitch_roll(torch.tensor([math.radians(pitch_deg)]), torch.tensor([0.0]))
    d = torch.tensor([2.0])
    rays = G.backproject(torch.ones(1, 1, h, w), K)[0]  # (3, H, W), unit z
    x0, x1, y0, y1, zb, zw = board_x[0], board_x[1], -1.5, 0.5, 6.0, 20.0
    on_board = (rays[0] * zb >= x0) & (rays[0] * zb <= x1) & (rays[1] * zb >= y0)
    on_board &= rays[1] * zb <= y1
    depth = torch.where(on_board, torch.tensor(zb), torch.tensor(zw))[None, None]
    X = rays * depth[0]
    above = (torch.einsum("c,chw->hw", n[0], X) < d[0])[None, None]
    c_v = 2 * d[0] * n[0]
    s = (zb - c_v[2]) / (X[2] - c_v[2])
    P = c_v[:, None, None] + s * (X - c_v[:, None, None])
    crosses = (s > 0) & (s < 1) & (P[0] >= x0) & (P[0] <= x1) & (P[1] >= y0) & (P[1] <= y1)
    occluded = (crosses & ~on_board)[None, None]
    return depth, K, n, d, above, occluded


@pytest.mark.parametrize("pitch", [0.0, 8.0])
def test_reflection_visibility_matches_the_board_shadow(pitch):
    """The z-buffer finds exactly the wall points the board hides from the virtual camera
    (away from a 2-pixel band around the shadow's outline), in a batch of two boards."""
    scenes = [_board_scene(pitch, (-1.0, 0.5)), _board_scene(pitch, (0.3, 2.0))]
    depth, K, n, d, above, occluded = (torch.cat(x) for x in zip(*scenes, strict=True))
    R, t = G.mirror_pose(n, d)
    visible = G.reflection_visibility(depth, K, R, t, valid=above)
    assert visible.dtype == torch.bool and visible.shape == depth.shape
    band = F.max_pool2d(occluded.float(), 5, 1, 2) - (-F.max_pool2d(-occluded.float(), 5, 1, 2))
    judged = above & (band == 0)
    for i in range(2):
        assert occluded[i][judged[i]].sum() > 50  # the test has a shadow to find
        assert (visible[i] == ~occluded[i])[judged[i]].all()
    assert not visible[~above].any()  # non-candidates are never visible
    # the warp's occlusion option removes exactly those pixels from its valid set; the water
    # (the pixels below the waterline) is the mirror: whatever depth it is given, it neither
    # occludes nor is scored
    mask = (~above).float()
    image = torch.rand(2, 3, *depth.shape[-2:])
    _, plain = G.reflection_warp(image, depth, K, R, t, mask)
    _, aware = G.reflection_warp(image, depth, K, R, t, mask, occlusion=True)
    dry = plain * (1 - mask)
    torch.testing.assert_close(
        aware, dry * G.reflection_visibility(depth, K, R, t, valid=dry).float()
    )
    assert 0 < aware.sum() < dry.sum()
    near_water = torch.where(mask > 0, torch.rand_like(depth) * 3 + 0.5, depth)
    _, aware_near = G.reflection_warp(image, near_water, K, R, t, mask, occlusion=True)
    torch.testing.assert_close(aware_near, aware)


def test_reflection_visibility_of_a_lone_surface_hides_nothing():
    """A fronto-parallel wall seen by a level camera (``z_v = z``) occludes nothing, at any
    tolerance down to zero; a pixel with no depth is never visible."""
    h, w = 32, 48
    K = G.default_intrinsics(w, h)
    R, t = G.mirror_pose(torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([1.5]))
    depth = torch.full((1, 1, h, w), 10.0)
    depth[..., 3, 4] = 0.0
    visible = G.reflection_visibility(depth, K, R, t, rel_tol=0.0)
    assert visible.sum() == h * w - 1 and not visible[..., 3, 4]


def test_the_warp_lives_in_its_own_module_and_stays_reachable_from_geometry():
    from reflectdepth import warp

    assert G.reflection_warp is warp.reflection_warp
    assert G.reflection_visibility is warp.reflection_visibility
    with pytest.raises(AttributeError, match="no_such_function"):
        G.no_such_function  # noqa: B018
