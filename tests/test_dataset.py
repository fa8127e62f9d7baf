"""Tests for reflectdepth.data: the on-disk dataset, its transforms and the DataModule."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from reflectdepth import io
from reflectdepth.data import (
    SampleError,
    WaterSceneDataModule,
    WaterSceneDataset,
    convert_folder,
    deterministic_split,
    parse_size,
)
from reflectdepth.errors import UserError

W, H = 48, 32


def _depth_map(seed: int, w: int = W, h: int = H) -> np.ndarray:
    """Two depth levels (5 m top half, 20 m bottom half) with scattered invalid holes."""
    rng = np.random.default_rng(seed)
    depth = np.where(np.arange(h)[:, None] < h // 2, 5.0, 20.0) * np.ones((1, w))
    depth[rng.random((h, w)) < 0.15] = 0.0
    return depth.astype(np.float32)


def make_dataset(
    root,
    names=("a", "b", "c"),
    size=(W, H),
    depth_format="png",
    cameras=None,
    splits=None,
):
    """A tiny dataset in the DESIGN §4 layout; returns {name: (rgb, depth, mask)} arrays."""
    w, h = size
    for sub in ("rgb", "depth", "mask"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    arrays = {}
    for i, name in enumerate(names):
        rgb = np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)
        depth = _depth_map(i, w, h)
        mask = np.zeros((h, w), bool)
        mask[h // 2 :] = True
        io.write_image_png(root / "rgb" / f"{name}.png", rgb)
        if depth_format == "png":
            io.write_depth_png16(root / "depth" / f"{name}.png", depth)
        elif depth_format == "npy":
            io.write_npy(root / "depth" / f"{name}.npy", depth)
        else:
            io.write_depth_exr(root / "depth" / f"{name}.exr", depth)
        io.write_mask_png(root / "mask" / f"{name}.png", mask)
        arrays[name] = (rgb, depth, mask)
    if cameras is not None:
        (root / "cameras.json").write_text(json.dumps(cameras))
    for split_name, listed in (splits or {}).items():
        (root / "splits").mkdir(exist_ok=True)
        (root / "splits" / f"{split_name}.txt").write_text("\n".join(listed) + "\n")
    return arrays


# ------------------------------------------------------------------------------ basics


def test_sample_schema_and_values(tmp_path):
    arrays = make_dataset(tmp_path)
    ds = WaterSceneDataset(tmp_path)
    assert len(ds) == 3 and ds.names == ["a", "b", "c"]
    s = ds[1]
    assert s["name"] == "b"
    expected = {
        "image": ((3, H, W), torch.float32),
        "depth": ((1, H, W), torch.float32),
        "mask": ((1, H, W), torch.float32),
        "K": ((3, 3), torch.float32),
        "plane_normal": ((3,), torch.float32),
        "plane_distance": ((), torch.float32),
        "has_plane": ((), torch.bool),
        "camera_height": ((), torch.float32),
        "has_depth": ((), torch.bool),
        "has_mask": ((), torch.bool),
        "original_size": ((2,), torch.int64),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(s[key].shape) == shape and s[key].dtype == dtype, key
    rgb, depth, mask = arrays["b"]
    np.testing.assert_allclose(s["image"].permute(1, 2, 0).numpy() * 255, rgb, atol=1e-3)
    np.testing.assert_allclose(s["depth"][0].numpy(), depth, atol=0.5 / 256)
    np.testing.assert_array_equal(s["mask"][0].numpy(), mask.astype(np.float32))
    # no cameras.json: documented default intrinsics, no plane, unknown camera height
    K = s["K"].numpy()
    np.testing.assert_allclose(
        K, [[0.58 * W, 0, (W - 1) / 2], [0, 0.58 * W, (H - 1) / 2], [0, 0, 1]]
    )
    assert not s["has_plane"] and torch.all(s["plane_normal"] == 0) and s["plane_distance"] == 0
    assert math.isnan(float(s["camera_height"]))
    assert s["has_depth"] and s["has_mask"] and s["original_size"].tolist() == [W, H]


def test_cameras_json_read(tmp_path):
    K = [[40.0, 0.0, 22.0], [0.0, 41.0, 17.5], [0.0, 0.0, 1.0]]
    cameras = {
        "a": {"K": K, "plane": {"normal": [0, 2, 0.1], "distance": 3.5}, "camera_height": 3.4},
        "b": {"camera_height": 2.0, "pitch_deg": -5.0},
        # K given for twice the resolution of the files: rescaled to the files
        "c": {"K": [[80.0, 0, 45.5], [0, 82.0, 35.5], [0, 0, 1]], "width": 2 * W, "height": 2 * H},
    }
    make_dataset(tmp_path, cameras=cameras)
    ds = WaterSceneDataset(tmp_path)
    a, b, c = ds[0], ds[1], ds[2]
    np.testing.assert_allclose(a["K"].numpy(), K)
    n = np.array([0, 2, 0.1]) / np.linalg.norm([0, 2, 0.1])
    np.testing.assert_allclose(a["plane_normal"].numpy(), n, rtol=1e-6)
    assert a["has_plane"] and a["plane_distance"] == pytest.approx(3.5)
    assert a["camera_height"] == pytest.approx(3.4)
    assert not b["has_plane"] and b["camera_height"] == pytest.approx(2.0)
    np.testing.assert_allclose(b["K"][0, 0], 0.58 * W)  # no K: the default
    # u' = 0.5 (u + 0.5) - 0.5: cx 45.5 -> 22.5, cy 35.5 -> 17.5, focal lengths halve
    np.testing.assert_allclose(c["K"].numpy(), [[40, 0, 22.5], [0, 41, 17.5], [0, 0, 1]])


def test_default_fov(tmp_path):
    make_dataset(tmp_path, names=("a",))
    s = WaterSceneDataset(tmp_path, default_fov=90.0)[0]
    # a 90° horizontal field of view: fx = (W / 2) / tan(45°)
    np.testing.assert_allclose(s["K"][0, 0], W / 2, rtol=1e-6)
    np.testing.assert_allclose(s["K"][1, 1], W / 2, rtol=1e-6)
    np.testing.assert_allclose(s["K"][:2, 2], [(W - 1) / 2, (H - 1) / 2])


@pytest.mark.parametrize(
    "cameras, match",
    [
        ({"a": {"K": [[1, 0], [0, 1]]}}, "K must be finite numbers of shape"),
        ({"a": {"K": [[-5, 0, 1], [0, 5, 1], [0, 0, 1]]}}, "fx, fy > 0"),
        ({"a": {"plane": {"normal": [0, 0, 0], "distance": 1}}}, "non-zero"),
        ({"a": {"plane": {"normal": [0, 1, 0], "distance": -1}}}, "plane distance"),
        ({"a": {"camera_height": "high"}}, "camera_height"),
        ({"a": [1, 2]}, "expected an object"),
    ],
)
def test_bad_cameras_entry(tmp_path, cameras, match):
    make_dataset(tmp_path, names=("a",), cameras=cameras)
    with pytest.raises(UserError, match=match) as err:
        WaterSceneDataset(tmp_path)
    assert "cameras.json" in str(err.value) and "'a'" in str(err.value)


def test_malformed_cameras_json(tmp_path):
    make_dataset(tmp_path, names=("a",))
    (tmp_path / "cameras.json").write_text("{oops")
    with pytest.raises(UserError, match="cannot read JSON") as err:
        WaterSceneDataset(tmp_path)
    assert str(tmp_path / "cameras.json") in str(err.value)


@pytest.mark.parametrize("depth_format", ["png", "npy", "exr"])
def test_each_depth_format(tmp_path, depth_format):
    arrays = make_dataset(tmp_path, names=("a",), depth_format=depth_format)
    s = WaterSceneDataset(tmp_path)[0]
    tol = 0.5 / 256 if depth_format == "png" else 0.0
    np.testing.assert_allclose(s["depth"][0].numpy(), arrays["a"][1], atol=tol)


def test_invalid_depth_stays_invalid_after_load_and_resize(tmp_path):
    make_dataset(tmp_path, names=("a",), depth_format="npy")
    depth = np.full((H, W), 10.0, np.float32)
    depth[::3, ::2] = np.nan
    depth[1::4, 1::3] = np.inf
    depth[5:12, 7:30] = -1.0
    depth[20:, 40:] = 0.0
    np.save(tmp_path / "depth" / "a.npy", depth)
    s = WaterSceneDataset(tmp_path)[0]
    loaded = s["depth"][0].numpy()
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(loaded[~valid], 0.0)
    np.testing.assert_array_equal(loaded[valid], 10.0)
    for size in [(20, 12), (17, 9), (96, 64)]:
        out = WaterSceneDataset(tmp_path, size=size)[0]["depth"]
        assert out.shape == (1, size[1], size[0])
        assert torch.isfinite(out).all()
        assert set(out.unique().tolist()) == {0.0, 10.0}  # no blend of holes into valid depth
        assert (out == 0).float().mean() > 0.2  # the holes survive


def test_resized_depth_takes_values_from_the_valid_set_only(tmp_path):
    make_dataset(tmp_path, names=("a",), depth_format="npy")
    ds = WaterSceneDataset(tmp_path, size=(19, 11))
    out = ds[0]["depth"]
    # input levels are 5 and 20 with holes: nothing in between (no flying pixels)
    assert set(out.unique().tolist()) <= {0.0, 5.0, 20.0}
    assert {5.0, 20.0} <= set(out.unique().tolist())


def test_max_depth(tmp_path):
    make_dataset(tmp_path, names=("a",))
    out = WaterSceneDataset(tmp_path, max_depth=10.0)[0]["depth"]
    assert set(out.unique().tolist()) == {0.0, 5.0}


def test_masks_stay_binary_after_resize(tmp_path):
    make_dataset(tmp_path, names=("a",))
    mask = np.random.default_rng(5).random((H, W)) < 0.4
    io.write_mask_png(tmp_path / "mask" / "a.png", mask)
    for size in [(13, 7), (31, 19), (100, 70)]:
        out = WaterSceneDataset(tmp_path, size=size)[0]["mask"]
        assert set(out.unique().tolist()) == {0.0, 1.0}
    for crop in ("center", "random"):
        out = WaterSceneDataset(tmp_path, size=(20, 20), crop=crop)[0]["mask"]
        assert set(out.unique().tolist()) <= {0.0, 1.0}


# ------------------------------------------------------------------------------ K and geometry


POINT = np.array([0.9, -0.4, 6.0])  # a 3-D scene point, camera frame, metres
K_ORIG = [[70.0, 0.0, 47.3], [0.0, 65.0, 30.8], [0.0, 0.0, 1.0]]
# Far below the 0.5 px brief: a half-pixel convention error (cx' = sx·cx) moves the
# projection by 0.1-0.3 px at these scales and must fail; the measured error is < 0.01 px.
MARKER_TOL = 0.05


def _project(K, X) -> np.ndarray:
    uvw = np.asarray(K, np.float64) @ X
    return uvw[:2] / uvw[2]


def _marker_dataset(root, orig=(96, 64)) -> None:
    """One image whose only content is a small Gaussian blob at the projection of POINT."""
    w, h = orig
    make_dataset(root, names=("m",), size=orig, cameras={"m": {"K": K_ORIG}})
    u, v = _project(K_ORIG, POINT)
    yy, xx = np.mgrid[0:h, 0:w]
    blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 2.5**2))
    io.write_image_png(root / "rgb" / "m.png", np.repeat(blob[..., None], 3, axis=2))


def _marker_location(image: torch.Tensor) -> np.ndarray:
    """Intensity-weighted centroid (u, v) of the blob in a (3, H, W) image."""
    weight = image[0].double().numpy()
    weight = np.where(weight > 0.02, weight, 0.0)
    v, u = np.mgrid[0 : weight.shape[0], 0 : weight.shape[1]]
    return np.array([(u * weight).sum(), (v * weight).sum()]) / weight.sum()


@pytest.mark.parametrize("size", [(96, 64), (40, 24), (64, 48), (150, 80)])
def test_resize_keeps_projection_on_the_marker(tmp_path, size):
    _marker_dataset(tmp_path)
    s = WaterSceneDataset(tmp_path, size=size)[0]
    assert tuple(s["image"].shape) == (3, size[1], size[0])
    expected = _project(s["K"].double().numpy(), POINT)
    np.testing.assert_allclose(_marker_location(s["image"]), expected, atol=MARKER_TOL)


@pytest.mark.parametrize("crop", ["center", "random"])
def test_crop_keeps_projection_on_the_marker(tmp_path, crop):
    _marker_dataset(tmp_path)
    ds = WaterSceneDataset(tmp_path, size=(60, 36), crop=crop)
    seen = set()
    for seed in range(6):
        torch.manual_seed(seed)
        s = ds[0]
        assert tuple(s["image"].shape) == (3, 36, 60)
        K = s["K"].double().numpy()
        # uniform scale 60/96 = 0.625 (covers 36 rows: 40 rows), then a crop of 60 x 36
        np.testing.assert_allclose([K[0, 0], K[1, 1]], [70 * 0.625, 65 * 0.625], rtol=1e-6)
        seen.add(round(float(K[1, 2]), 4))
        expected = _project(K, POINT)
        np.testing.assert_allclose(_marker_location(s["image"]), expected, atol=MARKER_TOL)
    assert (len(seen) == 1) if crop == "center" else (len(seen) > 1)


def test_hflip_updates_K_and_plane(tmp_path):
    _marker_dataset(tmp_path)
    cameras = {"m": {"K": K_ORIG, "plane": {"normal": [0.1, 0.99, 0.05], "distance": 2.0}}}
    (tmp_path / "cameras.json").write_text(json.dumps(cameras))
    plain = WaterSceneDataset(tmp_path)[0]
    s = WaterSceneDataset(tmp_path, hflip=1.0)[0]
    torch.testing.assert_close(s["image"], plain["image"].flip(-1))
    assert s["K"][0, 2] == pytest.approx(95 - 47.3)
    # the mirrored scene: x -> -x in the camera frame
    mirrored = POINT * np.array([-1.0, 1.0, 1.0])
    expected = _project(s["K"].double().numpy(), mirrored)
    np.testing.assert_allclose(_marker_location(s["image"]), expected, atol=MARKER_TOL)
    assert s["plane_normal"][0] == pytest.approx(-plain["plane_normal"][0])
    assert s["plane_normal"][1:].tolist() == pytest.approx(plain["plane_normal"][1:].tolist())


def test_photometric_augmentation_changes_only_the_network_input(tmp_path):
    from reflectdepth.data.augment import photometric_augment

    _marker_dataset(tmp_path)
    plain = WaterSceneDataset(tmp_path)[0]
    assert "image_aug" not in plain
    torch.manual_seed(0)
    s = WaterSceneDataset(tmp_path, photometric=1.0)[0]
    for key in ("image", "depth", "mask", "K", "plane_normal"):
        torch.testing.assert_close(s[key], plain[key])  # geometry and the clean image intact
    aug = s["image_aug"]
    assert aug.shape == plain["image"].shape and aug.dtype == torch.float32
    assert 0.0 <= float(aug.min()) and float(aug.max()) <= 1.0
    assert float((aug - plain["image"]).abs().max()) > 0.02  # (a black frame, one bright blob)
    # a global transform: the marker (the brightest spot) stays where it was
    np.testing.assert_allclose(_marker_location(aug), _marker_location(plain["image"]), atol=1.0)
    torch.manual_seed(0)
    first = photometric_augment(plain["image"])
    torch.manual_seed(0)
    torch.testing.assert_close(photometric_augment(plain["image"]), first)  # seeded
    with pytest.raises(UserError, match="photometric"):
        WaterSceneDataset(tmp_path, photometric=2.0)


# ------------------------------------------------------------------------------ splits


def test_split_files_respected(tmp_path):
    make_dataset(
        tmp_path,
        names=("a", "b", "c", "d"),
        splits={"train": ["# training scenes", "c.png", "a", ""], "test": ["d"]},
    )
    assert WaterSceneDataset(tmp_path, split="train").names == ["c", "a"]
    assert WaterSceneDataset(tmp_path, split="test").names == ["d"]
    listed = tmp_path / "mine.txt"
    listed.write_text("b\n")
    assert WaterSceneDataset(tmp_path, split=listed).names == ["b"]
    assert WaterSceneDataset(tmp_path, split=str(listed)).names == ["b"]
    (tmp_path / "splits" / "test.txt").unlink()  # only a train list: test is the rest
    assert WaterSceneDataset(tmp_path, split="test").names == ["b", "d"]


def test_split_file_with_unknown_name(tmp_path):
    make_dataset(tmp_path, names=("a", "b"), splits={"train": ["a", "zzz"]})
    with pytest.raises(UserError, match="zzz") as err:
        WaterSceneDataset(tmp_path, split="train")
    assert "skip_bad" in str(err.value)
    assert WaterSceneDataset(tmp_path, split="train", skip_bad=True).names == ["a"]


def test_unknown_split_name_or_missing_list(tmp_path):
    make_dataset(tmp_path, names=("a",))
    with pytest.raises(UserError, match="split 'val'"):
        WaterSceneDataset(tmp_path, split="val")
    with pytest.raises(UserError, match="split file not found"):
        WaterSceneDataset(tmp_path, split=tmp_path / "nope.txt")


def test_deterministic_split(tmp_path):
    names = [f"s{i:03d}" for i in range(50)]
    train, test = deterministic_split(names, 0.2, seed=0)
    assert len(test) == 10 and len(train) == 40
    assert sorted(train + test) == names and not set(train) & set(test)
    assert deterministic_split(list(reversed(names)), 0.2, seed=0) == (train, test)
    assert deterministic_split(names, 0.2, seed=1)[1] != test
    assert len(deterministic_split([f"{i}" for i in range(3251)], 0.2)[1]) == 650
    assert [len(part) for part in deterministic_split(["x", "y"], 0.9)] == [1, 1]

    make_dataset(tmp_path, names=[f"n{i}" for i in range(10)])
    ds_train = WaterSceneDataset(tmp_path, split="train", test_fraction=0.3, seed=4)
    ds_test = WaterSceneDataset(tmp_path, split="test", test_fraction=0.3, seed=4)
    assert len(ds_train) == 7 and len(ds_test) == 3
    assert sorted(ds_train.names + ds_test.names) == [f"n{i}" for i in range(10)]
    again = WaterSceneDataset(tmp_path, split="test", test_fraction=0.3, seed=4)
    assert again.names == ds_test.names


# ------------------------------------------------------------------------------ bad input


def test_missing_depth_or_mask(tmp_path):
    make_dataset(tmp_path, names=("a", "b"))
    (tmp_path / "depth" / "b.png").unlink()
    (tmp_path / "mask" / "a.png").unlink()
    with pytest.raises(UserError, match="depth file not found|mask not found") as err:
        WaterSceneDataset(tmp_path)
    assert "and 1 more" in str(err.value)
    with pytest.raises(UserError, match="b") as err:
        WaterSceneDataset(tmp_path, require_mask=False)
    assert str(tmp_path / "depth" / "b") in str(err.value)
    ds = WaterSceneDataset(tmp_path, require_depth=False, require_mask=False)
    a, b = ds[0], ds[1]
    assert a["has_depth"] and not a["has_mask"] and torch.all(a["mask"] == 0)
    assert b["has_mask"] and not b["has_depth"] and torch.all(b["depth"] == 0)


def test_mismatched_sizes_name_the_files(tmp_path):
    make_dataset(tmp_path, names=("a", "b"))
    io.write_mask_png(tmp_path / "mask" / "b.png", np.ones((H, W + 2), bool))
    with pytest.raises(UserError, match="does not match") as err:
        WaterSceneDataset(tmp_path)
    assert str(tmp_path / "mask" / "b.png") in str(err.value)
    assert str(tmp_path / "rgb" / "b.png") in str(err.value)
    io.write_mask_png(tmp_path / "mask" / "b.png", np.ones((H, W), bool))
    io.write_depth_png16(tmp_path / "depth" / "a.png", np.ones((H - 1, W)))
    with pytest.raises(UserError, match="does not match") as err:
        WaterSceneDataset(tmp_path)
    assert str(tmp_path / "depth" / "a.png") in str(err.value)


def test_corrupt_file_error_and_skip_bad(tmp_path, caplog):
    make_dataset(tmp_path, names=("a", "b", "c"))
    (tmp_path / "rgb" / "b.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match="cannot read image") as err:
        WaterSceneDataset(tmp_path)
    assert str(tmp_path / "rgb" / "b.png") in str(err.value)
    with caplog.at_level(logging.WARNING, logger="reflectdepth.data.dataset"):
        ds = WaterSceneDataset(tmp_path, skip_bad=True)
    assert ds.names == ["a", "c"]
    assert "b.png" in caplog.text


def test_8bit_depth_png_rejected_at_construction(tmp_path):
    make_dataset(tmp_path, names=("a",))
    Image.fromarray(np.full((H, W), 3, np.uint8)).save(tmp_path / "depth" / "a.png")
    with pytest.raises(UserError, match="16-bit") as err:
        WaterSceneDataset(tmp_path)
    assert str(tmp_path / "depth" / "a.png") in str(err.value)


def _truncate(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_file_corrupt_past_its_header(tmp_path, caplog):
    make_dataset(tmp_path, names=("a", "b", "c"))
    _truncate(tmp_path / "rgb" / "b.png")  # header fine, pixel data cut
    ds = WaterSceneDataset(tmp_path)  # construction checks headers only
    with pytest.raises(SampleError, match="cannot read image") as err:
        ds[1]
    assert str(tmp_path / "rgb" / "b.png") in str(err.value)
    ds = WaterSceneDataset(tmp_path, skip_bad=True)
    with caplog.at_level(logging.WARNING, logger="reflectdepth.data.dataset"):
        s = ds[1]
    assert s["name"] == "c" and "b.png" in caplog.text
    assert [ds[i]["name"] for i in range(3)] == ["a", "c", "c"]


def test_worker_error_is_one_clear_line(tmp_path):
    make_dataset(tmp_path, names=("a", "b"))
    _truncate(tmp_path / "mask" / "b.png")
    ds = WaterSceneDataset(tmp_path)
    loader = DataLoader(ds, batch_size=2, num_workers=1)
    with pytest.raises(SampleError) as err:
        next(iter(loader))
    message = str(err.value)
    assert message.startswith("cannot read mask: ") and str(tmp_path / "mask" / "b.png") in message
    assert "\n" not in message and "Traceback" not in message


def test_bad_arguments(tmp_path):
    make_dataset(tmp_path, names=("a",))
    with pytest.raises(UserError, match="dataset folder not found"):
        WaterSceneDataset(tmp_path / "nope")
    with pytest.raises(UserError, match="size"):
        WaterSceneDataset(tmp_path, size=(0, 5))
    with pytest.raises(UserError, match="crop"):
        WaterSceneDataset(tmp_path, size=(8, 8), crop="middle")
    with pytest.raises(UserError, match="image folder not found"):
        WaterSceneDataset(tmp_path, dirs={"rgb": "images"})
    assert parse_size("64x32") == (64, 32) and parse_size([64, 32]) == (64, 32)
    with pytest.raises(UserError, match="WxH"):
        parse_size("64by32")


def test_configurable_dirs_and_jpeg(tmp_path):
    make_dataset(tmp_path, names=("a",))
    (tmp_path / "rgb").rename(tmp_path / "images")
    (tmp_path / "mask").rename(tmp_path / "water")
    rgb = np.asarray(Image.open(tmp_path / "images" / "a.png"))
    (tmp_path / "images" / "a.png").unlink()
    Image.fromarray(rgb).save(tmp_path / "images" / "a.jpg", quality=95)
    ds = WaterSceneDataset(tmp_path, dirs={"rgb": "images", "mask": "water"})
    s = ds[0]
    assert s["name"] == "a" and s["image"].shape == (3, H, W) and s["has_mask"]


def test_convert_folder(tmp_path, caplog):
    src = tmp_path / "src"
    for sub in ("images", "depths", "masks"):
        (src / sub).mkdir(parents=True)
    rgb = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth_mm = np.full((H, W), 12_345, np.uint16)
    depth_mm[0, :5] = 0
    for key in ("0001", "0002"):
        Image.fromarray(rgb).save(src / "images" / f"{key}_rgb.png")
        Image.fromarray(depth_mm).save(src / "depths" / f"{key}_depth.png")
    Image.fromarray(np.eye(H, W, dtype=np.uint8) * 3).save(src / "masks" / "mask_0001.png")
    out = tmp_path / "out"
    with pytest.raises(UserError, match="no mask file for scene '0002'"):
        convert_folder(src / "images", src / "depths", src / "masks", out)
    with caplog.at_level(logging.WARNING, logger="reflectdepth.data.dataset"):
        names = convert_folder(
            src / "images", src / "depths", src / "masks", out, depth_scale=1.0,
            depth_unit=0.001, require_all=False,
        )  # fmt: skip
    assert names == ["0001"] and "0002_rgb.png" in caplog.text
    s = WaterSceneDataset(out)[0]
    assert s["name"] == "0001"
    np.testing.assert_array_equal(s["image"].permute(1, 2, 0).numpy() * 255, rgb)
    np.testing.assert_allclose(s["depth"][0, 1:].numpy(), 12.345, atol=0.5 / 256)
    assert torch.all(s["depth"][0, 0, :5] == 0)
    np.testing.assert_array_equal(s["mask"][0].numpy(), np.eye(H, W))


# ------------------------------------------------------------------------------ DataModule


def test_datamodule_batches(tmp_path):
    make_dataset(tmp_path, names=[f"n{i}" for i in range(10)])
    dm = WaterSceneDataModule(
        tmp_path, size="32x16", batch_size=3, num_workers=0, crop="random", hflip=0.5
    )
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 8 and len(dm.datasets["val"]) == 2
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (3, 3, 16, 32) and batch["image"].dtype == torch.float32
    assert batch["depth"].shape == (3, 1, 16, 32) and batch["mask"].shape == (3, 1, 16, 32)
    assert batch["K"].shape == (3, 3, 3) and batch["plane_normal"].shape == (3, 3)
    assert batch["camera_height"].shape == (3,) and batch["has_plane"].dtype == torch.bool
    assert isinstance(batch["name"], list) and len(batch["name"]) == 3
    assert sum(len(b["name"]) for b in dm.train_dataloader()) == 6  # drop_last: 8 -> 2 x 3
    val = list(dm.val_dataloader())
    assert [b["name"] for b in val] == [dm.datasets["val"].names]  # not shuffled
    assert dm.datasets["val"].crop == "center" and dm.datasets["val"].hflip == 0.0
    dm.setup("test")
    assert next(iter(dm.test_dataloader()))["image"].shape == (2, 3, 16, 32)


def test_datamodule_val_holdout(tmp_path):
    """val_holdout validates on training samples it keeps out of training, never on test."""
    names = [f"n{i:02d}" for i in range(20)]
    make_dataset(tmp_path, names=names, splits={"train": names[:15], "test": names[15:]})
    dm = WaterSceneDataModule(tmp_path, size="32x16", batch_size=2, val_holdout=4, seed=3)
    dm.setup("fit")
    train, val = dm.datasets["train"].names, dm.datasets["val"].names
    assert len(val) == 4 and len(train) == 11
    assert sorted(train + val) == names[:15]  # a partition of the training split
    dm.setup("test")
    assert dm.datasets["test"].names == names[15:]
    again = WaterSceneDataModule(tmp_path, size="32x16", val_holdout=4, seed=3)
    again.setup("fit")
    assert again.datasets["val"].names == val  # reproducible
    other = WaterSceneDataModule(tmp_path, size="32x16", val_holdout=4, seed=4)
    other.setup("fit")
    assert other.datasets["val"].names != val  # drawn with the dataset's seed
    plain = WaterSceneDataModule(tmp_path, size="32x16")
    plain.setup("fit")
    assert plain.datasets["val"].names == names[15:]  # default: val_split ("test")
    with pytest.raises(UserError, match="leaves no training samples"):
        WaterSceneDataModule(tmp_path, val_holdout=15).setup("fit")
    with pytest.raises(UserError, match="val_holdout"):
        WaterSceneDataModule(tmp_path, val_holdout=-1)


def test_dataset_split_as_name_list(tmp_path):
    make_dataset(tmp_path, names=["a", "b", "c"])
    assert WaterSceneDataset(tmp_path, split=["c", "a"]).names == ["c", "a"]
    with pytest.raises(UserError, match=r"listed in split '<1 names>' but no such image"):
        WaterSceneDataset(tmp_path, split=["zz"])
