"""Tests for reflectdepth.io: image/depth/mask readers, atomic writers, checkpoints."""

from __future__ import annotations

import base64
import os
import subprocess
import sys

import cv2
import numpy as np
import OpenEXR
import pytest
import torch
from PIL import Image

from reflectdepth import io
from reflectdepth.errors import UserError

# Written by the reference OpenEXR library (Python bindings 3.5.3) from
# d = arange(30).reshape(6, 5) * 0.5 + 1 (5 wide, 6 high), with d[1, 2] = NaN, d[2, 3] = -1:
# channels R=d, G=B=0, FLOAT, ZIP compression.
EXR_ZIP_RGB = (
    "di8xAQIAAABjaGFubmVscwBjaGxpc3QANwAAAEIAAgAAAAAAAAABAAAAAQAAAEcAAgAAAAAAAAABAAAAAQAAAFIAAgAA"
    "AAAAAAABAAAAAQAAAABjb21wcmVzc2lvbgBjb21wcmVzc2lvbgABAAAAA2RhdGFXaW5kb3cAYm94MmkAEAAAAAAAAAAA"
    "AAAABAAAAAUAAABkaXNwbGF5V2luZG93AGJveDJpABAAAAAAAAAAAAAAAAQAAAAFAAAAbGluZU9yZGVyAGxpbmVPcmRl"
    "cgABAAAAAHBpeGVsQXNwZWN0UmF0aW8AZmxvYXQABAAAAAAAgD9zY3JlZW5XaW5kb3dDZW50ZXIAdjJmAAgAAAAAAAAA"
    "AAAAAHNjcmVlbldpbmRvd1dpZHRoAGZsb2F0AAQAAAAAAIA/dHlwZQBzdHJpbmcADQAAAHNjYW5saW5laW1hZ2UAXgEA"
    "AAAAAAAAAAAAigAAAHheY2jAAhgYHA40NCxIOOAA4oHYEABhPVAAySs8MLiArAcGHA4EbEhYwMCARQoIOiomFMzIWJCw"
    "IgKLZMOGgB0eBxxOWFwwwCLZcEPjgcILiQ8CPziwSDbsd9zveMABBEG8/4wwcQgLJP6fESYL8iFMHsSC6LM/eNAeJooM"
    "DtrDIBZJYmUB3Imuwg=="
)
# The same d as a single HALF channel Y, RLE compression (one scanline per chunk).
EXR_RLE_HALF = (
    "di8xAQIAAABjaGFubmVscwBjaGxpc3QAEwAAAFkAAQAAAAAAAAABAAAAAQAAAABjb21wcmVzc2lvbgBjb21wcmVzc2lv"
    "bgABAAAAAWRhdGFXaW5kb3cAYm94MmkAEAAAAAAAAAAAAAAABAAAAAUAAABkaXNwbGF5V2luZG93AGJveDJpABAAAAAA"
    "AAAAAAAAAAQAAAAFAAAAbGluZU9yZGVyAGxpbmVPcmRlcgABAAAAAHBpeGVsQXNwZWN0UmF0aW8AZmxvYXQABAAAAAAA"
    "gD9zY3JlZW5XaW5kb3dDZW50ZXIAdjJmAAgAAAAAAAAAAAAAAHNjcmVlbldpbmRvd1dpZHRoAGZsb2F0AAQAAAAAAIA/"
    "dHlwZQBzdHJpbmcADQAAAHNjYW5saW5laW1hZ2UAYgEAAAAAAAB0AQAAAAAAAIYBAAAAAAAAmAEAAAAAAACqAQAAAAAA"
    "ALwBAAAAAAAAAAAAAAoAAAAAPAA+AEAAQQBCAQAAAAoAAAAAQwBEAH4ARYBFAgAAAAoAAAAARoBGAEcAvABIAwAAAAoA"
    "AABASIBIwEgASUBJBAAAAAoAAACAScBJAEpASoBKBQAAAAcAAAAEwP4KgQKA"
)
# d without NaN/-1 as channel Z, PIZ compression.
EXR_PIZ = (
    "di8xAQIAAABjaGFubmVscwBjaGxpc3QAEwAAAFoAAgAAAAAAAAABAAAAAQAAAABjb21wcmVzc2lvbgBjb21wcmVzc2lv"
    "bgABAAAABGRhdGFXaW5kb3cAYm94MmkAEAAAAAAAAAAAAAAABAAAAAUAAABkaXNwbGF5V2luZG93AGJveDJpABAAAAAA"
    "AAAAAAAAAAQAAAAFAAAAbGluZU9yZGVyAGxpbmVPcmRlcgABAAAAAHBpeGVsQXNwZWN0UmF0aW8AZmxvYXQABAAAAAAA"
    "gD9zY3JlZW5XaW5kb3dDZW50ZXIAdjJmAAgAAAAAAAAAAAAAAHNjcmVlbldpbmRvd1dpZHRoAGZsb2F0AAQAAAAAAIA/"
    "dHlwZQBzdHJpbmcADQAAAHNjYW5saW5laW1hZ2UAOgEAAAAAAAAAAAAAeAAAAAAAgD8AAMA/AAAAQAAAIEAAAEBAAABg"
    "QAAAgEAAAJBAAACgQAAAsEAAAMBAAADQQAAA4EAAAPBAAAAAQQAACEEAABBBAAAYQQAAIEEAAChBAAAwQQAAOEEAAEBB"
    "AABIQQAAUEEAAFhBAABgQQAAaEEAAHBBAAB4QQ=="
)


def _fixture_depth() -> np.ndarray:
    d = np.arange(30, dtype=np.float32).reshape(6, 5) * 0.5 + 1
    d[1, 2] = 0.0  # NaN in the file
    d[2, 3] = 0.0  # -1 in the file
    return d


def _noise_rgb(h: int = 24, w: int = 40, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _dir_listing(path) -> list[str]:
    return sorted(os.listdir(path))


# ------------------------------------------------------------------------------ images


def test_read_image_rgb_png_round_trip(tmp_path):
    rgb = _noise_rgb()
    io.write_image_png(tmp_path / "a.png", rgb)
    out = io.read_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (24, 40, 3)
    np.testing.assert_array_equal(out, rgb)


def test_read_image_grayscale_is_replicated(tmp_path):
    gray = _noise_rgb()[..., 0]
    Image.fromarray(gray, "L").save(tmp_path / "g.png")
    out = io.read_image(tmp_path / "g.png")
    assert out.shape == (24, 40, 3) and out.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], gray)


def test_read_image_rgba_drops_alpha(tmp_path):
    rgb = _noise_rgb()
    alpha = np.zeros((24, 40, 1), np.uint8)  # fully transparent: colours must survive
    Image.fromarray(np.concatenate([rgb, alpha], axis=2), "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), rgb)


def test_read_image_16bit_rgb_and_gray_scaled_to_8bit(tmp_path):
    rgb16 = np.random.default_rng(1).integers(0, 65536, (24, 40, 3), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16[..., ::-1])  # OpenCV writes BGR
    out = io.read_image(tmp_path / "c16.png")
    assert out.dtype == np.uint8 and out.shape == (24, 40, 3)
    assert np.abs(out.astype(int) - rgb16 / 257.0).max() <= 1.0

    gray16 = (np.arange(24 * 40).reshape(24, 40) * 68).astype(np.uint16)
    Image.fromarray(gray16).save(tmp_path / "g16.png")
    out = io.read_image(tmp_path / "g16.png")
    assert out.shape == (24, 40, 3)
    np.testing.assert_array_equal(out[..., 1], np.rint(gray16 / 257.0).astype(np.uint8))


def test_read_image_palette(tmp_path):
    index = np.zeros((8, 8), np.uint8)
    index[:4] = 1
    im = Image.fromarray(index, "P")
    im.putpalette([0, 0, 0, 200, 10, 30])
    im.save(tmp_path / "p.png")
    out = io.read_image(tmp_path / "p.png")
    assert out.shape == (8, 8, 3)
    np.testing.assert_array_equal(out[0, 0], (200, 10, 30))
    np.testing.assert_array_equal(out[7, 7], (0, 0, 0))


def test_read_image_applies_exif_orientation(tmp_path):
    stored = np.zeros((20, 30, 3), np.uint8)
    stored[:10] = (255, 0, 0)  # top half red
    stored[10:] = (0, 0, 255)  # bottom half blue
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90° clockwise to display"
    Image.fromarray(stored).save(tmp_path / "r.jpg", quality=95, exif=exif)
    out = io.read_image(tmp_path / "r.jpg")
    assert out.shape == (30, 20, 3)
    assert io.image_size(tmp_path / "r.jpg") == (20, 30)
    # Clockwise rotation moves the top (red) to the right and the bottom (blue) to the left.
    assert out[15, 17, 0] > 200 and out[15, 17, 2] < 60
    assert out[15, 2, 2] > 200 and out[15, 2, 0] < 60


def test_read_image_missing_file(tmp_path):
    path = tmp_path / "nope.png"
    with pytest.raises(UserError, match="file not found") as err:
        io.read_image(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("content", [b"", b"this is not an image at all", b"\x89PNG\r\n\x1a\n"])
def test_read_image_corrupt_file_names_it(tmp_path, content):
    path = tmp_path / "bad.png"
    path.write_bytes(content)
    with pytest.raises(UserError, match="cannot read image") as err:
        io.read_image(path)
    assert str(path) in str(err.value)


def test_read_image_truncated_png_names_it(tmp_path):
    io.write_image_png(tmp_path / "full.png", _noise_rgb(64, 64))
    data = (tmp_path / "full.png").read_bytes()
    path = tmp_path / "cut.png"
    path.write_bytes(data[: len(data) // 2])
    assert io.image_size(path) == (64, 64)  # the header is intact ...
    with pytest.raises(UserError, match="cannot read image") as err:  # ... the pixels are not
        io.read_image(path)
    assert str(path) in str(err.value)


def test_read_image_directory_is_not_a_file(tmp_path):
    with pytest.raises(UserError, match="not a file"):
        io.read_image(tmp_path)


# ------------------------------------------------------------------------------ masks


def test_read_mask_gray_rgb_rgba_npy(tmp_path):
    water = np.zeros((10, 12), bool)
    water[6:] = True
    water[0, 0] = True
    io.write_mask_png(tmp_path / "m.png", water)
    assert np.unique(np.asarray(Image.open(tmp_path / "m.png"))).tolist() == [0, 255]
    out = io.read_mask(tmp_path / "m.png")
    assert out.dtype == np.bool_ and out.shape == (10, 12)
    np.testing.assert_array_equal(out, water)

    Image.fromarray(water.astype(np.uint8)).save(tmp_path / "m01.png")  # 0/1 values
    np.testing.assert_array_equal(io.read_mask(tmp_path / "m01.png"), water)

    rgb = np.zeros((10, 12, 3), np.uint8)
    rgb[..., 1] = water * 7  # only the green channel marks water
    Image.fromarray(rgb).save(tmp_path / "mrgb.png")
    np.testing.assert_array_equal(io.read_mask(tmp_path / "mrgb.png"), water)

    rgba = np.concatenate([rgb, np.full((10, 12, 1), 255, np.uint8)], axis=2)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "mrgba.png")  # opaque alpha is not water
    np.testing.assert_array_equal(io.read_mask(tmp_path / "mrgba.png"), water)

    np.save(tmp_path / "m.npy", water.astype(np.float32)[None])
    np.testing.assert_array_equal(io.read_mask(tmp_path / "m.npy"), water)
    assert io.mask_size(tmp_path / "m.npy") == (12, 10)


def test_read_mask_missing_and_corrupt(tmp_path):
    with pytest.raises(UserError, match="file not found"):
        io.read_mask(tmp_path / "m.png")
    (tmp_path / "m.png").write_bytes(b"garbage")
    with pytest.raises(UserError, match="cannot read mask") as err:
        io.read_mask(tmp_path / "m.png")
    assert str(tmp_path / "m.png") in str(err.value)


# ------------------------------------------------------------------------------ depth


def test_depth_png16_round_trip_and_invalid(tmp_path):
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 120.0, (16, 20)).astype(np.float32)
    depth[0, :4] = [0.0, np.nan, np.inf, -3.0]
    io.write_depth_png16(tmp_path / "d.png", depth)
    raw = np.asarray(Image.open(tmp_path / "d.png"))
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw[0, :4], 0)
    out = io.read_depth(tmp_path / "d.png")
    assert out.dtype == np.float32 and out.shape == (16, 20)
    np.testing.assert_array_equal(out[0, :4], 0.0)
    valid = np.isfinite(depth) & (depth > 0)
    assert np.abs(out[valid] - depth[valid]).max() <= 0.5 / 256 + 1e-6
    assert (out[valid] > 0).all()


def test_png_compress_level_changes_bytes_not_pixels(tmp_path):
    """The dataset writer's fast zlib level: same decoded arrays, a larger file."""
    rng = np.random.default_rng(4)
    v, u = np.mgrid[0:64, 0:96]
    image = np.stack([u * 2, v * 3, (u + v) % 256], -1).astype(np.uint8)
    image[::7] = rng.integers(0, 256, image[::7].shape, dtype=np.uint8)
    depth = (1.0 + u * 0.37 + v * 0.05).astype(np.float32)
    mask = (u + v) % 5 == 0
    sizes = {}
    for level in (1, 9):
        paths = [tmp_path / f"{name}{level}.png" for name in ("rgb", "depth", "mask")]
        io.write_image_png(paths[0], image, compress_level=level)
        io.write_depth_png16(paths[1], depth, compress_level=level)
        io.write_mask_png(paths[2], mask, compress_level=level)
        np.testing.assert_array_equal(io.read_image(paths[0]), image)
        np.testing.assert_array_equal(
            io.read_depth(paths[1]), io.read_depth(tmp_path / "depth1.png")
        )
        np.testing.assert_array_equal(io.read_mask(paths[2]), mask)
        sizes[level] = sum(p.stat().st_size for p in paths)
    assert sizes[1] > sizes[9]


def test_depth_png16_custom_scale_and_range(tmp_path):
    depth = np.array([[0.001, 1.5, 300.0, 0.0]], np.float32)
    io.write_depth_png16(tmp_path / "d.png", depth, scale=1000.0)
    out = io.read_depth(tmp_path / "d.png", png_scale=1000.0)
    np.testing.assert_allclose(out, [[0.001, 1.5, 65.535, 0.0]], rtol=1e-6)
    io.write_depth_png16(tmp_path / "e.png", np.array([[1e-4, 500.0]], np.float32))
    out = io.read_depth(tmp_path / "e.png")  # a tiny depth stays valid, a huge one is clipped
    np.testing.assert_allclose(out, [[1 / 256, 65535 / 256]], rtol=1e-6)


def test_depth_png_8bit_or_colour_rejected(tmp_path):
    Image.fromarray(np.full((4, 4), 9, np.uint8)).save(tmp_path / "d8.png")
    for fn in (io.read_depth, io.depth_size):
        with pytest.raises(UserError, match="16-bit") as err:
            fn(tmp_path / "d8.png")
        assert str(tmp_path / "d8.png") in str(err.value)
    io.write_image_png(tmp_path / "rgb.png", _noise_rgb(4, 4))
    with pytest.raises(UserError, match="16-bit"):
        io.read_depth(tmp_path / "rgb.png")


@pytest.mark.parametrize("shape", [(6, 7), (1, 6, 7), (6, 7, 1)])
def test_depth_npy_shapes_and_invalid(tmp_path, shape):
    depth = np.linspace(1, 40, 42).reshape(6, 7)
    depth[2, 3], depth[4, 5], depth[0, 0], depth[5, 6] = np.nan, np.inf, -1.0, -np.inf
    np.save(tmp_path / "d.npy", depth.reshape(shape))  # float64 on disk
    out = io.read_depth(tmp_path / "d.npy")
    assert out.dtype == np.float32 and out.shape == (6, 7)
    assert out[2, 3] == out[4, 5] == out[0, 0] == out[5, 6] == 0.0
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[1], depth[1], rtol=1e-6)
    assert io.depth_size(tmp_path / "d.npy") == (7, 6)


def test_depth_npy_bad_shape_and_pickle(tmp_path):
    np.save(tmp_path / "d.npy", np.ones((2, 5, 5), np.float32))
    with pytest.raises(UserError, match=r"shape \(2, 5, 5\)") as err:
        io.read_depth(tmp_path / "d.npy")
    assert str(tmp_path / "d.npy") in str(err.value)
    np.save(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(UserError, match="cannot read depth"):
        io.read_depth(tmp_path / "o.npy")


def test_depth_unknown_suffix(tmp_path):
    (tmp_path / "d.tga").write_bytes(b"x")
    with pytest.raises(UserError, match="unknown format"):
        io.read_depth(tmp_path / "d.tga")


def test_depth_exr_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.1, 119.0, (37, 23)).astype(np.float32)  # 37 rows: a partial chunk
    depth[10:20] = 7.25
    depth[0, 0], depth[1, 1], depth[2, 2] = np.nan, np.inf, -2.0
    io.write_depth_exr(tmp_path / "d.exr", depth)
    assert io.depth_size(tmp_path / "d.exr") == (23, 37)
    out = io.read_depth(tmp_path / "d.exr")
    assert out.dtype == np.float32 and out.shape == (37, 23)
    assert out[0, 0] == out[1, 1] == out[2, 2] == 0.0
    mask = np.ones_like(depth, bool)
    mask[0, 0] = mask[1, 1] = mask[2, 2] = False
    np.testing.assert_array_equal(out[mask], depth[mask])  # float32 is stored exactly


def test_write_depth_exr_is_float32_zip_single_channel(tmp_path):
    depth = np.arange(12, dtype=np.float64).reshape(3, 4) + 0.5
    io.write_depth_exr(tmp_path / "d.exr", depth, channel="depth")
    with OpenEXR.File(str(tmp_path / "d.exr"), separate_channels=True) as exr:
        assert exr.header()["compression"] == OpenEXR.ZIP_COMPRESSION  # emptied on close
        pixels = {name: channel.pixels for name, channel in exr.channels().items()}
    assert list(pixels) == ["depth"] and pixels["depth"].dtype == np.float32
    np.testing.assert_array_equal(pixels["depth"], depth.astype(np.float32))
    np.testing.assert_array_equal(io.read_depth(tmp_path / "d.exr"), depth.astype(np.float32))


@pytest.mark.parametrize("blob", [EXR_ZIP_RGB, EXR_RLE_HALF], ids=["zip-float-rgb", "rle-half-y"])
def test_depth_exr_written_by_openexr(tmp_path, blob):
    path = tmp_path / "ref.exr"
    path.write_bytes(base64.b64decode(blob))
    assert io.depth_size(path) == (5, 6)
    out = io.read_depth(path)
    assert out.dtype == np.float32 and out.shape == (6, 5)
    np.testing.assert_array_equal(out, _fixture_depth())  # all values exact in half too


def test_depth_exr_piz(tmp_path):
    path = tmp_path / "piz.exr"
    path.write_bytes(base64.b64decode(EXR_PIZ))
    assert io.depth_size(path) == (5, 6)
    np.testing.assert_array_equal(
        io.read_depth(path), np.arange(30, dtype=np.float32).reshape(6, 5) * 0.5 + 1
    )


def test_depth_exr_no_depth_channel(tmp_path):
    path = tmp_path / "uv.exr"
    planes = {"U": np.ones((2, 3), np.float32), "V": np.zeros((2, 3), np.float32)}
    OpenEXR.File({"type": OpenEXR.scanlineimage}, planes).write(str(path))
    for fn in (io.read_depth, io.depth_size):
        with pytest.raises(UserError, match="no depth channel") as err:
            fn(path)
        assert str(path) in str(err.value)


@pytest.mark.parametrize("content", [b"", b"not an exr file", b"v/1\x01\x02\x00\x00\x00"])
def test_depth_exr_corrupt(tmp_path, content):
    path = tmp_path / "bad.exr"
    path.write_bytes(content)
    for fn in (io.read_depth, io.depth_size):
        with pytest.raises(UserError, match="cannot read depth") as err:
            fn(path)
        assert str(path) in str(err.value)


def test_depth_exr_truncated_pixels(tmp_path):
    path = tmp_path / "cut.exr"
    good = base64.b64decode(EXR_ZIP_RGB)
    path.write_bytes(good[: len(good) - 40])  # header intact, pixel data cut
    assert io.depth_size(path) == (5, 6)
    with pytest.raises(UserError, match="cannot read depth") as err:
        io.read_depth(path)
    assert str(path) in str(err.value)


def test_depth_missing(tmp_path):
    with pytest.raises(UserError, match="file not found") as err:
        io.read_depth(tmp_path / "d.npy")
    assert "d.npy" in str(err.value)


# ------------------------------------------------------------------------------ atomic writes


def test_atomic_path_failure_leaves_nothing(tmp_path):
    target = tmp_path / "out.ply"
    with pytest.raises(RuntimeError, match="boom"):
        with io.atomic_path(target) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".ply"
            tmp.write_bytes(b"half a file")
            raise RuntimeError("boom")
    assert _dir_listing(tmp_path) == []


def test_atomic_overwrite_failure_keeps_old_file(tmp_path):
    io.write_json(tmp_path / "a.json", {"version": 1})
    with pytest.raises(TypeError):
        io.write_json(tmp_path / "a.json", {"bad": object()})
    assert io.read_json(tmp_path / "a.json") == {"version": 1}
    with pytest.raises(ValueError):
        io.write_image_png(tmp_path / "a.png", np.zeros((4, 4, 2), np.uint8))
    assert _dir_listing(tmp_path) == ["a.json"]


def test_atomic_writers_produce_only_their_file(tmp_path):
    io.write_image_png(tmp_path / "i.png", _noise_rgb(4, 5))
    io.write_depth_png16(tmp_path / "d.png", np.ones((4, 5)))
    io.write_mask_png(tmp_path / "m.png", np.eye(4, 5))
    io.write_npy(tmp_path / "a.npy", np.arange(6.0))
    io.write_depth_exr(tmp_path / "e.exr", np.ones((4, 5)))
    io.write_json(tmp_path / "j.json", {})
    assert _dir_listing(tmp_path) == ["a.npy", "d.png", "e.exr", "i.png", "j.json", "m.png"]
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.arange(6.0))


def test_write_into_missing_folder(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        io.write_npy(tmp_path / "no" / "a.npy", np.zeros(2))


def test_write_json_numpy_tensor_nan(tmp_path):
    obj = {"K": np.eye(3), "h": np.float32(1.5), "t": torch.tensor([1.0, 2.0]), "n": float("nan")}
    io.write_json(tmp_path / "a.json", obj)
    assert io.read_json(tmp_path / "a.json") == {
        "K": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "h": 1.5,
        "t": [1.0, 2.0],
        "n": None,
    }


def test_read_json_malformed(tmp_path):
    (tmp_path / "c.json").write_text('{"a": 1,\n "b": }')
    with pytest.raises(UserError, match="line 2") as err:
        io.read_json(tmp_path / "c.json")
    assert str(tmp_path / "c.json") in str(err.value)


# ------------------------------------------------------------------------------ checkpoints


def _state() -> dict[str, torch.Tensor]:
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    state = net.state_dict()
    state["tied"] = state["0.weight"]  # shares storage with another entry
    state["view"] = state["0.weight"][:, :1]  # non-contiguous
    return state


def test_save_load_weights_round_trip(tmp_path):
    state, config = _state(), {"model": "unet", "width": 16, "size": [64, 32]}
    path = io.save_weights(tmp_path / "seg", state, config)
    assert path == tmp_path / "seg.safetensors"
    assert _dir_listing(tmp_path) == ["seg.json", "seg.safetensors"]
    assert io.read_json(tmp_path / "seg.json") == config
    for name in ("seg", "seg.safetensors"):
        loaded, loaded_config = io.load_weights(tmp_path / name)
        assert loaded_config == config
        assert loaded.keys() == state.keys()
        for key, value in state.items():
            assert torch.equal(loaded[key], value), key
    # without the JSON, the config comes from the safetensors metadata
    (tmp_path / "seg.json").unlink()
    assert io.load_weights(tmp_path / "seg.safetensors")[1] == config


def test_load_weights_missing_and_corrupt(tmp_path):
    with pytest.raises(UserError, match="file not found") as err:
        io.load_weights(tmp_path / "none.safetensors")
    assert "none.safetensors" in str(err.value)
    (tmp_path / "bad.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(UserError, match="cannot read checkpoint") as err:
        io.load_weights(tmp_path / "bad.safetensors")
    assert str(tmp_path / "bad.safetensors") in str(err.value)
    io.save_weights(tmp_path / "ok", {"w": torch.ones(2)}, {"a": 1})
    data = (tmp_path / "ok.safetensors").read_bytes()
    (tmp_path / "ok.safetensors").write_bytes(data[:-4])  # truncated tensor data
    with pytest.raises(UserError, match="cannot read checkpoint"):
        io.load_weights(tmp_path / "ok")
    (tmp_path / "bad.ckpt").write_bytes(b"garbage")
    with pytest.raises(UserError, match="cannot read checkpoint") as err:
        io.load_weights(tmp_path / "bad.ckpt")
    assert str(tmp_path / "bad.ckpt") in str(err.value)


def test_load_torch_checkpoints_weights_only(tmp_path):
    state = {"a": torch.arange(4.0), "b": torch.ones(2, 2)}
    torch.save(state, tmp_path / "plain.pt")
    loaded, config = io.load_weights(tmp_path / "plain.pt")
    assert config == {} and torch.equal(loaded["a"], state["a"])
    torch.save({"state_dict": state, "hyper_parameters": {"lr": 1e-4}}, tmp_path / "l.ckpt")
    loaded, config = io.load_weights(tmp_path / "l.ckpt")
    assert config == {"lr": 1e-4} and torch.equal(loaded["b"], state["b"])
    # arbitrary pickled objects are refused (weights_only=True), with the file named
    torch.save({"state_dict": state, "obj": _Unsafe()}, tmp_path / "unsafe.ckpt")
    with pytest.raises(UserError, match="cannot read checkpoint") as err:
        io.load_weights(tmp_path / "unsafe.ckpt")
    assert "unsafe.ckpt" in str(err.value)


class _Unsafe:
    pass


def test_written_files_get_the_usual_permissions(tmp_path):
    import stat

    import torch

    old = os.umask(0o022)
    try:
        io.save_weights(tmp_path / "w.safetensors", {"a": torch.zeros(2)}, {"k": 1})
        io.write_json(tmp_path / "x.json", {"a": 1})
    finally:
        os.umask(old)
    for name in ["w.safetensors", "w.json", "x.json"]:
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name


def test_exr_and_checkpoints_load_on_first_use_and_stay_reachable_from_io():
    """Reading a photo needs neither OpenEXR nor the checkpoint code (start-up): they are
    imported when first used, and ``io.write_depth_exr`` / ``io.load_weights`` still work."""
    code = (
        "import sys\nfrom reflectdepth import io\n"
        "assert 'OpenEXR' not in sys.modules and 'reflectdepth.checkpoints' not in sys.modules\n"
        "from reflectdepth import checkpoints, exr\n"
        "assert io.load_weights is checkpoints.load_weights\n"
        "assert io.save_weights is checkpoints.save_weights\n"
        "assert io.write_depth_exr is exr.write_depth_exr\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    with pytest.raises(AttributeError, match="no attribute 'read_weights'"):
        io.read_weights  # noqa: B018
