"""CLI: help for every command, predict outputs and bad inputs, demo, training wiring."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from reflectdepth import io
from reflectdepth.cli import build_parser, main
from reflectdepth.errors import UserError
from reflectdepth.pointcloud import read_ply

COMMANDS = ["synth", "train-seg", "train-depth", "predict", "evaluate", "bench", "demo", "export"]


def test_top_level_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_console_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "reflectdepth", "--version"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    assert "reflectdepth" in proc.stdout


def test_parser_rejects_bad_size():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["synth", "x", "--num", "1", "--size", "12by4"])


def test_synth_generator_version_reaches_the_dataset(tmp_path):
    from reflectdepth.data.synth import render_scene, scene_seed

    assert (
        main(
            [
                "synth",
                str(tmp_path / "v2"),
                "--num",
                "2",
                "--size",
                "64x32",
                "--generator",
                "2",
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    marker = json.loads((tmp_path / "v2" / "synth.json").read_text())
    assert marker["generator_version"] == 2 and marker["complete"]
    rgb = np.asarray(Image.open(tmp_path / "v2" / "rgb" / "scene_000001.png"))
    assert np.array_equal(rgb, render_scene(scene_seed(0, 1), 64, 32, generator=2).rgb)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["synth", "x", "--num", "1", "--generator", "3"])


# ------------------------------------------------------------------------------ predict

W, H = 96, 64
SUFFIXES = ["_depth.npy", "_depth.png", "_mask.png", ".ply", ".json", "_figure.png"]


@pytest.fixture(scope="module")
def weights(tiny_model):
    return tiny_model


def photo(path, mode="RGB", size=(W, H), exif=None, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    rgb[size[1] // 2 :] = (rgb[: size[1] // 2][::-1] * 0.6).astype(np.uint8)
    if mode == "I;16":
        im = Image.fromarray(rgb[..., 0].astype(np.uint16) * 257)
    else:
        im = Image.fromarray(rgb).convert(mode)
    im.save(path, **({"exif": exif.tobytes()} if exif is not None else {}))
    return path


def predict(weights, *args):
    return main(["predict", *map(str, args), "--weights", str(weights), "--no-progress"])


def test_predict_writes_every_output(weights, tmp_path, capsys):
    image = photo(tmp_path / "lake.png")
    out = tmp_path / "out"
    assert predict(weights, image, "--out", out) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(f"lake{s}" for s in SUFFIXES)
    depth = np.load(out / "lake_depth.npy")
    assert depth.shape == (H, W) and depth.dtype == np.float32
    cloud = read_ply(out / "lake.ply")
    assert len(cloud["points"]) == int((depth > 0).sum())
    record = json.loads((out / "lake.json").read_text())
    assert abs(np.linalg.norm(record["plane"]["normal"]) - 1.0) < 1e-6
    assert record["image_size"] == [W, H] and record["unit"] == "relative"
    assert record["weights"] == [str(weights)]
    assert record["intrinsics_source"].startswith("default")
    np.testing.assert_allclose(record["K"][0][0], 0.58 * W)
    assert io.read_mask(out / "lake_mask.png").shape == (H, W)
    with Image.open(out / "lake_depth.png") as im:
        assert im.size[1] == H and im.size[0] > W  # the colour bar sits on the right


def test_predict_mask_override_camera_height_and_stride(weights, tmp_path):
    image = photo(tmp_path / "lake.png")
    mask = np.zeros((H, W), bool)
    mask[H // 2 :] = True
    io.write_mask_png(tmp_path / "m.png", mask)
    rel, metric = tmp_path / "rel", tmp_path / "metric"
    assert predict(weights, image, "--out", rel, "--mask", tmp_path / "m.png") == 0
    assert (
        predict(
            weights,
            image,
            "--out",
            metric,
            "--mask",
            tmp_path / "m.png",
            "--camera-height",
            3.0,
            "--ply-stride",
            2,
        )  # fmt: skip
        == 0
    )
    np.testing.assert_array_equal(io.read_mask(rel / "lake_mask.png"), mask)
    masks = tmp_path / "masks"
    masks.mkdir()
    io.write_mask_png(masks / "lake.png", ~mask)  # a folder of masks, by image name
    assert predict(weights, image, "--out", tmp_path / "by_name", "--mask", masks) == 0
    np.testing.assert_array_equal(io.read_mask(tmp_path / "by_name" / "lake_mask.png"), ~mask)
    r = json.loads((rel / "lake.json").read_text())
    m = json.loads((metric / "lake.json").read_text())
    assert r["mask_source"] == "user" and r["water_fraction"] == pytest.approx(0.5)
    assert m["unit"] == "m" and m["camera_height"] == 3.0
    assert m["scale"] == pytest.approx(3.0 / r["plane"]["distance"])
    assert m["plane"]["distance"] == pytest.approx(3.0)
    d_rel, d_m = np.load(rel / "lake_depth.npy"), np.load(metric / "lake_depth.npy")
    np.testing.assert_allclose(d_m, d_rel * m["scale"], rtol=1e-5)
    assert len(read_ply(metric / "lake.ply")["points"]) == int((d_m[::2, ::2] > 0).sum())


def test_predict_intrinsics_from_fov_json_and_exif(weights, tmp_path):
    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = 28
    image = photo(tmp_path / "cam.jpg", exif=exif)
    K = [[70.0, 0.0, 47.0], [0.0, 71.0, 30.0], [0.0, 0.0, 1.0]]
    (tmp_path / "k.json").write_text(json.dumps({"K": K}))
    runs = {"exif": [], "fov": ["--fov", 90], "json": ["--intrinsics", tmp_path / "k.json"]}
    for name, extra in runs.items():
        assert predict(weights, image, "--out", tmp_path / name, *extra) == 0
    fx = {n: json.loads((tmp_path / n / "cam.json").read_text())["K"] for n in runs}
    assert fx["exif"][0][0] == pytest.approx(28 / 36 * W)
    assert fx["fov"][0][0] == pytest.approx(W / 2)
    np.testing.assert_allclose(fx["json"], K)


@pytest.mark.parametrize("mode", ["L", "RGBA", "I;16", "P"])
def test_predict_accepts_gray_rgba_16_bit_and_palette(weights, tmp_path, mode):
    image = photo(tmp_path / "x.png", mode=mode)
    assert predict(weights, image, "--out", tmp_path / "out") == 0
    assert np.load(tmp_path / "out" / "x_depth.npy").shape == (H, W)


def _bad_cases(tmp_path, weights):
    good = photo(tmp_path / "good.png")
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(good.read_bytes()[:200])  # truncated PNG
    text = tmp_path / "notes.txt"
    text.write_text("not an image")
    fake = tmp_path / "fake.png"
    fake.write_text("not a png either")
    io.write_mask_png(tmp_path / "small_mask.png", np.zeros((10, 10), bool))
    tiny = photo(tmp_path / "tiny.png", size=(24, 20))
    bad_ckpt = tmp_path / "broken.safetensors"
    bad_ckpt.write_bytes(b"\x00" * 64)
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "k.json").write_text("{not json")
    return {
        "missing": ([tmp_path / "missing.png"], [], "missing.png"),
        "corrupt": ([corrupt], [], "corrupt.png"),
        "non-image": ([text], [], "notes.txt"),
        "fake-png": ([fake], [], "fake.png"),
        "mask-size": ([good, "--mask", tmp_path / "small_mask.png"], [], "small_mask.png"),
        "too-small": ([tiny], [], "too small"),
        "checkpoint": ([good], ["--weights", bad_ckpt], "broken.safetensors"),
        "empty-folder": ([empty], [], "no images"),
        "bad-intrinsics": ([good, "--intrinsics", tmp_path / "k.json"], [], "k.json"),
        "bad-height": ([good, "--camera-height", -2], [], "--camera-height"),
        "corrupt-mask": ([tmp_path, "--mask", corrupt], [], "corrupt.png"),
    }


@pytest.mark.parametrize(
    "case",
    ["missing", "corrupt", "non-image", "fake-png", "mask-size", "too-small", "checkpoint",
     "empty-folder", "bad-intrinsics", "bad-height", "corrupt-mask"],
)  # fmt: skip
def test_predict_bad_input_is_one_line_and_writes_nothing(weights, tmp_path, capsys, case):
    args, extra, needle = _bad_cases(tmp_path, weights)[case]
    out = tmp_path / "out"
    argv = ["predict", *map(str, args), "--out", str(out), "--no-progress"]
    weights_args = [str(a) for a in extra] if extra else ["--weights", str(weights)]
    code = main(argv + weights_args)
    err = capsys.readouterr().err
    assert code != 0
    assert len(err.strip().splitlines()) == 1, err
    assert needle in err and "Traceback" not in err
    assert not out.exists() or list(out.iterdir()) == []


def test_bad_input_in_a_real_process_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "reflectdepth", "predict", str(tmp_path / "no.png"), "--out",
         str(tmp_path / "out")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f"reflectdepth predict: error: {tmp_path / 'no.png'}: file not found"
    ]
    assert not (tmp_path / "out").exists()


def test_predict_folder_skips_a_corrupt_file_and_fails_at_the_end(weights, tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    photo(folder / "a.png")
    photo(folder / "c.png", seed=1)
    (folder / "b.png").write_bytes(b"\x89PNG garbage")
    out = tmp_path / "out"
    code = predict(weights, folder, "--out", out)
    err = capsys.readouterr().err
    assert code == 1
    assert "b.png" in err and "2 of 3" not in err and "1 of 3" in err
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f"a{s}" for s in SUFFIXES] + [f"c{s}" for s in SUFFIXES])


def test_predict_outputs_picks_the_files_and_keeps_their_contents(weights, tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    photo(folder / "a.png")
    photo(folder / "b.png", seed=1)
    full, lean = tmp_path / "full", tmp_path / "lean"
    assert predict(weights, folder, "--out", full) == 0
    assert predict(weights, folder, "--out", lean, "--outputs", "json, depth") == 0
    names = sorted(p.name for p in lean.iterdir())
    assert names == ["a.json", "a_depth.npy", "b.json", "b_depth.npy"]
    for stem in "ab":  # the same photo gives the same files whatever else is written
        depth = np.load(lean / f"{stem}_depth.npy")
        assert np.array_equal(np.load(full / f"{stem}_depth.npy"), depth)
        record = json.loads((lean / f"{stem}.json").read_text())
        assert record["outputs"] == {"depth_npy": f"{stem}_depth.npy", "json": f"{stem}.json"}
        full_record = json.loads((full / f"{stem}.json").read_text())
        assert full_record["plane"] == record["plane"]
    assert predict(weights, folder, "--out", tmp_path / "bad", "--outputs", "depth,video") != 0
    err = capsys.readouterr().err
    assert "unknown video" in err and not (tmp_path / "bad").exists()
    assert predict(weights, folder, "--out", tmp_path / "none", "--outputs", ",") != 0
    assert "nothing chosen" in capsys.readouterr().err


def test_predict_refine_runs(weights, tmp_path):
    image = photo(tmp_path / "lake.png")
    assert predict(weights, image, "--out", tmp_path / "o", "--refine", 2) == 0
    assert json.loads((tmp_path / "o" / "lake.json").read_text())["refine_steps"] == 2


def test_predict_shoreline_option_reaches_the_predictor(weights, tmp_path):
    image = photo(tmp_path / "lake.png")
    mask = np.zeros((H, W), bool)
    mask[2 * H // 3 :] = True  # a waterline across the photo, well below the horizon
    io.write_mask_png(tmp_path / "m.png", mask)
    args = ["--plane", "network", "--level", "stereo", "--mask", tmp_path / "m.png"]
    assert predict(weights, image, "--out", tmp_path / "on", *args) == 0
    assert predict(weights, image, "--out", tmp_path / "off", *args, "--shoreline", "off") == 0
    on = json.loads((tmp_path / "on" / "lake.json").read_text())
    off = json.loads((tmp_path / "off" / "lake.json").read_text())
    assert (on["model"]["shoreline"], off["model"]["shoreline"]) == ("on", "off")
    assert (on["depth_level"], off["depth_level"]) == ("shoreline", "photometric")


def test_predict_precision_bf16_is_close_to_fp32_and_fp16_needs_cuda(weights, tmp_path, capsys):
    from reflectdepth.pipeline import resolve_precision

    image = photo(tmp_path / "lake.png")
    assert predict(weights, image, "--out", tmp_path / "a", "--precision", "fp32") == 0
    assert predict(weights, image, "--out", tmp_path / "b", "--precision", "bf16") == 0
    a, b = np.load(tmp_path / "a" / "lake_depth.npy"), np.load(tmp_path / "b" / "lake_depth.npy")
    assert a.shape == b.shape and not np.array_equal(a, b)  # bf16 really ran
    assert float(np.median(np.abs(a - b) / a)) < 0.05
    # the default is "auto": bf16 on CPUs with native bf16, else fp32; NAME.json says which
    assert predict(weights, image, "--out", tmp_path / "d") == 0
    used = json.loads((tmp_path / "d" / "lake.json").read_text())["model"]["precision"]
    assert used == resolve_precision("auto", "cpu")
    d = np.load(tmp_path / "d" / "lake_depth.npy")
    assert np.array_equal(d, b if used == "bf16" else a)
    capsys.readouterr()
    assert predict(weights, image, "--out", tmp_path / "c", "--precision", "fp16") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fp16 on CUDA only" in err[0]
    assert not (tmp_path / "c").exists()


def test_no_shipped_model_is_a_clear_error(monkeypatch, tmp_path, capsys):
    import reflectdepth.predict_options as predict_options
    import reflectdepth.predictor as predictor

    for module in (predictor, predict_options):  # the torch and the onnx predictor's lookup
        monkeypatch.setattr(module, "default_weights_path", lambda: tmp_path / "none.safetensors")
    image = photo(tmp_path / "lake.png")
    for argv in (
        ["predict", str(image), "--out", str(tmp_path / "o")],
        ["evaluate", "--data", str(tmp_path)],
    ):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "no shipped default model" in err and "--weights" in err
    assert not (tmp_path / "o").exists()


def test_demo_without_a_shipped_model_says_so_and_writes_scenes(monkeypatch, tmp_path, capsys):
    import reflectdepth.predictor as predictor

    monkeypatch.setattr(predictor, "default_weights_path", lambda: tmp_path / "none.safetensors")
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--num", "2", "--size", "64x32", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "no default model ships yet, so no model ran" in err
    assert len(list((out / "data" / "rgb").iterdir())) == 2
    assert len(list((out / "figures").glob("*_gt_figure.png"))) == 2
    assert not (out / "predictions").exists()
    # an explicit --weights that does not exist is still an error
    assert main(["demo", "--out", str(out), "--weights", str(tmp_path / "x.safetensors")]) == 1


# ------------------------------------------------------------------------------ demo, training


def test_demo_writes_predictions_and_metrics(weights, tmp_path):
    from helpers import write_dataset

    from reflectdepth.demo import run_demo

    def generate(out, num, size, seed, progress, test_fraction):
        write_dataset(out, num=num)

    done = run_demo(tmp_path / "demo", num=2, weights=weights, generate=generate)
    names = sorted(p.name for p in done["predictions"].iterdir())
    assert names == sorted(f"s{i:02d}{s}" for i in range(2) for s in SUFFIXES)
    metrics = json.loads(done["metrics"].read_text())
    assert {"entire", "non_reflective", "water", "segmentation", "metric_scale"} <= set(metrics)
    assert json.loads((done["predictions"] / "s00.json").read_text())["unit"] == "m"
    # a second run into the same folder replaces the first; a foreign folder is refused
    run_demo(tmp_path / "demo", num=1, weights=weights, generate=generate)
    assert len(list(done["predictions"].iterdir())) == len(SUFFIXES)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("keep me")
    with pytest.raises(UserError, match="not empty"):
        run_demo(tmp_path / "mine", num=1, weights=weights, generate=generate)


def test_train_commands_map_flags_to_overrides(monkeypatch, tmp_path, capsys):
    import reflectdepth.training as training

    calls = {}

    def fake(kind):
        def run(data, out, config, overrides, resume):
            calls[kind] = (data, out, config, list(overrides), resume)
            return tmp_path / "best.ckpt"

        return run

    monkeypatch.setattr(training, "train_depth", fake("depth"), raising=False)
    monkeypatch.setattr(training, "train_segmentation", fake("seg"), raising=False)
    argv = [
        "train-depth", "--data", "D", "--out", "R", "--loss", "ssim+l1", "--kernel", "7",
        "--gaussian", "--pose", "free", "--supervision", "gt", "max_steps=3",
    ]  # fmt: skip
    assert main(argv) == 0
    data, out, config, overrides, resume = calls["depth"]
    assert (data, out, config, resume) == ("D", "R", None, False)
    assert overrides == [
        "max_steps=3", "loss=ssim+l1", "kernel=7", "pose=free", "supervision=gt", "gaussian=true"
    ]  # fmt: skip
    assert main(["train-seg", "--data", "D", "--out", "R", "--config", "c.yaml", "--resume"]) == 0
    assert calls["seg"] == ("D", "R", "c.yaml", [], True)
