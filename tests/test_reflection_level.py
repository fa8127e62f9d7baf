"""The photometric level sweep (reflectdepth.reflection_level) and the training's level term:
an exact mirror scene from first principles, a rendered tilted scene, the DepthSystem wiring."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from helpers import level_camera_sample, texture_lookup
from torch.utils.data import default_collate

from reflectdepth import geometry, io
from reflectdepth import reflection_level as level_mod
from reflectdepth.cli import main
from reflectdepth.data.synth.generate import render_scene
from reflectdepth.errors import UserError
from reflectdepth.evaluation import ConstantDepthPredictor
from reflectdepth.networks import DepthNet, PoseNet
from reflectdepth.pipeline import Predictor
from reflectdepth.reflection_level import level_factors, level_grid, photometric_level
from reflectdepth.training import DepthSystem, load_config
from reflectdepth.training.objective import image_keys

SMALL = {"width": 8, "batch_size": 2, "progress_bar": False, "num_sanity_val_steps": 0}
LEVELS = level_grid(0.7, 100.0, 24)
STEP = float(LEVELS[1] / LEVELS[0])  # ratio between neighbouring levels


pytestmark = pytest.mark.usefixtures("one_thread")


def wall_scene(z: float, width: int = 128, height: int = 64, seed: int = 0) -> dict:
    """A level camera one unit above the mirror plane y = 1 (y down), facing a textured
    fronto-parallel wall at depth ``z`` that stands on the water.

    A dry pixel with ray ``(rx, ry)`` (``K⁻¹`` of the pixel) sees the wall point
    ``(z·rx, z·ry)``; a water pixel (``ry > 1/z``) sees the reflection, the point
    ``(z·rx, 2 − z·ry)`` seen from the virtual camera at ``(0, 2, 0)`` (DESIGN §2).
    """
    rng = np.random.default_rng(seed)
    tex = rng.random((3, 40, 40))
    f = 0.5 * width
    cx, cy = (width - 1) / 2, (height - 1) / 2
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rx, ry = (u - cx) / f, (v - cy) / f
    water = ry > 1.0 / z
    wall_y = np.where(water, 2.0 - z * ry, z * ry)
    image = texture_lookup(tex, z * rx + 50.0, wall_y + 50.0, 0.04 * z)
    image = np.where(water[None], 0.7 * image, image)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    depth = np.where(water, 1.0 / np.maximum(ry, 1e-9), z)
    return level_camera_sample(image, depth, water, K, f"wall_{z}")


def level_pose(n: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    normal = torch.tensor([[0.0, 1.0, 0.0]]).expand(n, 3)
    return geometry.mirror_pose(normal, torch.ones(n))


@pytest.mark.parametrize("downscale", [1, 2])
def test_level_of_a_single_wall_is_its_depth(downscale):
    """With one wall at depth z every dry pixel's true depth is z: the sweep's level is z to
    within one grid step, from a real majority of supporting pixels, with no fallback."""
    depths = (8.0, 15.0, 30.0)
    batch = default_collate([wall_scene(z, seed=i) for i, z in enumerate(depths)])
    R, t = level_pose(len(depths))
    found = photometric_level(
        batch["image"], batch["mask"], batch["K"], R, t, LEVELS, downscale=downscale
    )
    for z, level in zip(depths, found.level.tolist(), strict=True):
        assert abs(math.log(level / z)) <= math.log(STEP) + 1e-6, (z, level)
    assert not bool(found.fallback.any())
    h, w = 64 // downscale, 128 // downscale
    assert found.support.shape == (len(depths), 1, h, w)
    dry = 1.0 - torch.nn.functional.interpolate(batch["mask"], size=(h, w), mode="area")
    share = found.support.float().sum((1, 2, 3)) / (dry > 0.5).float().sum((1, 2, 3))
    assert bool((share > 0.5).all()), share
    assert not bool((found.support & (dry < 0.5)).any())  # water pixels never support


def test_level_without_any_match_falls_back_to_the_lowest_mean_cost():
    """Water that reflects nothing of the scene (noise): no pixel beats the cap, so the
    level is the grid depth with the lowest mean cost and ``fallback`` says so."""
    sample = wall_scene(10.0)
    water = sample["mask"] > 0.5
    noise = torch.rand(sample["image"].shape, generator=torch.Generator().manual_seed(0))
    sample["image"] = torch.where(water, noise, sample["image"])
    R, t = level_pose()
    found = photometric_level(
        sample["image"][None], sample["mask"][None], sample["K"][None], R, t, LEVELS,
        pe_cap=1e-3,
    )  # fmt: skip
    assert bool(found.fallback[0]) and not bool(found.support.any())
    assert float(found.level[0]) in LEVELS.tolist()


def test_level_of_a_rendered_tilted_scene_tracks_its_dry_depth():
    """On the generator's tilted, cluttered scenes (through the true mirror pose, depth in
    metres) the level lies within a factor 1.5 of the median GT depth of the dry pixels."""
    for seed, family in ((2, "pond"), (3, "river"), (5, "town")):
        s = render_scene(seed, 256, 128, family=family, pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
        image = torch.from_numpy(s.rgb).permute(2, 0, 1).float()[None] / 255.0
        mask = torch.from_numpy(s.mask.astype(np.float32))[None, None]
        n = torch.from_numpy(s.plane_normal).float()[None]
        R, t = geometry.mirror_pose(n, torch.tensor([float(s.plane_distance)]))
        grid = level_grid(0.7 * s.plane_distance, 100.0 * s.plane_distance, 24)
        K = torch.from_numpy(s.K).float()[None]
        found = photometric_level(image, mask, K, R, t, grid)
        dry = (~s.mask) & (s.depth > 0)
        ratio = float(found.level[0]) / float(np.median(s.depth[dry]))
        assert 1 / 1.5 < ratio < 1.5, (family, ratio)


def test_level_grid_and_argument_errors():
    grid = level_grid(1.0, 100.0, 3)
    torch.testing.assert_close(grid, torch.tensor([1.0, 10.0, 100.0]))
    for bad in ((0.0, 10.0, 4), (5.0, 1.0, 4), (1.0, 10.0, 1)):
        with pytest.raises(ValueError):
            level_grid(*bad)
    R, t = level_pose()
    s = wall_scene(8.0)
    with pytest.raises(ValueError, match="downscale"):
        photometric_level(
            s["image"][None], s["mask"][None], s["K"][None], R, t, LEVELS, downscale=0
        )


def test_depth_level_photometric_gives_each_depth_map_its_photos_level(monkeypatch):
    """``depth_level: photometric``: the warped depth has the photo's level (its mean log
    over the supporting dry pixels is ln c), the sweep runs once per photo, the rescaled
    depth does not depend on the network's own scale, and the gradient reaches the net."""
    calls = []
    sweep = level_mod.photometric_level

    def counting(*args, **kwargs):
        calls.append(len(args[0]))
        return sweep(*args, **kwargs)

    monkeypatch.setattr("reflectdepth.training.objective.photometric_level", counting)
    overrides = {**SMALL, "pose_source": "reflection", "depth_level": "photometric"}
    system = DepthSystem(load_config("depth", overrides=overrides))
    batch = default_collate([wall_scene(6.0, seed=1), wall_scene(30.0, seed=2)])
    out = system.shared_step(batch)
    assert calls == [2] and len(system.objective.levels) == 2
    keys = image_keys(batch["image"], out["mask"], batch["K"])
    for i, (key, z) in enumerate(zip(keys, (6.0, 30.0), strict=True)):
        level, support = system.objective.levels[key]
        assert abs(math.log(level / z)) <= math.log(STEP) + 1e-6
        up = torch.nn.functional.interpolate(support[None].float(), size=(64, 128))[0]
        w = up * (1.0 - out["mask"][i])
        mean_log = (out["depth"][i].log() * w).sum() / w.sum()
        assert float(mean_log.detach()) == pytest.approx(math.log(level), abs=1e-4)
    out["loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in system.depth_net.parameters())
    system.shared_step(batch)
    assert calls == [2]  # cached: one sweep per photo
    # invariance to the network's scale, with and without a support map
    depth = torch.rand(2, 1, 64, 128) + 0.5
    supports = [system.objective.levels[keys[0]][1], None]
    level = torch.tensor([6.0, 30.0])
    base = depth * level_factors(depth, batch["mask"], level, supports)[:, None, None, None]
    tripled = (
        3 * depth * level_factors(3 * depth, batch["mask"], level, supports)[:, None, None, None]
    )
    torch.testing.assert_close(base, tripled)


def test_predictor_with_the_photometric_level_rescales_the_network_depth():
    """A predictor of a model trained with ``depth_level: photometric`` (the default then)
    gives the dry pixels the photo's level, not the network's own (10 here)."""
    nets = {"depth": DepthNet(width=4, init_depth=10.0), "pose": PoseNet()}
    train = {"train_config": {"depth_level": "photometric", "pose_source": "reflection"}}
    s = wall_scene(30.0)
    water = s["mask"][0].numpy() > 0.5
    kwargs = {"K": s["K"].double().numpy(), "mask": water, "plane_normal": [0.0, 1.0, 0.0]}
    photometric = Predictor(nets, (128, 64), config=train, level="photometric")
    own = Predictor(nets, (128, 64), config=train)
    assert photometric.describe()["level"] == "photometric" and own.level == "network"
    pred, pred_own = photometric.predict(_uint8(s), **kwargs), own.predict(_uint8(s), **kwargs)
    assert pred.to_json()["depth_level"] == "photometric" and pred_own.level_source == "network"
    dry_level, dry_own = np.median(pred.depth[~water]), np.median(pred_own.depth[~water])
    assert abs(math.log(dry_level / 30.0)) < math.log(STEP) + 0.1, dry_level
    assert abs(math.log(dry_own / 10.0)) < 0.2, dry_own
    assert pred_own.level_factor == 1.0  # the factor is recorded and explains the dry depth
    np.testing.assert_allclose(
        pred.network_depth, pred_own.network_depth * pred.level_factor, rtol=1e-4
    )
    with pytest.raises(UserError, match="level must be one of"):
        Predictor(nets, (128, 64), level="sweep")


def test_level_config_errors():
    with pytest.raises(UserError, match="depth_level=photometric needs pose_source=reflection"):
        load_config("depth", overrides={"depth_level": "photometric"})
    with pytest.raises(UserError, match="depth_level"):
        load_config("depth", overrides={"depth_level": "sweep", "pose_source": "reflection"})
    with pytest.raises(UserError, match="level_range"):
        load_config("depth", overrides={"level_range": [10.0, 1.0]})
    with pytest.raises(UserError, match="level_range"):
        load_config("depth", overrides={"level_range": [0.0, 50.0]})
    with pytest.raises(UserError, match="level_hypotheses"):
        load_config("depth", overrides={"level_hypotheses": 1})


def _uint8(sample: dict) -> np.ndarray:
    return (sample["image"].permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)


def test_photometric_level_baseline_predicts_each_walls_depth():
    """The no-learning baseline: the dry constant is the photo's own level (the wall's depth
    to one grid step, in camera heights, times a given camera height), the water the plane."""
    for z in (8.0, 20.0):
        s = wall_scene(z)
        water = s["mask"][0].numpy() > 0.5
        base = ConstantDepthPredictor(plane="level", photometric_level=True)
        pred = base.predict(_uint8(s), K=s["K"].double().numpy(), mask=water, camera_height=2.0)
        dry = pred.depth[~water]
        assert np.ptp(dry) == 0 and abs(math.log(dry[0] / (2.0 * z))) <= math.log(STEP) + 1e-3
        np.testing.assert_allclose(pred.depth[water], 2.0 * s["depth"][0].numpy()[water], rtol=1e-4)
        assert base.describe() == {"baseline": "photometric-level+level-plane"}
    with pytest.raises(UserError, match="needs a plane"):
        ConstantDepthPredictor(photometric_level=True)


def test_cli_photometric_level_baseline(tmp_path):
    """``evaluate --baseline photometric-level --gt-mask`` on wall scenes: the dry region is
    a constant at the level (so the median-scaled non-reflective AbsRel is ~0), and the
    entire image beats the constant prior at a wrong depth."""
    root = tmp_path / "walls"
    for sub in ("rgb", "depth", "mask", "splits"):
        (root / sub).mkdir(parents=True)
    cameras, names = {}, []
    for i, z in enumerate((8.0, 15.0)):
        s, name = wall_scene(z, seed=i), f"w{i}"
        io.write_image_png(root / "rgb" / f"{name}.png", _uint8(s))
        io.write_npy(root / "depth" / f"{name}.npy", s["depth"][0].numpy())
        io.write_mask_png(root / "mask" / f"{name}.png", s["mask"][0].numpy() > 0.5)
        plane = {"normal": [0, 1, 0], "distance": 1.0}
        cameras[name] = {"K": s["K"].tolist(), "plane": plane, "camera_height": 1.0}
        names.append(name)
    (root / "cameras.json").write_text(json.dumps(cameras))
    (root / "splits" / "test.txt").write_text("\n".join(names) + "\n")
    out = tmp_path / "pl.json"
    args = ["evaluate", "--data", str(root), "--gt-mask", "--no-progress", "--json", str(out)]
    assert main([*args, "--baseline", "photometric-level"]) == 0
    level = json.loads(out.read_text())
    assert level["meta"]["model"] == {"baseline": "photometric-level+level-plane"}
    assert level["oracle_gt_mask"]["non_reflective"]["abs_rel"] < 1e-6
    assert main([*args, "--baseline", "constant-plane", "--baseline-depth", "60"]) == 0
    far = json.loads(out.read_text())
    entire = level["oracle_gt_mask"]["entire"]["abs_rel"]
    assert entire < 0.5 * far["oracle_gt_mask"]["entire"]["abs_rel"]
