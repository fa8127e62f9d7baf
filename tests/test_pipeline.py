"""Predictor, intrinsics helpers, outputs and point clouds, on tiny random networks."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from reflectdepth import geometry, io
from reflectdepth.errors import UserError
from reflectdepth.networks import DepthNet, PoseNet, SegmentationNet
from reflectdepth.pipeline import (
    Predictor,
    default_intrinsics,
    find_images,
    intrinsics_from_exif,
    intrinsics_from_fov,
    parse_intrinsics,
    resolve_intrinsics,
    save_prediction,
)
from reflectdepth.pointcloud import depth_to_points, read_ply, save_point_cloud
from reflectdepth.training.export import export_networks

W, H = 96, 64  # input images; the networks run at 64x32


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    nets = {
        "segmentation": SegmentationNet(width=4),
        "depth": DepthNet(width=4, init_depth=10.0),
        "pose": PoseNet(),
    }
    path = tmp_path_factory.mktemp("model") / "model"
    return export_networks(path, nets, {"input_size": [64, 32]})


@pytest.fixture(scope="module")
def predictor(weights):
    torch.set_num_threads(1)
    return Predictor.from_weights(weights)


def scene(seed=0):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    image[H // 2 :] = (image[: H // 2][::-1] * 0.6).astype(np.uint8)  # a darker reflection
    mask = np.zeros((H, W), bool)
    mask[H // 2 :] = True
    return image, mask


# ------------------------------------------------------------------------------ predictor


def test_prediction_at_input_resolution_with_plane_completion(predictor):
    image, _ = scene()
    pred = predictor.predict(image)
    assert pred.depth.shape == (H, W) and pred.depth.dtype == np.float32
    assert pred.mask.shape == (H, W) and pred.mask.dtype == bool
    assert pred.network_size == (64, 32)
    assert pred.unit == "relative" and pred.scale == 1.0
    assert pred.unit_description.startswith("camera heights")
    assert abs(np.linalg.norm(pred.normal) - 1.0) < 1e-6
    np.testing.assert_allclose(pred.K, default_intrinsics(W, H))
    assert (pred.depth > 0).all()


def test_water_pixels_get_the_plane_depth_at_input_resolution(predictor):
    image, mask = scene()
    pred = predictor.predict(image, mask=mask)
    assert pred.mask_source == "user"
    np.testing.assert_array_equal(pred.mask, mask)
    K = torch.as_tensor(pred.K)[None].float()
    plane = geometry.plane_depth(
        torch.as_tensor(pred.normal)[None].float(), torch.tensor([pred.distance]).float(), K, H, W
    )[0, 0].numpy()
    plane = np.minimum(plane, predictor.depth_net.max_depth)
    hit = mask & (plane > 0)
    assert hit.sum() > 0.9 * mask.sum()
    np.testing.assert_allclose(pred.depth[hit], plane[hit], rtol=1e-5)
    np.testing.assert_array_equal(pred.depth[~mask], pred.network_depth[~mask])


def test_camera_height_scales_depth_by_h_over_d(predictor):
    image, mask = scene()
    rel = predictor.predict(image, mask=mask)
    metric = predictor.predict(image, mask=mask, camera_height=2.5)
    assert metric.unit == "m" and metric.camera_height == 2.5
    assert metric.scale == pytest.approx(2.5 / rel.distance)
    assert metric.distance == pytest.approx(2.5)
    np.testing.assert_allclose(metric.depth, rel.depth * metric.scale, rtol=1e-5)


def test_batch_matches_single_predictions(predictor):
    images = [scene(0)[0], scene(1)[0]]
    batch = predictor.predict_batch(images)
    for image, pred in zip(images, batch, strict=True):
        single = predictor.predict(image)
        np.testing.assert_allclose(pred.depth, single.depth, rtol=1e-4, atol=1e-4)


def test_plane_normal_override(predictor):
    image, mask = scene()
    normal = np.array([0.0, 0.9, 0.1])
    pred = predictor.predict(image, mask=mask, plane_normal=normal)
    np.testing.assert_allclose(pred.normal, normal / np.linalg.norm(normal), atol=1e-6)


def test_gray_rgba_and_16_bit_arrays_are_accepted(predictor):
    image, _ = scene()
    for variant in (
        image[..., 0],
        np.dstack([image, image[..., :1]]),
        image.astype(np.uint16) * 257,
    ):
        assert predictor.predict(variant).depth.shape == (H, W)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"image": np.zeros((20, 20, 3), np.uint8)}, "too small"),
        ({"mask": np.zeros((10, 10), bool)}, "does not match"),
        ({"K": np.zeros((3, 3))}, "fx, fy > 0"),
        ({"camera_height": -1.0}, "positive"),
        ({"refine_steps": -2}, ">= 0"),
    ],
)
def test_bad_inputs_raise_user_errors(predictor, kwargs, message):
    args = {"image": scene()[0], **kwargs}
    with pytest.raises(UserError, match=message):
        predictor.predict(**args)


def test_refinement_changes_the_prediction_and_keeps_the_model(predictor):
    image, mask = scene()
    before = predictor.predict(image, mask=mask)
    state = {k: v.clone() for k, v in predictor.depth_net.state_dict().items()}
    refined = predictor.predict(image, mask=mask, refine_steps=3, refine_lr=1e-2)
    assert refined.refine_steps == 3
    assert math.isfinite(refined.info["loss_first"]) and refined.info["loss_first"] > 0
    assert np.abs(refined.depth - before.depth).max() > 1e-3
    for k, v in predictor.depth_net.state_dict().items():
        assert torch.equal(v, state[k]), k  # the predictor's own networks are untouched
    again = predictor.predict(image, mask=mask)
    np.testing.assert_array_equal(again.depth, before.depth)


REFINE_WITHOUT_LIGHTNING = """
import sys
import numpy as np
import torch
from reflectdepth.pipeline import Predictor

torch.set_num_threads(1)
rng = np.random.default_rng(0)
image = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
image[32:] = (image[:32][::-1] * 0.6).astype(np.uint8)
mask = np.zeros((64, 96), bool)
mask[32:] = True
predictor = Predictor.from_weights(sys.argv[1])
before = predictor.predict(image, mask=mask)
refined = predictor.predict(image, mask=mask, refine_steps=2, refine_lr=1e-2)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("lightning", "pytorch_lightning"))
print(float(np.abs(refined.depth - before.depth).max()), loaded)
"""


def test_photometric_refinement_changes_the_depth_without_importing_lightning(weights):
    """The refinement loss is the Lightning-free DepthObjective: a fresh process refines a
    photo (its depth moves) and has imported neither ``lightning`` nor ``pytorch_lightning``."""
    proc = subprocess.run(
        [sys.executable, "-c", REFINE_WITHOUT_LIGHTNING, str(weights)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    change, loaded = proc.stdout.split(" ", 1)
    assert float(change) > 1e-3
    assert loaded.strip() == "[]"


def test_network_size_override_and_too_small_size(weights):
    pred = Predictor.from_weights(weights, network_size=(96, 64)).predict(scene()[0])
    assert pred.network_size == (96, 64)
    with pytest.raises(UserError, match="too small"):
        Predictor.from_weights(weights, network_size=(16, 16))


def test_missing_default_model_is_a_clear_error(monkeypatch, tmp_path):
    import reflectdepth.predictor as predictor

    monkeypatch.setattr(predictor, "default_weights_path", lambda: tmp_path / "none.safetensors")
    with pytest.raises(UserError, match="no shipped default model"):
        Predictor.from_weights()


def test_unreadable_and_incomplete_checkpoints(tmp_path, weights):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file at all")
    with pytest.raises(UserError, match="bad.safetensors"):
        Predictor.from_weights(bad)
    seg_only = export_networks(tmp_path / "seg", {"segmentation": SegmentationNet(width=4)})
    with pytest.raises(UserError, match="no depth or pose network"):
        Predictor.from_weights(seg_only)
    config = json.loads(weights.with_suffix(".json").read_text())
    config["networks"]["depth"]["width"] = 8  # weights of width 4 no longer fit
    mismatched = tmp_path / "mismatched.safetensors"
    mismatched.write_bytes(weights.read_bytes())
    (tmp_path / "mismatched.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match="mismatched.*depth weights do not fit"):
        Predictor.from_weights(mismatched)
    merged = Predictor.from_weights([seg_only, weights])
    assert merged.seg_net is not None and merged.network_size == (64, 32)


# ------------------------------------------------------------------------------ intrinsics


def test_intrinsics_from_fov_exif_json_and_default(tmp_path):
    K = intrinsics_from_fov(W, H, 90.0)
    assert K[0, 0] == pytest.approx(W / 2) and K[1, 1] == pytest.approx(W / 2)
    assert (K[0, 2], K[1, 2]) == ((W - 1) / 2, (H - 1) / 2)

    from PIL import Image

    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = 28
    path = tmp_path / "photo.jpg"
    Image.fromarray(scene()[0]).save(path, exif=exif.tobytes())
    K_exif, source = resolve_intrinsics(path, W, H)
    assert K_exif[0, 0] == pytest.approx(28 / 36 * W) and source.startswith("exif")
    assert intrinsics_from_exif(path, W, H)[1, 1] == pytest.approx(28 / 36 * W)
    plain = tmp_path / "plain.png"
    Image.fromarray(scene()[0]).save(plain)
    K_def, source = resolve_intrinsics(plain, W, H)
    assert K_def[0, 0] == pytest.approx(0.58 * W) and source.startswith("default")

    full = [[100.0, 0.0, 40.0], [0.0, 110.0, 30.0], [0.0, 0.0, 1.0]]
    np.testing.assert_allclose(parse_intrinsics(full).for_size(W, H), full)
    np.testing.assert_allclose(parse_intrinsics({"K": full}).for_size(W, H), full)
    spec = parse_intrinsics({"fx": 100.0, "width": 2 * W, "height": 2 * H})
    K_half = spec.for_size(W, H)  # given for 2x the size: halved focal, still centred
    assert K_half[0, 0] == pytest.approx(50.0) and K_half[1, 1] == pytest.approx(50.0)
    assert K_half[0, 2] == pytest.approx((W - 1) / 2)
    for bad in ([[1, 2], [3, 4]], {"fy": 3}, {"K": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}):
        with pytest.raises(UserError):
            parse_intrinsics(bad)


def test_find_images_folder_and_errors(tmp_path):
    for name in ("b.png", "a.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    assert [p.name for p in find_images([tmp_path])] == ["a.jpg", "b.png"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserError, match="no images"):
        find_images([empty])
    with pytest.raises(UserError, match="not found"):
        find_images([tmp_path / "missing.png"])
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.png").write_bytes(b"x")
    with pytest.raises(UserError, match="same outputs"):
        find_images([tmp_path, tmp_path / "sub"])


# ------------------------------------------------------------------------------ outputs


def test_point_cloud_has_one_vertex_per_valid_depth(tmp_path):
    image, mask = scene()
    depth = np.linspace(1.0, 20.0, H * W, dtype=np.float32).reshape(H, W)
    depth[:5] = 0.0
    depth[10, 10] = np.nan
    K = default_intrinsics(W, H)
    n = save_point_cloud(tmp_path / "a.ply", depth, K, image, mask=mask)
    valid = np.isfinite(depth) & (depth > 0)
    assert n == valid.sum()
    cloud = read_ply(tmp_path / "a.ply")
    assert cloud["points"].shape == (valid.sum(), 3)
    np.testing.assert_array_equal(cloud["colors"], image[valid])
    np.testing.assert_array_equal(cloud["water"], mask[valid])
    np.testing.assert_allclose(cloud["points"][:, 2], depth[valid], rtol=1e-6)
    # back-projection: pixel (u, v) = (20, 30) at depth D is X = D (u - cx) / fx
    u, v = 20, 30
    index = int(valid[:v].sum() + valid[v, :u].sum())
    x_expected = depth[v, u] * (u - K[0, 2]) / K[0, 0]
    assert cloud["points"][index, 0] == pytest.approx(x_expected, rel=1e-5)
    points, _, _ = depth_to_points(depth, K, stride=3)
    assert len(points) == valid[::3, ::3].sum()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply"]


def test_save_prediction_writes_all_or_nothing(tmp_path, predictor, monkeypatch):
    image, _ = scene()
    pred = predictor.predict(image)
    paths = save_prediction(tmp_path, "scene", image, pred, {"weights": "w"})
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths.values())
    record = json.loads(paths["json"].read_text())
    assert record["weights"] == "w" and record["outputs"]["ply"] == "scene.ply"
    np.testing.assert_array_equal(np.load(paths["depth_npy"]), pred.depth)
    np.testing.assert_array_equal(io.read_mask(paths["mask_png"]), pred.mask)

    import reflectdepth.pointcloud as pointcloud

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(pointcloud, "save_point_cloud", broken)
    out = tmp_path / "second"
    out.mkdir()
    with pytest.raises(OSError, match="disk full"):
        save_prediction(out, "scene", image, pred)
    assert list(out.iterdir()) == []


def test_oracle_plane_reproduces_the_synthetic_water_depth(predictor):
    from reflectdepth.data.synth.generate import render_scene

    s = render_scene(3, 128, 64)
    pred = predictor.predict(
        s.rgb, K=s.K, mask=s.mask, camera_height=s.camera_height, plane_normal=s.plane_normal
    )
    water = s.mask & (s.depth > 0)
    assert water.sum() > 100
    np.testing.assert_allclose(pred.depth[water], s.depth[water], rtol=1e-5)


def test_plane_from_the_reflection_replaces_the_pose_nets_normal(weights, predictor):
    """``plane="reflection"``: the normal comes from the photo's reflection, the distance
    stays the model's, a given normal still wins, and the source is recorded."""
    from reflectdepth.data.synth.generate import render_scene

    s = render_scene(2, 256, 128, family="pond", pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
    mirror = Predictor.from_weights(weights, plane="reflection")
    pred = mirror.predict(s.rgb, K=s.K, mask=s.mask)
    net = predictor.predict(s.rgb, K=s.K, mask=s.mask)
    error = np.degrees(np.arccos(min(abs(pred.normal @ s.plane_normal), 1.0)))
    assert pred.plane_source == "reflection" and error < 1.0
    assert net.plane_source == "network" and pred.distance == pytest.approx(net.distance)
    np.testing.assert_allclose(pred.network_depth, net.network_depth)  # the depth net's output
    assert pred.to_json()["plane"]["normal_source"] == "reflection"
    given = mirror.predict(s.rgb, K=s.K, mask=s.mask, plane_normal=[0.0, 1.0, 0.0])
    assert given.plane_source == "given" and given.normal[1] == pytest.approx(1.0)
    flat = np.full((H, W, 3), 90, np.uint8)  # no texture, no matches: the network's normal
    mask = np.zeros((H, W), bool)
    mask[H // 2 :] = True
    fallback = mirror.predict(flat, mask=mask)
    assert fallback.plane_source == "network"
    assert fallback.plane_checks == [
        "reflection unavailable: 0 of 0 reflection matches agree (need 4)"
    ]
    assert fallback.to_json()["plane"]["checks"] == fallback.plane_checks
    np.testing.assert_allclose(fallback.normal, predictor.predict(flat, mask=mask).normal)
    with pytest.raises(UserError, match="plane must be one of network, reflection"):
        Predictor.from_weights(weights, plane="imu")
    assert predictor.plane == "network"


def fake_reflection(monkeypatch, normal):
    """Make the reflection estimator return ``normal`` (as if 40 of 50 matches agreed)."""
    from reflectdepth import reflection_plane

    found = reflection_plane.PlaneEstimate(np.asarray(normal, np.float64), 50, 40)
    monkeypatch.setattr(reflection_plane, "estimate_plane_normal", lambda *a, **k: found)


def turned(normal, roll_deg=0.0, pitch_deg=0.0):
    """``normal`` (3,) with its horizon rolled by ``roll_deg`` (about the optical axis) and
    pitched by ``pitch_deg`` (about x; positive lowers the horizon: looking up)."""
    r, p = np.radians(roll_deg), np.radians(pitch_deg)
    Rz = np.array([[np.cos(r), np.sin(r), 0.0], [-np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), np.sin(p)], [0.0, -np.sin(p), np.cos(p)]])
    return Rz @ Rx @ np.asarray(normal, np.float64)


@pytest.mark.parametrize(("roll", "pitch", "reason"), [(15.0, 0.0, "roll"), (0.0, 10.0, "horizon")])
def test_an_implausible_reflection_normal_falls_back_to_the_network(
    weights, predictor, monkeypatch, roll, pitch, reason
):
    """A reflection estimate rolled 15 deg, or pitched so that its horizon (row
    31.5 + 55.7 tan 10 = 41.3) cuts through the bottom-half water, is not used: the pose net's
    normal is, and the JSON says so and why."""
    image, mask = scene()
    net = predictor.predict(image, mask=mask)
    bad = turned(net.normal, roll, pitch)
    fake_reflection(monkeypatch, bad)
    pred = Predictor.from_weights(weights, plane="reflection").predict(image, mask=mask)
    assert pred.plane_source == "network"
    np.testing.assert_allclose(pred.normal, net.normal)
    np.testing.assert_allclose(pred.depth, net.depth)
    record = json.loads(json.dumps(pred.to_json()))["plane"]
    assert {"normal", "distance", "unit", "convention", "normal_source"} <= set(record)
    assert record["normal_source"] == "network"
    assert any(c.startswith(f"reflection rejected: {reason}:") for c in record["checks"])
    rejected = record["rejected_normal"]
    np.testing.assert_allclose(rejected["normal"], bad)
    assert any(r.startswith(f"{reason}:") for r in rejected["reasons"])
    assert net.plane_checks == [] and net.to_json()["plane"]["rejected_normal"] is None


def test_a_plausible_reflection_normal_is_used_unchanged(weights, predictor, monkeypatch):
    image, mask = scene()
    net = predictor.predict(image, mask=mask)
    good = turned(net.normal, roll_deg=2.0, pitch_deg=-2.0)  # horizon up: water stays below
    fake_reflection(monkeypatch, good)
    pred = Predictor.from_weights(weights, plane="reflection").predict(image, mask=mask)
    assert pred.plane_source == "reflection" and pred.plane_checks == []
    np.testing.assert_allclose(pred.normal, good, atol=1e-7)
    given = predictor.predict(image, mask=mask, plane_normal=good)
    np.testing.assert_array_equal(pred.depth, given.depth)  # the very same plane
    record = pred.to_json()["plane"]
    assert record["normal_source"] == "reflection" and record["checks"] == []
    assert record["rejected_normal"] is None


def test_an_implausible_network_normal_is_flagged_not_replaced(predictor):
    image, mask = scene()
    net = predictor.predict(image, mask=mask)
    above = predictor.predict(image, mask=~mask)  # all the water above the level horizon
    assert above.plane_source == "network"
    np.testing.assert_allclose(above.normal, net.normal)
    [flag] = above.plane_checks
    assert flag.startswith("network implausible: horizon: 100.0 %")
    assert above.to_json()["plane"]["checks"] == [flag]
    assert above.to_json()["plane"]["rejected_normal"] is None


def test_a_predictor_from_loaded_networks_uses_them_with_the_bundles_defaults(tmp_path):
    """``Predictor.from_bundle`` (what ``adapt`` prepares with): the very network objects,
    and the same size, threshold and ``"predict"`` defaults as ``from_weights`` reads."""
    from reflectdepth.training.export import load_networks

    nets = {"depth": DepthNet(width=4), "pose": PoseNet()}
    config = {
        "input_size": [64, 32],
        "train_config": {"pose_source": "reflection", "seg_threshold": 0.4},
        "predict": {"level": "stereo", "depth_slope": 0.8},
    }
    path = export_networks(tmp_path / "bundle", nets, config)
    loaded, loaded_config = load_networks(path)
    bundle = Predictor.from_bundle(loaded, loaded_config, [path])
    assert bundle.depth_net is loaded["depth"] and bundle.pose_net is loaded["pose"]
    assert bundle.describe() == Predictor.from_weights(path).describe()
    assert (bundle.plane, bundle.level, bundle.depth_slope) == ("reflection", "stereo", 0.8)
    assert bundle.threshold == 0.4 and bundle.network_size == (64, 32)
    assert Predictor.from_bundle(loaded, loaded_config, level="network").level == "network"


def test_a_model_trained_on_the_reflection_plane_predicts_with_it(tmp_path):
    nets = {"depth": DepthNet(width=4), "pose": PoseNet()}
    config = {"input_size": [64, 32], "train_config": {"pose_source": "reflection"}}
    path = export_networks(tmp_path / "refl", nets, config)
    assert Predictor.from_weights(path).describe()["plane"] == "reflection"
    assert Predictor.from_weights(path, plane="network").plane == "network"
    assert Predictor.from_weights(path).level == "network"
    train = {"pose_source": "reflection", "depth_level": "photometric"}
    path = export_networks(tmp_path / "level", nets, {**config, "train_config": train})
    assert Predictor.from_weights(path).describe()["level"] == "photometric"
    assert Predictor.from_weights(path, level="network").level == "network"
