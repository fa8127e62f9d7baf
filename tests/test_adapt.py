"""reflectdepth adapt: mirror stereo from first principles, the loss, the command end to end."""

import json
import logging

import numpy as np
import pytest
import torch
from PIL import Image

from reflectdepth import cli, io
from reflectdepth.data.synth.generate import render_scene
from reflectdepth.errors import UserError
from reflectdepth.mirror_stereo import mirror_stereo_depth, rectifying_rotation, stereo_correction
from reflectdepth.pipeline import Predictor, default_weights_path, intrinsics_from_exif
from reflectdepth.training.adapt import adapt
from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm
from reflectdepth.training.adapt_data import PreparedPhotos, find_photos
from reflectdepth.training.adapt_objective import median_log_l1
from reflectdepth.training.export import load_networks

SHIPPED = default_weights_path()


# ----------------------------------------------------------------------------- mirror stereo


@pytest.mark.parametrize("normal", [[0.0, 1.0, 0.0], [0.05, 0.97, -0.23]])
def test_rectifying_rotation_is_a_rotation_with_the_normal_as_y(normal):
    R = rectifying_rotation(np.array(normal))
    n = np.array(normal) / np.linalg.norm(normal)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[1], n, atol=1e-12)
    # the new optical axis is the old one turned towards the normal only (no yaw added)
    z = np.array([0.0, 0.0, 1.0])
    assert R[2] @ np.cross(z, n) == pytest.approx(0.0, abs=1e-12) and R[2] @ z > 0


@pytest.mark.parametrize("normal", [[0.0, 1.0, 0.0], [0.05, 0.97, -0.23], [-0.1, 0.9, 0.4]])
def test_rectification_maps_equal_the_numpy_form_and_mark_rays_behind_the_camera(normal):
    from reflectdepth.mirror_stereo import _remap_maps, _remap_maps_numpy

    K = np.array([[300.0, 0.0, 255.5], [0.0, 300.0, 127.5], [0.0, 0.0, 1.0]])
    n = np.array(normal) / np.linalg.norm(normal)
    flip = np.diag([1.0, -1.0, 1.0]) @ (np.eye(3) - 2.0 * np.outer(n, n))
    for rotation in (rectifying_rotation(n), rectifying_rotation(n) @ flip.T):
        np.testing.assert_allclose(
            _remap_maps(K, rotation, 256, 512), _remap_maps_numpy(K, rotation, 256, 512),
            rtol=1e-6, atol=1e-9,
        )  # fmt: skip
    # a 70-degree turn about the y axis puts part of the view behind the camera
    c, s = np.cos(np.radians(70.0)), np.sin(np.radians(70.0))
    turned = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    maps = _remap_maps(K, turned, 256, 512)
    assert (maps == -1e6).any() and (maps > -1e5).any()
    np.testing.assert_array_equal(maps, _remap_maps_numpy(K, turned, 256, 512))


@pytest.mark.parametrize(
    "pose", [{"pitch_deg": 0.0, "roll_deg": 0.0}, {"pitch_deg": -9.0, "roll_deg": 2.5}]
)
def test_stereo_with_the_true_plane_recovers_the_rendered_depth(pose):
    """A rendered scene (exact GT depth, plane): the stereo depth of the matched dry pixels,
    in camera heights x the camera height, is the GT depth (no scaling fitted)."""
    scene = render_scene(3, 512, 256, family="town", camera_height=3.0, ripple=0.0, **pose)
    found = mirror_stereo_depth(scene.rgb, scene.mask, scene.K, scene.plane_normal)
    depth = found.depth * scene.plane_distance
    sel = (depth > 0) & (scene.depth > 0)
    assert found.coverage > 0.05
    assert not (found.depth[scene.mask] > 0).any()  # dry pixels only
    rel = np.abs(depth[sel] - scene.depth[sel]) / scene.depth[sel]
    assert np.median(rel) < 0.06
    assert np.mean(rel < 0.25) > 0.8


def test_stereo_of_a_photo_without_water_is_empty():
    scene = render_scene(1, 256, 128)
    found = mirror_stereo_depth(scene.rgb, np.zeros_like(scene.mask), scene.K, scene.plane_normal)
    assert found.coverage == 0.0 and not found.depth.any()


# ----------------------------------------------------------------------------- the loss


def test_median_log_l1_ignores_scale_and_pulls_the_level_only_when_asked():
    torch.manual_seed(0)
    target = torch.rand(2, 1, 8, 8) * 10 + 1
    valid = torch.ones_like(target, dtype=torch.bool)
    scaled = target * 3.0
    assert float(median_log_l1(scaled, target, valid)) == pytest.approx(0.0, abs=1e-6)
    level = float(median_log_l1(scaled, target, valid, level_weight=0.5))
    assert level == pytest.approx(0.5 * np.log(3.0), rel=1e-5)
    noisy = target * torch.exp(0.1 * torch.randn_like(target))
    assert float(median_log_l1(noisy, target, valid)) > 0.03
    none = torch.zeros_like(valid)
    pred = scaled.clone().requires_grad_(True)
    zero = median_log_l1(pred, target, none)
    assert float(zero.detach()) == 0.0 and zero.requires_grad


# ----------------------------------------------------------------------------- the command


def _exif_jpeg(path, rgb, focal_35mm):
    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = focal_35mm
    Image.fromarray(rgb).save(path, quality=92, exif=exif)


@pytest.fixture(scope="module")
def photo_folder(tmp_path_factory):
    """Three generated 256x128 photos as plain JPEGs with only an EXIF focal length."""
    root = tmp_path_factory.mktemp("photos")
    for i in range(3):
        scene = render_scene(20 + i, 256, 128, ripple=0.0)
        _exif_jpeg(root / f"p{i}.jpg", scene.rgb, 24)
    return root


def _depth_params(path, prefix="depth."):
    state, _ = io.load_weights(path)
    return {k: v for k, v in state.items() if k.startswith(prefix)}


def test_adapt_end_to_end_on_plain_jpegs_with_exif_focal(
    photo_folder, tmp_path, capsys, caplog, recwarn
):
    run = tmp_path / "run"
    caplog.set_level(logging.INFO, logger="lightning.pytorch")
    rc = cli.main(
        ["adapt", str(photo_folder), "--out", str(run), "--steps", "3", "--no-progress",
         "batch_size=2", "seg_batchnorm_min_photos=3", "seg_self_train_steps=2",
         "seg_source_scenes=2"]
    )  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err
    # Lightning's own start-up notes and its pytree warning stay out of adapt's output
    assert not [r.getMessage() for r in caplog.records if r.name.startswith("lightning")]
    assert not [w for w in recwarn if "LeafSpec" in str(w.message)]
    assert "adapted on 3 of 3 photos" in out.out
    assert "depth range: the photos' slope too few photos with stereo" in out.out
    assert "segmentation BatchNorm: statistics of 3 photos, self-trained on 3 photos" in out.out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["used"] == 3 and summary["steps"] == 3 and summary["skipped"] == []
    prepared = PreparedPhotos.load(run / "prepared.safetensors")
    assert all(i["k_source"].startswith("exif") for i in prepared.info)
    # three photos are too few to measure the folder's depth range: the prior keeps its own
    assert all("stereo_slope" in i for i in prepared.info)
    assert summary["folder_slope"] is None and summary["prior_slope"] == 1.0
    K_exif = intrinsics_from_exif(photo_folder / "p0.jpg", 256, 128)
    np.testing.assert_allclose(prepared.tensors["K"][0].numpy(), K_exif, rtol=1e-6)
    # the bundle: adapted depth and pose (the photos' reflection normals), the segmentation
    # with the photos' BatchNorm statistics and self-trained on them; predicts with the
    # reflection's plane by default
    assert any(i["plane_source"] == "reflection" for i in prepared.info)
    assert summary["seg_batchnorm_photos"] == 3 and summary["seg_self_train_photos"] == 3
    for prefix, changed in (("depth.", True), ("pose.", True), ("segmentation.", True)):
        before = _depth_params(SHIPPED, prefix)
        after = _depth_params(run / "model.safetensors", prefix)
        assert before and before.keys() == after.keys()
        stats = {k for k in before if k.endswith(("running_mean", "running_var"))}
        if prefix == "segmentation.":
            assert stats and all(not torch.equal(before[k], after[k]) for k in stats)
            before = {k: v for k, v in before.items() if k not in stats and "num_batches" not in k}
        moved = any(not torch.equal(before[k].float(), after[k].float()) for k in before)
        assert moved == changed, prefix
    predictor = Predictor.from_weights(run / "model.safetensors")
    assert predictor.plane == "reflection" and predictor.seg_net is not None
    assert predictor.level == "stereo" and predictor.refine == "stereo"
    assert predictor.fuse == "stereo"
    pred = predictor.predict(photo_folder / "p1.jpg")
    assert pred.depth.shape == (128, 256) and (pred.depth > 0).all()
    assert (run / "config.yaml").is_file() and (run / "last.ckpt").is_file()


def test_plane_weight_0_keeps_the_initial_pose_net(photo_folder, tmp_path):
    run = tmp_path / "run"
    summary = adapt(
        photo_folder, run, progress=False,
        overrides=["max_steps=2", "batch_size=2", "plane_weight=0", "prior_slope=0.5",
                   "seg_batchnorm=false"],
    )  # fmt: skip
    assert summary["prior_slope"] == 0.5  # a given slope overrides the folder's
    assert summary["seg_batchnorm_photos"] is None
    # on by default, but three photos are fewer than the 16 whose statistics adapt trusts
    quick = adapt(photo_folder, tmp_path / "quick", progress=False, overrides=["max_steps=1"])
    assert quick["seg_batchnorm_photos"] == 0
    before = _depth_params(SHIPPED, "segmentation.")
    after = _depth_params(tmp_path / "quick" / "model.safetensors", "segmentation.")
    assert all(torch.equal(before[k].float(), after[k].float()) for k in before)
    for prefix in ("pose.", "segmentation."):  # both kept bit for bit, statistics included
        before, after = (
            _depth_params(SHIPPED, prefix),
            _depth_params(run / "model.safetensors", prefix),
        )
        assert before and all(torch.equal(before[k].float(), after[k].float()) for k in before)


def test_prepare_tta_flip_prepares_the_prior_with_the_flip_average(photo_folder, tmp_path):
    from reflectdepth.training.adapt import PREPARED_NAME
    from reflectdepth.training.adapt_data import PreparedPhotos

    priors = {}
    for tta in ("none", "flip"):
        run = tmp_path / tta
        overrides = ["max_steps=1", "batch_size=2", f"prepare_tta={tta}"]
        adapt(photo_folder, run, progress=False, overrides=overrides)
        priors[tta] = PreparedPhotos.load(run / PREPARED_NAME).tensors["prior"]
    assert priors["none"].shape == priors["flip"].shape
    assert not torch.equal(priors["none"], priors["flip"])
    # the flip average is a mean of two depth maps of one level: the same order of magnitude
    ratio = (priors["flip"] / priors["none"].clamp_min(1e-6))[priors["none"] > 0]
    assert 0.5 < float(ratio.median()) < 2.0


def test_plane_every_trains_the_pose_net_on_those_steps_only(photo_folder, tmp_path):
    common = ["batch_size=2", "seg_batchnorm=false", "prior_slope=0.5"]
    once = adapt(photo_folder, tmp_path / "once", progress=False,
                 overrides=[*common, "max_steps=1"])  # fmt: skip
    sparse = adapt(photo_folder, tmp_path / "sparse", progress=False,
                   overrides=[*common, "max_steps=3", "plane_every=3"])  # fmt: skip
    assert once["steps"] == 1 and sparse["steps"] == 3
    # steps 1 and 2 leave the pose net as step 0 left it (weights and BatchNorm statistics)
    a = _depth_params(tmp_path / "once" / "model.safetensors", "pose.")
    b = _depth_params(tmp_path / "sparse" / "model.safetensors", "pose.")
    initial = _depth_params(SHIPPED, "pose.")
    assert a and all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k].float(), initial[k].float()) for k in a)  # step 0 trained it
    depth_a = _depth_params(tmp_path / "once" / "model.safetensors", "depth.")
    depth_b = _depth_params(tmp_path / "sparse" / "model.safetensors", "depth.")
    assert not all(torch.equal(depth_a[k], depth_b[k]) for k in depth_a)  # the depth net went on
    with pytest.raises(UserError, match="plane_every"):
        adapt(photo_folder, tmp_path / "bad", progress=False, overrides=["plane_every=0"])


def test_statistics_only_writes_the_initial_model_with_the_photos_statistics(
    photo_folder, tmp_path, capsys
):
    run = tmp_path / "run"
    args = ["adapt", str(photo_folder), "--out", str(run), "--statistics-only", "--no-progress"]
    assert cli.main([*args, "seg_batchnorm_min_photos=3"]) == 0
    out = capsys.readouterr().out
    assert "statistics of 3 of 3 photos" in out and "nothing trained" in out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["statistics_only"] and summary["seg_batchnorm_photos"] == 3
    assert not (run / "last.ckpt").exists() and not (run / "prepared.safetensors").exists()
    for prefix in ("depth.", "pose.", "segmentation."):
        before, after = (
            _depth_params(SHIPPED, prefix),
            _depth_params(run / "model.safetensors", prefix),
        )
        stats = {k for k in before if "running_" in k or "num_batches" in k}
        assert all(torch.equal(before[k].float(), after[k].float()) for k in before.keys() - stats)
        moved = any(not torch.equal(before[k].float(), after[k].float()) for k in stats)
        assert moved == (prefix == "segmentation."), prefix
    nets, config = load_networks(SHIPPED)
    paths = [str(p.path) for p in find_photos(photo_folder)]
    size = tuple(config["input_size"])
    recalibrate_batchnorm(nets["segmentation"], folder_batches(paths, size))
    seg = _depth_params(run / "model.safetensors", "segmentation.")
    for k, v in nets["segmentation"].state_dict().items():
        assert torch.equal(seg["segmentation." + k].to(v.dtype), v), k
    shipped, ours = (
        Predictor.from_weights(SHIPPED),
        Predictor.from_weights(run / "model.safetensors"),
    )
    assert (ours.plane, ours.level, ours.fuse) == (shipped.plane, shipped.level, shipped.fuse)
    # too few photos (the default minimum is 16), or a resume: clear errors, nothing written
    for extra in ([], ["--resume"]):
        other = tmp_path / f"other{len(extra)}"
        assert cli.main(["adapt", str(photo_folder), "--out", str(other), "--statistics-only",
                         "--no-progress", *extra]) == 1  # fmt: skip
        err = capsys.readouterr().err
        assert ("fewer than seg_batchnorm_min_photos=16" in err) if not extra else ("resume" in err)
        assert not (other / "model.safetensors").exists()


def test_a_left_right_flip_mirrors_the_reflection_normal_as_the_dataset_does():
    """The flipped photo (K's cx flipped) has the plane normal with x negated: the target the
    adaptation's left-right flip gives the pose net."""
    from reflectdepth.reflection_plane import estimate_plane_normal

    s = render_scene(2, 256, 128, family="pond", pitch_deg=6.0, roll_deg=3.0, ripple=0.0)
    K_flip = s.K.copy()
    K_flip[0, 2] = (256 - 1) - K_flip[0, 2]
    found = estimate_plane_normal(s.rgb[:, ::-1].copy(), s.mask[:, ::-1].copy(), K_flip)
    mirrored = s.plane_normal * np.array([-1.0, 1.0, 1.0])
    assert np.degrees(np.arccos(min(found.normal @ mirrored, 1.0))) < 1.0
    assert np.degrees(np.arccos(min(found.normal @ s.plane_normal, 1.0))) > 4.0  # roll matters


def test_plane_term_is_the_mean_distance_to_the_reflection_normal_and_trains_the_pose_net():
    from reflectdepth.networks import PoseNet
    from reflectdepth.training.adapt_objective import plane_term

    torch.manual_seed(0)
    net = PoseNet().eval()
    image = torch.rand(3, 3, 32, 64)
    mask = torch.zeros(3, 1, 32, 64)
    mask[:, :, 20:] = 1
    K = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]]).expand(3, 3, 3)
    target = torch.nn.functional.normalize(torch.tensor([[0.05, 1.0, 0.1]] * 3), dim=1)
    batch = {"image": image, "mask": mask, "K": K, "normal": target,
             "plane_weight": torch.tensor([1.0, 0.0, 1.0])}  # fmt: skip
    from reflectdepth import geometry

    with torch.no_grad():
        n = net(image * (1 - mask), geometry.flip_vertical(image, K))["normal"]
        expected = ((n - target).norm(dim=1) * batch["plane_weight"]).sum() / 2
        assert torch.allclose(plane_term(net, batch), expected)
        none = dict(batch, plane_weight=torch.zeros(3))
        assert float(plane_term(net, none)) == 0.0
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    first = float(plane_term(net, batch))
    for _ in range(20):
        loss = plane_term(net, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        assert float(plane_term(net, batch)) < 0.7 * first


def test_adapt_resumes_an_interrupted_run_at_the_same_step(photo_folder, tmp_path, tiny_model):
    from lightning.pytorch.callbacks import Callback

    class CtrlC(Callback):
        def on_train_batch_end(self, trainer, *args):
            if trainer.global_step == 3:
                raise KeyboardInterrupt

    run = tmp_path / "run"
    options = {"init": tiny_model, "progress": False}
    over = [
        "max_steps=6",
        "batch_size=1",
        "checkpoint_every_n_steps=100",
        "min_water_fraction=0",
        "log_every_n_steps=1",
        "seg_batchnorm_min_photos=2",
        "seg_self_train_steps=0",  # its own resume: tests/test_adapt_segmentation.py
    ]
    with pytest.raises(KeyboardInterrupt):
        adapt(photo_folder, run, overrides=over, callbacks=[CtrlC()], **options)
    saved = torch.load(run / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == 3  # saved at the interruption, not at the last period
    assert not (run / "model.safetensors").exists()  # nothing half-written
    with pytest.raises(UserError, match="--resume"):
        adapt(photo_folder, run, overrides=over, **options)
    summary = adapt(photo_folder, run, overrides=over, resume=True, **options)
    assert summary["steps"] == 6
    steps = []
    for csv in sorted((run / "csv").glob("version_*/metrics.csv")):
        lines = csv.read_text().splitlines()
        col = lines[0].split(",").index("step")
        steps.append([int(line.split(",")[col]) for line in lines[1:]])
    assert len(steps) == 2 and min(steps[1]) >= 3  # the second start logs steps 3.. only
    # the resumed run's segmentation statistics are recomputed, equal to one pass's
    nets, config = load_networks(tiny_model)
    paths = [str(p.path) for p in find_photos(photo_folder)]
    size = tuple(config["input_size"])
    assert recalibrate_batchnorm(nets["segmentation"], folder_batches(paths, size)) == 3
    after = _depth_params(run / "model.safetensors", "segmentation.")
    for k, v in nets["segmentation"].state_dict().items():
        assert torch.equal(after["segmentation." + k].to(v.dtype), v), k


def test_ema_decay_exports_the_moving_average_of_the_steps_and_resumes_it(
    photo_folder, tmp_path, tiny_model, recwarn
):
    from lightning.pytorch.callbacks import Callback

    class Record(Callback):  # the depth net's float tensors after each optimisation step
        def __init__(self, stop_at=None):
            self.steps, self.stop_at = {}, stop_at

        def on_train_batch_end(self, trainer, pl_module, *args):
            state = pl_module.depth_net.state_dict()
            self.steps[trainer.global_step] = {
                k: v.detach().clone() for k, v in state.items() if v.is_floating_point()
            }
            if trainer.global_step == self.stop_at:
                raise KeyboardInterrupt

    decay = 0.5
    over = [
        "max_steps=4", "batch_size=1", "min_water_fraction=0", "plane_weight=0",
        "seg_batchnorm=false", "prior_slope=1", f"ema_decay={decay}", "log_every_n_steps=1",
    ]  # fmt: skip
    options = {"init": tiny_model, "progress": False, "overrides": over}

    def ema(steps, start=None):
        average = start
        for step in sorted(steps):
            current = steps[step]
            average = dict(current) if average is None else {
                k: decay * average[k] + (1 - decay) * current[k] for k in current
            }  # fmt: skip
        return average

    def exported(run):
        state = _depth_params(run / "model.safetensors")
        return {k.removeprefix("depth."): v for k, v in state.items()}

    # uninterrupted: the bundle's depth net is the average, not the last step's weights
    whole = Record()
    adapt(photo_folder, tmp_path / "whole", callbacks=[whole], **options)
    assert sorted(whole.steps) == [1, 2, 3, 4]
    expected, out = ema(whole.steps), exported(tmp_path / "whole")
    for k, v in expected.items():
        torch.testing.assert_close(out[k], v, rtol=1e-5, atol=1e-6)
    assert any(not torch.allclose(out[k], whole.steps[4][k]) for k in expected)
    # interrupted after step 2 and resumed: the average carries on from the saved one
    first = Record(stop_at=2)
    with pytest.raises(KeyboardInterrupt):
        adapt(photo_folder, tmp_path / "cut", callbacks=[first], **options)
    second = Record()
    recwarn.clear()
    adapt(photo_folder, tmp_path / "cut", callbacks=[second], resume=True, **options)
    assert sorted(second.steps) == [3, 4]
    # resumed mid-epoch (3 photos an epoch): Lightning's note on it is adapt's own business
    assert not [w for w in recwarn if "not resumable" in str(w.message)]
    expected = ema(second.steps, start=ema(first.steps))
    out = exported(tmp_path / "cut")
    for k, v in expected.items():
        torch.testing.assert_close(out[k], v, rtol=1e-5, atol=1e-6)
    with pytest.raises(UserError, match="ema_decay"):
        adapt(photo_folder, tmp_path / "bad", progress=False, overrides=["ema_decay=1"])


def test_adapt_bad_input_is_clear_and_skips_only_what_it_must(photo_folder, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["adapt", str(empty), "--out", str(tmp_path / "r0"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no images" in err[0]
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for f in photo_folder.iterdir():
        (mixed / f.name).write_bytes(f.read_bytes())
    (mixed / "broken.jpg").write_bytes(b"not a jpeg")
    Image.fromarray(np.zeros((64, 128, 3), np.uint8)).save(mixed / "small.png")
    sky = render_scene(5, 256, 128).rgb[:40].repeat(4, axis=0)[:128]  # no water in it
    Image.fromarray(np.ascontiguousarray(sky)).save(mixed / "dry.png")
    rc = cli.main(
        ["adapt", str(mixed), "--out", str(tmp_path / "r1"), "--steps", "1", "--no-progress",
         "batch_size=2"]
    )  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err
    summary = json.loads((tmp_path / "r1" / "summary.json").read_text())
    reasons = {s["photo"]: s["reason"] for s in summary["skipped"]}
    assert summary["used"] == 3
    assert set(reasons) == {"broken.jpg", "small.png", "dry.png"}
    assert "unreadable" in reasons["broken.jpg"]
    assert "smaller" in reasons["small.png"] and "no water" in reasons["dry.png"]
    assert out.err.count("warning: skipped") == 3
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "broken.jpg").write_bytes(b"not a jpeg")
    assert cli.main(["adapt", str(only_bad), "--out", str(tmp_path / "r2"), "--no-progress"]) == 1
    assert "no usable photo" in capsys.readouterr().err


def test_adapt_rejects_bad_options_before_any_work(photo_folder, tmp_path, capsys):
    run = tmp_path / "run"
    for extra in (
        ["--steps", "0"],
        ["--max-minutes", "-1"],
        ["prior_weight=-1"],
        ["prior_slope=0"],
        ["seg_batchnorm_min_photos=1"],
        ["prior_slope_photo=2"],
        ["prepare_tta=rotate"],
        ["bogus=1"],
    ):
        assert cli.main(["adapt", str(photo_folder), "--out", str(run), *extra]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "internal error" not in err[0], err
    assert not (run / "last.ckpt").exists()


def test_refine_depth_net_lowers_the_objective_on_one_photo_and_leaves_the_original(tiny_model):
    from reflectdepth.training.adapt_objective import adaptation_terms, refine_depth_net
    from reflectdepth.training.config import load_config

    net = load_networks(tiny_model)[0]["depth"]
    scene = render_scene(4, 128, 64, ripple=0.0)
    stereo = mirror_stereo_depth(scene.rgb, scene.mask, scene.K, scene.plane_normal).depth
    assert (stereo > 0).any()
    batch = {
        "image": torch.from_numpy(scene.rgb).permute(2, 0, 1)[None].float() / 255.0,
        "mask": torch.from_numpy(scene.mask)[None, None].float(),
        "stereo": torch.from_numpy(stereo)[None, None],
    }
    cfg = load_config("adapt")
    original = {k: v.clone() for k, v in net.state_dict().items()}
    refined, info = refine_depth_net(net, batch, cfg, steps=8, lr=1e-3)
    assert info["loss_last"] < info["loss_first"]
    assert all(torch.equal(original[k], v) for k, v in net.state_dict().items())
    with torch.no_grad():
        batch["prior"] = net(batch["image"], batch["mask"]).depth
        after = adaptation_terms(refined, batch, cfg)["stereo"]
        before = adaptation_terms(net, batch, cfg)["stereo"]
    assert float(after) < float(before)


# ----------------------------------------------------------------------------- at prediction


@pytest.fixture(scope="module")
def rendered():
    return render_scene(8, 512, 256, family="town", camera_height=3.0, ripple=0.0, pitch_deg=-5.0)


def test_stereo_level_gives_the_dry_depth_the_reflections_level():
    # the fixture's far quay is under 5 deg below the horizon (no shoreline level): this
    # town's waterline is farther below it
    scene = render_scene(4, 512, 256, family="town", camera_height=3.0, ripple=0.0, pitch_deg=-5.0)
    for shoreline, level in (("off", "stereo"), ("on", "shoreline")):
        stereo = Predictor.from_weights(plane="reflection", level="stereo", shoreline=shoreline)
        pred = stereo.predict(scene.rgb, K=scene.K)
        assert pred.plane_source == "reflection" and pred.level_source == level
        assert pred.to_json()["depth_level"] == level
        dry = (~scene.mask) & (scene.depth > 0) & (pred.network_depth > 0)
        ratio = np.median(pred.network_depth[dry] / (scene.depth[dry] / scene.plane_distance))
        assert 0.85 < ratio < 1.15  # camera heights, without any scaling fitted
    # no stereo through the pose net's plane: the shoreline's level, or without it the sweep
    network = {"plane": "network", "level": "stereo"}
    fallback = Predictor.from_weights(**network).predict(scene.rgb, K=scene.K)
    assert fallback.level_source == "shoreline"
    swept = Predictor.from_weights(**network, shoreline="off").predict(scene.rgb, K=scene.K)
    assert swept.level_source == "photometric"


def test_stereo_refinement_fits_the_photos_own_reflection(rendered):
    scene = rendered
    predictor = Predictor.from_weights(plane="reflection", level="stereo", refine="stereo")
    plain = predictor.predict(scene.rgb, K=scene.K)
    pred = predictor.predict(scene.rgb, K=scene.K, refine_steps=10)
    assert pred.refine_steps == 10 and pred.info["stereo_pixels"] > 100
    assert pred.plane_source == "reflection"
    stereo = mirror_stereo_depth(scene.rgb, plain.mask, scene.K, plain.normal).depth

    def shape_error(depth):  # the stereo term: median-centred L1 in log depth
        sel = (stereo > 0) & (depth > 0)
        g = np.log(depth[sel]) - np.log(stereo[sel])
        return float(np.mean(np.abs(g - np.median(g))))

    assert shape_error(pred.network_depth) < shape_error(plain.network_depth)
    # keeping the unrefined level: the refined shape at the unrefined dry median, the same water
    predictor.refine_keeps_level = True
    kept = predictor.predict(scene.rgb, K=scene.K, refine_steps=10, camera_height=3.0)
    assert kept.unit == "m" and plain.unit != "m"  # the unrefined prediction runs without it
    metres = kept.scale / plain.scale
    dry = ~plain.mask & (plain.depth > 0)
    assert np.array_equal(kept.mask, plain.mask) and np.array_equal(pred.mask, plain.mask)
    np.testing.assert_allclose(
        np.median(kept.depth[dry]), np.median(plain.depth[dry]) * metres, rtol=1e-5
    )
    assert abs(np.median(pred.depth[dry]) / np.median(plain.depth[dry]) - 1) > 1e-3  # it moved
    water = plain.mask & (plain.depth > 0)  # the plane's depth, as without keeping
    np.testing.assert_allclose(kept.depth[water], pred.depth[water] * metres, rtol=1e-5)
    factor = kept.info["level_kept"]
    np.testing.assert_allclose(kept.depth[dry], pred.depth[dry] * metres * factor, rtol=1e-5)
    assert kept.level_factor == pytest.approx(pred.level_factor * factor)
    with pytest.raises(UserError, match="refine must be one of"):
        Predictor.from_weights(refine="bogus")


def test_stereo_correction_follows_dense_matches_and_leaves_the_rest():
    depth = np.full((64, 128), 10.0, np.float32)
    depth[0, 0] = 0.0  # undefined pixels keep their value
    stereo = np.zeros_like(depth)
    stereo[20:44, 8:48] = 12.0  # a dense block of matches, 20 % deeper in log space
    k = 0.3
    out = stereo_correction(depth, stereo, sigma=2.0, k=k)
    inside = out[28:36, 18:38]
    # dense matches: the depth moves 1 / (1 + k) of the way in log space
    np.testing.assert_allclose(inside, 10.0 * 1.2 ** (1 / (1 + k)), rtol=1e-3)
    np.testing.assert_allclose(out[:, 80:], 10.0, rtol=1e-4)  # far from any match: kept
    assert out[0, 0] == 0.0 and out.min() >= 0.0 and out.max() <= 12.0 + 1e-4
    near_exact = stereo_correction(depth, stereo, sigma=2.0, k=1e-4)[28:36, 18:38]
    np.testing.assert_allclose(near_exact, 12.0, rtol=1e-3)
    np.testing.assert_array_equal(stereo_correction(depth, np.zeros_like(depth)), depth)
    # sparse matches move the depth less than dense ones
    sparse = np.zeros_like(depth)
    sparse[20:44:4, 8:48:4] = 12.0
    assert 10.0 < stereo_correction(depth, sparse, sigma=2.0, k=k)[32, 28] < inside.mean()


def test_stereo_fusion_pulls_a_poor_depth_towards_the_reflections_depth(rendered, tiny_model):
    scene = rendered  # a random tiny network: its dry depth is poor; the stereo is not
    dry = (~scene.mask) & (scene.depth > 0)

    def dry_abs_rel(pred):
        sel = dry & (pred.depth > 0)
        d = pred.depth[sel] * np.median(scene.depth[sel]) / np.median(pred.depth[sel])
        return float(np.mean(np.abs(d - scene.depth[sel]) / scene.depth[sel]))

    kwargs = dict(mask=scene.mask, plane_normal=scene.plane_normal)
    plain = Predictor.from_weights(tiny_model, level="stereo", fuse="none")
    fused = Predictor.from_weights(tiny_model, level="stereo", fuse="stereo")
    a = plain.predict(scene.rgb, K=scene.K, **kwargs)
    b = fused.predict(scene.rgb, K=scene.K, **kwargs)
    assert a.fused_pixels == 0 and b.fused_pixels > 1000
    assert b.to_json()["stereo_fusion_pixels"] == b.fused_pixels
    assert dry_abs_rel(b) < 0.8 * dry_abs_rel(a), (dry_abs_rel(a), dry_abs_rel(b))
    np.testing.assert_array_equal(a.depth[scene.mask], b.depth[scene.mask])  # water: plane
    # the pose net's plane gives no stereo: nothing is fused
    net_plane = Predictor.from_weights(tiny_model, plane="network", fuse="stereo")
    assert net_plane.predict(scene.rgb, K=scene.K, mask=scene.mask).fused_pixels == 0
    with pytest.raises(UserError, match="fuse must be one of"):
        Predictor.from_weights(tiny_model, fuse="bogus")


def test_the_shipped_model_predicts_with_the_reflection_plane_and_stereo_level_by_default():
    predictor = Predictor.from_weights()
    assert (predictor.plane, predictor.level, predictor.refine) == (
        "reflection", "stereo", "photometric",
    )  # fmt: skip
    fast = Predictor.from_weights(plane="network", level="network")
    assert (fast.plane, fast.level) == ("network", "network")


def test_prior_bound_keeps_the_levelled_prior_before_the_water_plane():
    from reflectdepth.shoreline import plane_bound

    n, h, w = 3, 32, 64
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 15.5], [0.0, 0.0, 1.0]], np.float32)
    mask = np.zeros((n, 1, h, w), np.uint8)
    mask[:, :, 26:] = 1
    prior = np.full((n, 1, h, w), 4.0, np.float32)  # land, in the prior's own unit
    prior[:, :, 16:26] = 100.0  # the land just above the water: beyond it, once levelled
    stereo = np.zeros((n, 1, h, w), np.float32)
    stereo[:, 0, 8:12, :] = 2.0  # the stereo puts the prior's level at 0.5 camera heights / unit
    stereo[2, 0] = 0.0
    stereo[2, 0, 8, :5] = 2.0  # too few matched cells to level the prior
    tensors = {
        "mask": torch.from_numpy(mask),
        "K": torch.from_numpy(np.stack([K] * n)),
        "normal": torch.tensor([[0.0, 1.0, 0.0]] * n),
        "stereo": torch.from_numpy(stereo),
        "prior": torch.from_numpy(prior),
    }
    info = [{"plane_source": "reflection"}, {"plane_source": "network"},
            {"plane_source": "reflection"}]  # fmt: skip
    got = PreparedPhotos(tensors, ["a", "b", "c"], [], info).with_prior_bound()
    got = got.tensors["prior"].numpy()
    # the levelled prior (50 camera heights there) bounded by the plane, in the prior's unit
    bounded, moved = plane_bound(prior[0, 0] * 0.5, mask[0, 0] > 0, K, np.array([0, 1.0, 0]))
    assert moved > 0
    np.testing.assert_allclose(got[0, 0], bounded / 0.5, rtol=1e-6)
    rows = np.arange(h)
    plane_rows = rows[(rows - 15.5) / 50.0 > np.tan(np.radians(5.5))]
    plane_rows = plane_rows[plane_rows < 26]
    assert plane_rows.size  # dry rows far enough below the horizon: on the plane
    np.testing.assert_allclose(got[0, 0, plane_rows, 31], 2.0 * 50.0 / (plane_rows - 15.5),
                               rtol=1e-5)  # fmt: skip
    assert np.all(got[0, 0, :16] == 4.0)  # above the horizon: unchanged
    np.testing.assert_array_equal(got[1:], prior[1:])  # the pose net's plane; too few matches
    assert tensors["prior"].numpy().max() == 100.0  # the original is not changed


def test_shoreline_targets_join_the_stereo_of_the_chosen_planes():
    from reflectdepth.shoreline import shoreline_depth
    from reflectdepth.training.config import AdaptConfig

    n, h, w = 2, 32, 64
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 15.5], [0.0, 0.0, 1.0]], np.float32)
    mask = np.zeros((n, 1, h, w), np.uint8)
    mask[:, :, 24:] = 1
    stereo = np.zeros((n, 1, h, w), np.float32)
    stereo[:, 0, 22, :10] = 3.0  # a match on the shoreline's row keeps its own depth
    tensors = {
        "mask": torch.from_numpy(mask),
        "K": torch.from_numpy(np.stack([K, K])),
        "normal": torch.tensor([[0.0, 1.0, 0.0]] * n),
        "stereo": torch.from_numpy(stereo),
    }
    info = [{"plane_source": "reflection"}, {"plane_source": "network"}]
    prepared = PreparedPhotos(tensors, ["a.jpg", "b.jpg"], [], info)
    shore = shoreline_depth(mask[0, 0] > 0, K, np.array([0.0, 1.0, 0.0]), 1.0)
    assert (shore > 0).sum() == w and np.allclose(shore[22], 50.0 / (23 - 15.5))
    got = prepared.with_shoreline(("reflection",)).tensors["stereo"].numpy()
    np.testing.assert_array_equal(got[0, 0], np.where(stereo[0, 0] > 0, stereo[0, 0], shore))
    np.testing.assert_array_equal(got[1], stereo[1])  # the pose net's plane: left alone
    every = prepared.with_shoreline(("reflection", "network")).tensors["stereo"].numpy()
    np.testing.assert_array_equal(every[1], got[0])
    assert prepared.tensors["stereo"].numpy().max() == 3.0  # the original is not changed
    with pytest.raises(UserError, match="shoreline_targets='some'"):
        AdaptConfig(shoreline_targets="some").validate()
