"""The torch-free predictor (reflectdepth.lean): each NumPy step against its torch original,
whole predictions against the torch Predictor, the ONNX cache, and a predict run that never
imports torch."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from reflectdepth import geometry, intrinsics, lean
from reflectdepth.cli import main
from reflectdepth.data.synth import render_scene
from reflectdepth.errors import UserError
from reflectdepth.predictor import Predictor


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(lean.CACHE_ENV, str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def scene():
    return render_scene(3, 128, 64)


def test_intrinsics_helpers_equal_geometry():
    K = np.array([[70.0, 0.3, 61.2], [0.0, 68.0, 30.7], [0.0, 0.0, 1.0]])
    K_t = torch.as_tensor(K)[None]
    want = geometry.default_intrinsics(96, 48, dtype=torch.float64)[0].numpy()
    assert np.array_equal(intrinsics.default_intrinsics(96, 48), want)
    np.testing.assert_allclose(
        intrinsics.scale_K(K, 0.5, 0.25),
        geometry.scale_intrinsics(K_t, 0.5, 0.25)[0].numpy(),
        rtol=0, atol=1e-12,
    )  # fmt: skip
    depth = np.random.default_rng(0).uniform(1, 9, (48, 96))
    points = geometry.backproject(torch.from_numpy(depth)[None, None], K_t)[0].numpy()
    assert np.array_equal(intrinsics.pixel_rays(K, 48, 96) * depth, points)


def test_resizes_flip_and_plane_depth_equal_torch():
    rng = np.random.default_rng(1)
    x = rng.random((3, 64, 128), dtype=np.float32)
    x_t = torch.from_numpy(x)[None]
    want = F.interpolate(x_t, size=(32, 64), mode="bilinear", align_corners=False, antialias=True)
    np.testing.assert_allclose(lean.resize_antialiased(x, 64, 32), want[0].numpy(), atol=2e-6)
    small = rng.random((32, 64), dtype=np.float32)
    up = F.interpolate(torch.from_numpy(small)[None, None], size=(64, 128), mode="bilinear",
                       align_corners=False)  # fmt: skip
    np.testing.assert_allclose(lean.resize_bilinear(small, 128, 64), up[0, 0].numpy(), atol=2e-6)
    for cy in (31.5, 29.0):  # the centre row (an exact flip) and off-centre (sampled)
        K = np.array([[60.0, 0, 63.5], [0, 60.0, cy], [0, 0, 1]], np.float32)
        want = geometry.flip_vertical(x_t, torch.from_numpy(K)[None])[0].numpy()
        np.testing.assert_allclose(lean.flip_vertical(x, K), want, atol=1e-5)
    n = np.array([0.02, 0.99, 0.13], np.float32)
    n /= np.linalg.norm(n)
    K = np.array([[60.0, 0, 63.5], [0, 60.0, 31.5], [0, 0, 1]], np.float32)
    want = geometry.plane_depth(torch.from_numpy(n)[None], torch.tensor([1.5]),
                                torch.from_numpy(K)[None], 64, 128)[0, 0].numpy()  # fmt: skip
    np.testing.assert_allclose(lean.plane_depth(n, 1.5, K, 64, 128), want, rtol=1e-6)
    assert (lean.plane_depth(n, 1.5, K, 64, 128)[:10] == 0).all()  # above the horizon


@pytest.mark.parametrize(
    ("options", "user_mask", "given"),
    [({}, False, False),
     ({"plane": "reflection", "level": "stereo", "fuse": "stereo"}, True, False),
     ({"plane": "reflection", "level": "photometric"}, True, False),
     ({"level": "stereo", "fuse": "stereo"}, True, True),
     ({"level": "stereo", "fuse": "stereo", "depth_slope": 0.6}, True, True),
     ({"tta": "none"}, False, False),
     ({"level": "stereo", "fuse": "stereo", "shoreline": "on"}, True, False),
     ({"plane": "reflection", "level": "stereo", "fuse": "stereo", "shoreline": "off"},
      True, False),
     ({"plane": "reflection", "level": "stereo", "fuse": "stereo", "mask_fill": "reflection"},
      False, False)],
)  # fmt: skip
def test_lean_predictions_equal_the_torch_predictor(
    tiny_model, cache, scene, options, user_mask, given
):
    kwargs = {"K": scene.K, "mask": scene.mask if user_mask else None}
    if given:
        kwargs["plane_normal"] = scene.plane_normal
    want = Predictor.from_weights(tiny_model, **options).predict(scene.rgb, **kwargs)
    got = lean.LeanPredictor.from_weights(tiny_model, **options).predict(scene.rgb, **kwargs)
    for key in ("plane_source", "level_source", "unit", "network_size", "plane_checks"):
        assert getattr(got, key) == getattr(want, key), key
    np.testing.assert_allclose(got.water_prob, want.water_prob, atol=1e-4)
    same = got.mask == want.mask
    assert same.mean() > 0.999
    np.testing.assert_allclose(got.normal, want.normal, atol=1e-5)
    np.testing.assert_allclose(got.depth[same], want.depth[same], rtol=1e-4, atol=1e-5)
    assert abs(got.distance - want.distance) < 1e-5 and got.fused_pixels == want.fused_pixels
    assert got.mask_filled == want.mask_filled
    assert got.to_json().keys() == want.to_json().keys()


def test_cache_exports_once_per_weights_version(tiny_model, cache, monkeypatch):
    first = lean.onnx_folder(lean.weights_paths(tiny_model))
    manifest = json.loads((first / "onnx.json").read_text())
    assert manifest["bundle"]["input_size"] == [64, 32]
    assert set(manifest["networks"]) == {"segmentation", "depth", "pose"}

    def no_export(*args, **kwargs):
        raise AssertionError("exported again")

    monkeypatch.setattr("reflectdepth.export.export_onnx", no_export)
    assert lean.onnx_folder(lean.weights_paths(tiny_model)) == first
    stat = os.stat(tiny_model)
    os.utime(tiny_model, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # new weights
    with pytest.raises(AssertionError, match="exported again"):
        lean.onnx_folder(lean.weights_paths(tiny_model))
    assert [p.name for p in cache.joinpath("onnx").iterdir()] == [first.name]  # no debris
    image = np.random.default_rng(3).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    cold = lean.LeanPredictor(first).predict(image)  # writes the optimised graphs
    assert len(list(first.glob("*.optimized.onnx"))) == 3
    warm = lean.LeanPredictor(first).predict(image)  # loads them
    assert np.array_equal(cold.depth, warm.depth) and np.array_equal(cold.normal, warm.normal)
    with pytest.raises(UserError, match="refine"):
        lean.LeanPredictor(first).predict(image, refine_steps=2)
    # the options are checked as the torch Predictor checks them (predict_options)
    with pytest.raises(UserError, match="level must be one of network, photometric, stereo"):
        lean.LeanPredictor(first, level="sweep")
    with pytest.raises(UserError, match=r"threshold must be in \(0, 1\)"):
        lean.LeanPredictor(first, threshold=1.0)


def test_predict_runtime_onnx_runs_without_torch(tiny_model, cache, scene, tmp_path):
    from reflectdepth import io

    io.write_image_png(tmp_path / "lake.png", scene.rgb)
    lean.onnx_folder(lean.weights_paths(tiny_model))  # the one export (with torch)
    code = (
        "import sys\n"
        "from reflectdepth.cli import main\n"
        f"code = main(['predict', {str(tmp_path / 'lake.png')!r}, '--out', "
        f"{str(tmp_path / 'out')!r}, '--weights', {str(tiny_model)!r}, '--runtime', 'onnx'])\n"
        "assert code == 0, code\n"
        "code = main(['predict', "
        f"{str(tmp_path / 'lake.png')!r}, '--out', {str(tmp_path / 'swept')!r}, "
        f"'--weights', {str(tiny_model)!r}, '--runtime', 'onnx', '--level', 'photometric'])\n"
        "assert code == 0, code\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib was imported'\n"
    )
    env = {**os.environ, lean.CACHE_ENV: str(cache)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
    record = json.loads((tmp_path / "out" / "lake.json").read_text())
    assert record["model"]["runtime"] == "onnx" and (tmp_path / "out" / "lake.ply").is_file()
    swept = json.loads((tmp_path / "swept" / "lake.json").read_text())  # the NumPy sweep
    assert swept["depth_level"] == "photometric" and swept["depth_level_factor"] > 0
    # with --refine the torch predictor runs the onnx graphs and refines in torch
    args = ["predict", str(tmp_path / "lake.png"), "--out", str(tmp_path / "refined"), "--weights",
            str(tiny_model), "--runtime", "onnx", "--refine", "1", "--no-progress"]  # fmt: skip
    assert main(args) == 0
