"""Video in and out for ``predict`` (reflectdepth.video, video_io) and the temporal plane
filter (reflectdepth.temporal)."""

import json
import math

import numpy as np
import pytest

from reflectdepth import cli, temporal, video, video_io  # video_io first: FFmpeg's log level
from reflectdepth.cli import main
from reflectdepth.prediction import Prediction
from reflectdepth.temporal import PlaneFilter, angle_deg, apply_filter, rotate

cv2 = pytest.importorskip("cv2")

W, H, FPS = 96, 64, 12.0


@pytest.fixture(scope="module")
def weights(tiny_model):
    return tiny_model


def frames(n, size=(W, H), seed=0):
    """``n`` RGB frames: a textured top half above its darkened reflection, drifting."""
    rng = np.random.default_rng(seed)
    w, h = size
    base = rng.integers(0, 256, (h, w + n, 3), dtype=np.uint8)
    out = []
    for i in range(n):
        rgb = base[:, i : i + w].copy()
        rgb[h - h // 2 :] = (rgb[: h // 2][::-1] * 0.6).astype(np.uint8)
        out.append(rgb)
    return out


def write_clip(path, n=12, size=(W, H), fps=FPS, fourcc="mp4v"):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    for rgb in frames(n, size):
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def probe(path):
    """(frames decoded, fps, (W, H)) of a video file."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    fps, n, size = cap.get(cv2.CAP_PROP_FPS), 0, None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n, size = n + 1, (frame.shape[1], frame.shape[0])
    cap.release()
    return n, fps, size


def lines(path):
    return [json.loads(t) for t in path.read_text().splitlines()]


def predict(weights, *args):
    return main(["predict", *map(str, args), "--weights", str(weights), "--no-progress"])


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_clip(tmp_path_factory.mktemp("clips") / "clip.mp4")


def test_predict_video_writes_the_depth_video_and_one_line_per_frame(weights, clip, tmp_path):
    out = tmp_path / "out"
    assert predict(weights, clip, "--out", out) == 0
    assert sorted(p.name for p in out.iterdir()) == ["clip.jsonl", "clip_depth.mp4"]
    assert probe(out / "clip_depth.mp4") == (12, FPS, (W, H))
    records = lines(out / "clip.jsonl")
    assert [r["frame"] for r in records] == list(range(12))
    assert records[3]["time_s"] == pytest.approx(3 / FPS)
    first = records[0]
    np.testing.assert_allclose(first["K"][0][0], 0.58 * W)
    assert first["intrinsics_source"].startswith("default")
    assert abs(np.linalg.norm(first["plane"]["normal"]) - 1) < 1e-6
    assert {"normal_source", "checks"} <= set(first["plane"]) and "convention" not in first["plane"]
    assert first["unit"] == "relative" and first["scale"] == 1.0
    assert first["temporal_filter"]["mode"] == temporal.DEFAULT_TEMPORAL_FILTER
    assert first["temporal_filter"]["reset"] and not records[1]["temporal_filter"]["reset"]
    lo, hi = first["colour_range"]
    assert 0 < lo < hi and all("resized_from" not in r for r in records)


def test_every_max_frames_and_outputs(weights, clip, tmp_path):
    out = tmp_path / "every"
    assert predict(weights, clip, "--out", out, "--every", 5) == 0
    assert [r["frame"] for r in lines(out / "clip.jsonl")] == [0, 5, 10]
    assert probe(out / "clip_depth.mp4") == (3, FPS / 5, (W, H))
    capped = tmp_path / "capped"
    argv = ["--out", capped, "--every", 2, "--max-frames", 4, "--outputs", "mask,depth"]
    assert predict(weights, clip, *argv, "--temporal-filter", "none") == 0
    assert sorted(p.name for p in capped.iterdir()) == ["clip_frames", "clip_mask.mp4"]
    names = sorted(p.name for p in (capped / "clip_frames").iterdir())
    assert names == [f"{i:06d}_depth.npy" for i in (0, 2, 4, 6)]
    assert np.load(capped / "clip_frames" / names[0]).shape == (H, W)
    assert probe(capped / "clip_mask.mp4")[0] == 4


def test_the_filter_changes_only_the_water_and_says_so(weights, clip, tmp_path):
    off, on = tmp_path / "off", tmp_path / "on"
    common = ["--outputs", "depth,json", "--max-frames", 4]
    assert predict(weights, clip, "--out", off, *common, "--temporal-filter", "none") == 0
    assert predict(weights, clip, "--out", on, *common, "--temporal-filter", "plane") == 0
    for a, b in zip(lines(off / "clip.jsonl"), lines(on / "clip.jsonl"), strict=True):
        assert "temporal_filter" not in a
        np.testing.assert_allclose(b["temporal_filter"]["frame_normal"], a["plane"]["normal"])
        d_off = np.load(off / "clip_frames" / f"{a['frame']:06d}_depth.npy")
        d_on = np.load(on / "clip_frames" / f"{a['frame']:06d}_depth.npy")
        if b["temporal_filter"]["reset"]:  # the first frame: the filter is the frame's plane
            np.testing.assert_allclose(d_on, d_off, rtol=1e-5)


def _unknown_codec(path):
    good = write_clip(path.with_name("mjpg.avi"), n=3, fourcc="MJPG").read_bytes()
    path.write_bytes(good.replace(b"MJPG", b"QQQQ").replace(b"mjpg", b"qqqq"))
    return path


def _written(path, data):
    path.write_bytes(data)
    return path


BAD = {
    "missing": (lambda p: p / "nothing.mp4", "file not found"),
    "empty": (lambda p: _written(p / "empty.mp4", b""), "empty file"),
    "corrupt": (
        lambda p: _written(p / "cut.mp4", write_clip(p / "whole.mp4").read_bytes()[:400]),
        "cannot open this video",
    ),
    "not-a-video": (lambda p: _written(p / "notes.mov", b"hello"), "cannot open"),
    "unknown-codec": (lambda p: _unknown_codec(p / "odd.avi"), "cannot open"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_video_is_one_line_and_leaves_nothing(weights, tmp_path, capfd, case):
    make, needle = BAD[case]
    path = make(tmp_path)
    capfd.readouterr()
    out = tmp_path / "out"
    assert predict(weights, path, "--out", out) == 1
    err = capfd.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert needle in err and str(path) in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [(["--every", 0], "--every must be >= 1"), (["--max-frames", 0], "--max-frames"),
     (["--filter-time", -1], "--filter-time"), (["--mask", "."], "one mask file")],
)  # fmt: skip
def test_bad_video_options_are_one_line(weights, clip, tmp_path, capsys, args, needle):
    assert predict(weights, clip, "--out", tmp_path / "out", *args) == 1
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_video_options_and_mixed_inputs_are_refused_for_photos(weights, clip, tmp_path, capsys):
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), frames(1)[0])
    assert predict(weights, photo, "--out", tmp_path / "o", "--every", 2) == 1
    assert "--every is for videos" in capsys.readouterr().err
    assert predict(weights, photo, clip, "--out", tmp_path / "o") == 1
    assert "separate predict commands" in capsys.readouterr().err


class FakeCapture:
    """A cv2.VideoCapture stand-in that delivers the given BGR frames."""

    def __init__(self, images, opened=True):
        self.images, self.opened = list(images), opened

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return self.opened

    def read(self):
        return (True, self.images.pop(0)) if self.images else (False, None)

    def grab(self):
        return bool(self.images) and self.images.pop(0) is not None

    def get(self, prop):
        return FPS if prop == cv2.CAP_PROP_FPS else 0.0

    def release(self):
        pass


def test_a_frame_of_another_size_is_resized_and_noted(weights, clip, tmp_path, monkeypatch):
    sizes = [(W, H), (W, H), (128, 80), (W, H)]
    images = [frames(1, s)[0] for s in sizes]
    monkeypatch.setattr(video_io, "_open_capture", lambda path: FakeCapture(images))
    out = tmp_path / "out"
    assert predict(weights, clip, "--out", out, "--outputs", "png,json,depth") == 0
    records = lines(out / "clip.jsonl")
    assert [r.get("resized_from") for r in records] == [None, None, [128, 80], None]
    assert all(r["K"] == records[0]["K"] for r in records)
    assert np.load(out / "clip_frames" / "000002_depth.npy").shape == (H, W)
    assert probe(out / "clip_depth.mp4") == (4, FPS, (W, H))


def test_no_first_frame_is_an_unreadable_stream(weights, clip, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(video_io, "_open_capture", lambda path: FakeCapture([]))
    assert predict(weights, clip, "--out", tmp_path / "out") == 1
    assert "no frame could be decoded" in capsys.readouterr().err


def test_a_failure_mid_video_leaves_nothing_and_keeps_earlier_outputs(
    weights, clip, tmp_path, monkeypatch
):
    out = tmp_path / "out"
    assert predict(weights, clip, "--out", out, "--max-frames", 2) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    calls = {"n": 0}
    real = video.apply_filter

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise video.UserError("boom")
        return real(*args, **kwargs)

    monkeypatch.setattr(video, "apply_filter", failing)
    assert predict(weights, clip, "--out", out, "--outputs", "all") == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no staging folder left


def test_a_real_mjpeg_stream_of_two_frame_sizes_reads_at_the_first(weights, tmp_path):
    parts = [cv2.imencode(".jpg", frames(1, s)[0])[1].tobytes()
             for s in [(W, H)] * 3 + [(128, 80)] * 3]  # fmt: skip
    path = tmp_path / "mixed.avi"
    path.write_bytes(b"".join(parts))
    reader = video_io.VideoReader(path)
    got = [reader.read() for _ in range(7)]
    reader.close()
    assert got[-1] is None and all(f.rgb.shape == (H, W, 3) for f in got[:-1])
    out = tmp_path / "out"
    assert predict(weights, path, "--out", out) == 0
    assert len(lines(out / "mixed.jsonl")) == 6


def test_odd_frame_sides_are_padded_to_even(tmp_path):
    writer = video_io.VideoWriter(tmp_path / "odd.mp4", FPS)
    for rgb in frames(3, (95, 63)):
        writer.write(rgb)
    writer.close()
    assert probe(tmp_path / "odd.mp4") == (3, FPS, (96, 64))


def test_cli_mirrors_the_filter_constants():
    assert cli.TEMPORAL_FILTERS == temporal.TEMPORAL_FILTERS
    assert cli.DEFAULT_TEMPORAL_FILTER == temporal.DEFAULT_TEMPORAL_FILTER
    assert cli.DEFAULT_FILTER_TIME == temporal.DEFAULT_FILTER_TIME


# --------------------------------------------------------------------------- the filter


def _tilted(deg_x, deg_z):
    n = rotate(np.array([0.0, 1.0, 0.0]), np.radians([deg_x, 0.0, 0.0]))
    return rotate(n, np.radians([0.0, 0.0, deg_z]))


@pytest.mark.parametrize("velocity", [False, True])
def test_the_filter_rejects_an_outlier_of_a_constant_plane(velocity):
    rng = np.random.default_rng(0)
    truth = _tilted(6.0, 1.0)
    filt = PlaneFilter(0.5, outlier_deg=2.0, velocity=velocity)
    errors, raw = [], []
    for i in range(36):
        noisy = rotate(truth, np.radians(rng.normal(0.0, 0.3, 3)))
        if i == 20:
            noisy = rotate(truth, np.radians([8.0, 0.0, 0.0]))  # one frame 8 degrees off
        step = filt.update(noisy, 1.0, 1 / FPS)
        raw.append(angle_deg(noisy, truth))
        errors.append(angle_deg(step.normal, truth))
        if i == 20:
            assert step.outlier and step.weight < 0.1
    assert max(errors[12:]) < 0.5 < max(raw[12:])  # after the growing-memory start
    assert np.mean(errors[12:]) < 0.6 * np.mean(raw[12:])


def test_a_bad_first_frame_does_not_capture_the_filter():
    truth = _tilted(6.0, 0.0)
    filt = PlaneFilter(0.25, outlier_deg=2.0)
    first = filt.update(_tilted(9.0, 1.0), 1.0, 1 / FPS)  # 3 degrees off
    steps = [filt.update(truth, 1.0, 1 / FPS) for _ in range(12)]
    assert first.reset and not any(s.reset or s.weight < 1 for s in steps[:3])
    assert angle_deg(steps[-1].normal, truth) < 0.2  # from 3.2 degrees


def test_the_filter_follows_a_turning_camera_and_restarts_after_a_jump():
    filt = PlaneFilter(0.5, outlier_deg=2.0, reset_after=0.5)
    rate = 2.0  # degrees per second about the optical axis
    for i in range(48):
        step = filt.update(_tilted(6.0, rate * i / FPS), 1.0, 1 / FPS)
    assert angle_deg(step.normal, _tilted(6.0, rate * 47 / FPS)) < 0.1  # no lag
    jumped = _tilted(12.0, 0.0)
    steps = [filt.update(jumped, 1.0, 1 / FPS) for _ in range(8)]
    assert any(s.reset for s in steps) and angle_deg(steps[-1].normal, jumped) < 0.01


def test_the_distance_and_level_filters_in_log_space():
    filt = PlaneFilter(0.5, level=True)
    n = np.array([0.0, 1.0, 0.0])
    for level in [1.0] * 20 + [4.0, 1.0]:
        step = filt.update(n, 2.0, 1 / FPS, level)
    assert step.distance == pytest.approx(2.0)
    assert 1.0 < step.level_factor < 1.05  # the 4x frame counted at a small weight
    for _ in range(int(FPS) + 2):  # a lasting change: the level filter restarts after 1 s
        step = filt.update(n, 2.0, 1 / FPS, 2.0)
    assert step.level_factor == pytest.approx(2.0) and step.distance == pytest.approx(2.0)
    with pytest.raises(video.UserError, match="time constant"):
        PlaneFilter(0.0)


def _prediction(normal, distance, scale=1.0):
    """A level-camera prediction whose water holds the plane's depth (a wall elsewhere)."""
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    v = np.arange(H, dtype=np.float64)[:, None] * np.ones((1, W))
    r_y = (v - K[1, 2]) / K[1, 1]
    water = v > K[1, 2] + 2
    dry = np.full((H, W), 7.0, np.float32) * scale
    plane = np.where(water, distance * scale / (normal[1] * r_y + normal[2]), dry)
    return Prediction(
        depth=plane.astype(np.float32), mask=water, water_prob=water.astype(np.float32),
        network_depth=dry, normal=np.asarray(normal, float), distance=distance * scale, K=K,
        scale=scale, unit="relative", unit_description="", camera_height=None,
        mask_source="user", network_size=(W, H), level_factor=2.0,
    )  # fmt: skip


@pytest.mark.parametrize("scale", [1.0, 3.5])
def test_apply_filter_recompletes_the_water_with_the_plane_depth(scale):
    pred = _prediction(np.array([0.0, 1.0, 0.0]), 1.0, scale)
    tilted = _tilted(3.0, 0.0)
    step = PlaneFilter(level=True).update(tilted, 1.5 * scale, 1 / FPS, 3.0)
    out = apply_filter(pred, step, max_depth=100.0)
    np.testing.assert_allclose(out.normal, tilted)
    assert out.distance == pytest.approx(1.5 * scale) and out.level_factor == pytest.approx(3.0)
    v = np.arange(H)[:, None] * np.ones((1, W))
    r = np.stack([(np.arange(W)[None] - pred.K[0, 2]) / 60.0 * np.ones((H, 1)),
                  (v - pred.K[1, 2]) / 60.0, np.ones((H, W))])  # fmt: skip
    plane = 1.5 * scale / np.einsum("i,ihw->hw", tilted, r)
    expected = np.minimum(plane, 100.0 * scale)
    np.testing.assert_allclose(out.depth[pred.mask], expected[pred.mask], rtol=1e-5)
    np.testing.assert_allclose(out.depth[~pred.mask], 7.0 * scale * 3.0 / 2.0, rtol=1e-6)
    same = PlaneFilter().update(pred.normal, pred.distance, 1 / FPS, pred.level_factor)
    np.testing.assert_allclose(apply_filter(pred, same).depth, pred.depth, rtol=1e-5)
    assert math.isfinite(float(out.to_json()["depth_level_factor"]))
