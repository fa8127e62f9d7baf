"""Training: configs, one step per loss/pose variant, overfitting, resume, entry points.

Small and CPU-only: U-Nets of width 8 at 64×32, one thread. The self-supervised overfit test
uses an analytic scene (a level camera one unit above the water, a textured back wall and
two boxes, the reflection rendered exactly from the mirrored camera and darkened), because
at 64×32 the synthetic renderer's soft textures leave GT depth barely better than a
constant under the photometric loss; the datasets on disk come from ``render_scene``.
"""

from __future__ import annotations

import copy
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
import yaml
from helpers import level_camera_sample, texture_lookup
from torch.utils.data import DataLoader, Dataset, default_collate

from reflectdepth import geometry, io
from reflectdepth.data.synth.generate import render_scene
from reflectdepth.errors import UserError
from reflectdepth.losses import masked_mean, photometric_error, photometric_term
from reflectdepth.metrics import depth_metrics
from reflectdepth.networks.unet import DepthOutput
from reflectdepth.training import (
    DepthSystem,
    SegmentationSystem,
    complete_with_plane,
    config_keys,
    export_checkpoint,
    load_config,
    load_networks,
    silog_loss,
    train_depth,
    train_segmentation,
)
from reflectdepth.training.objective import DepthObjective
from reflectdepth.training.run import build_datamodule

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SMALL = {"width": 8, "batch_size": 2, "progress_bar": False, "num_sanity_val_steps": 0}


pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- scenes


def analytic_scene(width: int = 64, height: int = 32, seed: int = 0, darken: float = 0.7) -> dict:
    """A level camera at unit height over the water plane y = 1 (y down, camera heights).

    Fronto-parallel textured walls (a back wall and two boxes); real pixels see the walls or
    the water; a water pixel (u, v) shows the virtual camera's view (centre (0, 2, 0), same
    orientation, DESIGN §2) at row 2·cy − v, darkened. Returns a dataset-style sample.
    """
    rng = np.random.default_rng(seed)
    f = 0.58 * width
    cx, cy = (width - 1) / 2, (height - 1) / 2
    walls = [  # depth z, x range, top y, texture, texel size
        (25.0 + rng.uniform(-3, 3), -1e9, 1e9, -1e9, rng.random((3, 48, 48)), 4.0),
        (8.0 + rng.uniform(-1, 1), rng.uniform(-5, -3), rng.uniform(-1, 0), -1.5,
         rng.random((3, 48, 48)), 1.2),
        (14.0 + rng.uniform(-2, 2), rng.uniform(0.5, 1.5), rng.uniform(3, 5), -3.0,
         rng.random((3, 48, 48)), 1.6),
    ]  # fmt: skip
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rx, ry = (u - cx) / f, (v - cy) / f

    def render(centre_y: float) -> tuple[np.ndarray, np.ndarray]:
        best = np.full(u.shape, np.inf)
        colour = np.zeros((3, *u.shape), np.float32)
        for z, x0, x1, top, tex, texel in walls:
            x, y = z * rx, centre_y + z * ry
            hit = (x >= x0) & (x <= x1) & (y >= top) & (y <= 1.0) & (z < best)
            colour = np.where(hit[None], texture_lookup(tex, x + 100, y + 100, texel), colour)
            best = np.where(hit, z, best)
        return colour, best

    real, depth = render(0.0)
    z_water = np.where(ry > 0, 1.0 / np.maximum(ry, 1e-12), np.inf)
    water = z_water < depth
    virtual, _ = render(2.0)
    image = np.where(water[None], darken * virtual[:, ::-1], real)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    depth = np.where(water, z_water, depth)
    return level_camera_sample(image, depth, water, K, f"analytic_{seed}")


class _Repeat(Dataset):
    def __init__(self, samples: list[dict], length: int) -> None:
        self.samples, self.length = samples, length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        return self.samples[i % len(self.samples)]


def _fit(system: pl.LightningModule, samples: list[dict], steps: int, batch_size: int = 1) -> None:
    trainer = pl.Trainer(
        max_steps=steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        num_sanity_val_steps=0,
    )
    loader = DataLoader(_Repeat(samples, steps * batch_size), batch_size=batch_size)
    trainer.fit(system, train_dataloaders=loader)
    assert trainer.global_step == steps


def _write_dataset(root: Path, num: int, size=(64, 32), n_test: int = 2) -> Path:
    """``num`` render_scene scenes in the DESIGN §4 layout, the first ``n_test`` for test."""
    for sub in ("rgb", "depth", "mask", "splits"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    cameras, names = {}, []
    for i in range(num):
        scene = render_scene(100 + i, *size)
        name = f"scene_{i:02d}"
        io.write_image_png(root / "rgb" / f"{name}.png", scene.rgb)
        io.write_depth_png16(root / "depth" / f"{name}.png", scene.depth)
        io.write_mask_png(root / "mask" / f"{name}.png", scene.mask)
        cameras[name] = scene.camera_entry()
        names.append(name)
    io.write_json(root / "cameras.json", cameras)
    (root / "splits" / "test.txt").write_text("\n".join(names[:n_test]) + "\n")
    (root / "splits" / "train.txt").write_text("\n".join(names[n_test:]) + "\n")
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return _write_dataset(tmp_path_factory.mktemp("data"), 6)


# ----------------------------------------------------------------------------- config


def test_config_layers_and_typed_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("width: 16\nlr: 1.0e-3\nloss: ssim+l1\nsize: [128, 64]\n")
    cfg = load_config("depth", path, ["lr=2e-4", "gaussian=true", "size=96x48", "kernel=7"])
    assert (cfg.width, cfg.loss, cfg.gaussian, cfg.kernel) == (16, "ssim+l1", True, 7)
    assert cfg.lr == pytest.approx(2e-4) and isinstance(cfg.lr, float)
    assert cfg.size == [96, 48]
    assert load_config("depth", overrides={"max_depth": 80}).max_depth == 80.0
    held = build_datamodule(load_config("depth", overrides=["val_holdout=3"]), tmp_path)
    assert held.val_holdout == 3  # the config reaches the DataModule


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["widht=8"], "unknown depth config key.*widht.*valid keys: size, batch_size"),
        (["loss=ssim"], r"loss='ssim': expected one of \('passim\+l1'"),
        (["kernel=4"], "positive odd"),
        (["width=wide"], "width='wide': expected int"),
        (["noequals"], "expected key=value"),
        (["mask_source=predicted"], "needs seg_weights"),
        (["pe_cap=-0.1"], "pe_cap=-0.1: must be > 0"),
        (["pe_cap=high"], "pe_cap='high': expected a number > 0, auto or null"),
        (["val_holdout=-2"], "val_holdout=-2: must be >= 0"),
    ],
)
def test_config_errors_are_clear(overrides, message):
    with pytest.raises(UserError, match=message):
        load_config("depth", overrides=overrides)


def test_config_file_errors(tmp_path):
    with pytest.raises(UserError, match="config file not found"):
        load_config("segmentation", tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("dice_eps: 1\nloss: l1\n")  # a depth key in a segmentation config
    with pytest.raises(UserError, match=r"bad.yaml: unknown segmentation config key\(s\) loss"):
        load_config("segmentation", bad)


@pytest.mark.parametrize(
    "name",
    [
        "paper.yaml",
        "cpu.yaml",
        "cpu_gt.yaml",
        "cpu_reflection.yaml",
        "seg_paper.yaml",
        "seg_cpu.yaml",
    ],
)
def test_shipped_configs_load(name):
    kind = "segmentation" if name.startswith("seg_") else "depth"
    cfg = load_config(kind, CONFIGS / name)
    assert set(yaml.safe_load((CONFIGS / name).read_text())) <= set(config_keys(kind))
    if name.endswith("paper.yaml"):
        assert cfg.size == [1024, 512] and cfg.width == 64 and cfg.lr == pytest.approx(1e-4)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        # Trainer(...) raises MisconfigurationException for these
        (["check_val_every_n_epoch=null", "val_check_interval=0.5"], "every_n_epoch=null"),
        (["val_check_interval=1.5"], r"val_check_interval=1.5: set a fraction in \[0.0, 1.0\]"),
        (["limit_val_batches=-1"], "limit_val_batches=-1"),
        (["limit_train_batches=2.5"], "limit_train_batches=2.5"),
        (["max_steps=-5"], r"max_steps=-5: set -1 \(no limit\)"),
        # fit divides by zero
        (["check_val_every_n_epoch=0"], "check_val_every_n_epoch=0: set an int >= 1, or null"),
        (["val_check_interval=0"], "val_check_interval=0: set a number of batches >= 1"),
        # fit raises ValueError: more batches between validations than an epoch has
        (["val_check_interval=10", "limit_train_batches=5"], "val_check_interval=10 > limit_train"),
        # ours
        (["checkpoint_every_n_steps=-1"], "checkpoint_every_n_steps=-1"),
        (["num_sanity_val_steps=-3"], "num_sanity_val_steps=-3"),
    ],
)
def test_trainer_combinations_lightning_rejects_are_config_errors(overrides, message):
    with pytest.raises(UserError, match=message):
        load_config("depth", overrides=overrides)


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["check_val_every_n_epoch=null", "val_check_interval=500"],
        ["val_check_interval=0.0"],
        ["val_check_interval=2.0"],
        ["val_check_interval=10", "limit_train_batches=5", "limit_val_batches=0"],
        ["val_check_interval=10", "limit_train_batches=5", "check_val_every_n_epoch=null"],
        ["num_sanity_val_steps=-1", "max_steps=0", "limit_train_batches=0"],
    ],
)
def test_trainer_combinations_we_accept_build_a_trainer(overrides, tmp_path):
    from reflectdepth.training import build_trainer

    cfg = load_config("depth", overrides=[*overrides, "accelerator=cpu", "progress_bar=false"])
    assert isinstance(build_trainer(cfg, tmp_path, "depth", logger=False), pl.Trainer)


def test_float_val_check_interval_without_epochs_is_one_clear_line(dataset, tmp_path, capsys):
    """configs/cpu_reflection.yaml validates every 500 batches (check_val_every_n_epoch: null);
    a fraction of an epoch there used to end in Lightning's MisconfigurationException."""
    from reflectdepth.cli import main

    config = CONFIGS / "cpu_reflection.yaml"
    pattern = "val_check_interval=1.0 with check_val_every_n_epoch=null: set val_check_interval"
    with pytest.raises(UserError, match=pattern):
        load_config("depth", config, ["val_check_interval=1.0"])
    out = tmp_path / "run"
    code = main(["train-depth", "--data", str(dataset), "--out", str(out), "--config",
                 str(config), "val_check_interval=1.0"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1
    assert "val_check_interval" in err[0] and "check_val_every_n_epoch" in err[0]
    assert "internal error" not in err[0] and not out.exists()


# ----------------------------------------------------------------------------- pieces


def test_complete_with_plane_fills_water_with_exact_plane_depth():
    K = geometry.default_intrinsics(32, 16)
    depth = torch.full((1, 1, 16, 32), 7.0)
    mask = torch.zeros(1, 1, 16, 32)
    mask[..., 4:, :] = 1.0  # rows 4..7 are at/above the horizon (cy = 7.5): no hit
    normal, distance = torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([2.0])
    out = complete_with_plane(depth, mask, normal, distance, K)
    rows = torch.arange(16, dtype=torch.float32)[:, None].expand(16, 32)
    below = rows > 7.5
    exact = 2.0 * K[0, 1, 1] / (rows - 7.5)  # z = d / (n·r) with n·r = (v - cy)/fy
    torch.testing.assert_close(out[0, 0][below], exact[below])
    assert (out[0, 0][~below] == 7.0).all()


def test_silog_loss_is_scale_invariant_with_lambda_one():
    gt = torch.rand(2, 1, 8, 8) * 10 + 1
    valid = torch.ones_like(gt, dtype=torch.bool)
    assert silog_loss(3.0 * gt, gt, valid, lam=1.0) < 1e-3
    assert silog_loss(3.0 * gt, gt, valid, lam=0.85) > 0.3
    assert silog_loss(gt * torch.exp(torch.randn_like(gt)), gt, valid, lam=1.0) > 0.5


def _pe_maps(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A photometric error map in [0, 0.6], a random valid set, water on the bottom rows."""
    gen = torch.Generator().manual_seed(seed)
    pe = 0.6 * torch.rand(2, 1, 8, 12, generator=gen)
    valid = (torch.rand(2, 1, 8, 12, generator=gen) < 0.6).float()
    keep = torch.ones_like(pe)
    keep[..., 6:, :] = 0.0  # water
    return pe, valid, keep


def test_pe_cap_charges_invalid_pixels_exactly_the_cap():
    cap = 0.33
    pe, valid, keep = _pe_maps()
    n = keep.sum()
    # (a) one invalid non-water pixel among perfect matches costs exactly cap / N
    loss, frac = photometric_term(
        torch.zeros_like(pe),
        torch.ones_like(pe).index_put_(
            (torch.tensor([0]), torch.tensor([0]), torch.tensor([2]), torch.tensor([3])),
            torch.tensor(0.0),
        ),
        keep,
        cap,
    )
    assert float(loss) == pytest.approx(cap / float(n), rel=1e-6)
    assert float(frac) == pytest.approx(1 / float(n), rel=1e-6)
    # no valid pixel at all (even with NaN errors there): the loss is the cap
    loss, frac = photometric_term(torch.full_like(pe, float("nan")), 0 * valid, keep, cap)
    assert float(loss) == pytest.approx(cap) and float(frac) == 1.0
    # the general map: min(pe, cap) on valid, cap on invalid, over ALL non-water pixels
    loss, frac = photometric_term(pe, valid, keep, cap)
    ok = (valid * keep) > 0.5
    expected = (pe.clamp(max=cap)[ok].sum() + cap * (keep.sum() - ok.sum())) / n
    torch.testing.assert_close(loss, expected)
    capped = (~ok | (pe >= cap)) & (keep > 0.5)
    assert float(frac) == pytest.approx(float(capped.sum() / n))
    assert 0.3 < float(frac) < 0.9  # the random map has both kinds


def test_pe_cap_loss_cannot_be_lowered_by_invalidating_a_pixel():
    cap = 0.33
    pe, valid, keep = _pe_maps(seed=1)
    base, _ = photometric_term(pe, valid, keep, cap)
    base_old, _ = photometric_term(pe, valid, keep, None)
    ok = ((valid * keep) > 0.5).flatten()
    lowered_old = 0
    for i in torch.nonzero(ok).flatten().tolist():
        fewer = valid.clone().flatten()
        fewer[i] = 0.0
        fewer = fewer.view_as(valid)
        new, _ = photometric_term(pe, fewer, keep, cap)
        assert float(new) >= float(base) - 1e-7
        # and exactly by (cap - min(pe, cap)) / N
        gain = (cap - min(float(pe.flatten()[i]), cap)) / float(keep.sum())
        assert float(new - base) == pytest.approx(gain, abs=1e-6)
        lowered_old += float(photometric_term(pe, fewer, keep, None)[0]) < float(base_old)
    assert lowered_old > 3  # the uncapped mean over valid pixels *can* be lowered this way
    # gradient: 1/N where the match beats the cap, 0 where capped or invalid
    pe_grad = pe.clone().requires_grad_(True)
    photometric_term(pe_grad, valid, keep, cap)[0].backward()
    live = ((valid * keep) > 0.5) & (pe < cap)
    torch.testing.assert_close(pe_grad.grad, live.float() / keep.sum())


def test_pe_cap_none_is_the_previous_loss_and_the_cap_is_logged():
    batch = default_collate([analytic_scene(seed=3), analytic_scene(seed=4)])
    pe, valid, keep = _pe_maps(seed=2)
    loss, frac = photometric_term(pe, valid, keep, None)
    assert frac is None
    torch.testing.assert_close(loss, masked_mean(pe, valid * keep))
    outs = {}
    for cap in (None, 0.33, "auto"):
        pl.seed_everything(0, verbose=False)
        system = DepthSystem(load_config("depth", overrides={**SMALL, "pe_cap": cap}))
        with torch.no_grad():
            outs[cap] = system.shared_step(batch)
    out = outs[None]
    keep = 1.0 - out["mask"]
    pe = photometric_error(batch["image"] * keep, out["warped"] * keep, "passim+l1", 0.75, 5)
    torch.testing.assert_close(out["photometric"], masked_mean(pe, out["valid"] * keep))
    assert "capped_frac" not in out
    capped = outs[0.33]
    torch.testing.assert_close(capped["warped"], out["warped"])  # same nets (same seed)
    expected, frac = photometric_term(pe, out["valid"], keep, 0.33)
    torch.testing.assert_close(capped["photometric"], expected)
    assert float(capped["capped_frac"]) == pytest.approx(float(frac))
    assert 0.0 < float(frac) < 1.0 and float(capped["photometric"]) <= 0.33
    auto = outs["auto"]
    assert 0.0 < float(auto["pe_cap"]) < 1.0 and "capped_frac" in auto
    assert load_config("depth", overrides=["pe_cap=auto"]).pe_cap == "auto"
    assert load_config("depth", overrides=["pe_cap=1"]).pe_cap == 1.0


def test_occlusion_option_drops_the_pixels_the_predicted_depth_hides():
    """``occlusion: true`` scores the warp's valid set minus the z-buffer-occluded pixels of
    the network's own depth, with the same networks otherwise; the depth predicted on the
    water (here the plane's, which would hide every reflection behind the mirror itself)
    takes no part in the z-buffer."""
    batch = default_collate([analytic_scene(seed=3), analytic_scene(seed=4)])
    # the scene's true depth (boxes in front of a wall; the plane on the water) in place of an
    # untrained net's flat one
    true_depth = batch["depth"]
    assert bool((true_depth * batch["mask"] > 0).any())

    class TrueDepth(torch.nn.Module):
        def forward(self, image, mask):
            zeros = torch.zeros_like(true_depth)
            return DepthOutput(true_depth, zeros, [true_depth], [zeros])

    outs = {}
    for occlusion in (False, True):
        pl.seed_everything(0, verbose=False)
        overrides = {**SMALL, "occlusion": occlusion, "smoothness": 0.0}
        system = DepthSystem(load_config("depth", overrides=overrides))
        system.depth_net = TrueDepth()
        with torch.no_grad():
            outs[occlusion] = system.shared_step(batch)
    plain, aware = outs[False], outs[True]
    torch.testing.assert_close(aware["depth"], plain["depth"])
    pose, dry = plain["pose"], 1.0 - batch["mask"]
    visible = geometry.reflection_visibility(
        true_depth * dry, batch["K"], pose["R"], pose["t"], valid=plain["valid"] * dry
    )
    torch.testing.assert_close(aware["valid"], plain["valid"] * dry * visible.float())
    assert float(aware["valid_frac"]) < float(plain["valid_frac"])
    assert float(aware["valid_frac"]) > 0.5 * float(plain["valid_frac"])


def rendered_sample(seed: int, family: str) -> dict:
    """A tilted camera over calm water (render_scene), as a dataset sample."""
    s = render_scene(seed, 256, 128, family=family, pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
    return {
        "image": torch.from_numpy(s.rgb).permute(2, 0, 1).float() / 255.0,
        "depth": torch.from_numpy(s.depth)[None],
        "mask": torch.from_numpy(s.mask.astype(np.float32))[None],
        "K": torch.from_numpy(s.K).float(),
        "plane_normal": torch.from_numpy(s.plane_normal).float(),
        "plane_distance": torch.tensor(float(s.plane_distance)),
        "has_plane": torch.tensor(True),
        "camera_height": torch.tensor(float(s.camera_height)),
        "name": f"rendered_{seed}",
    }


def test_pose_source_reflection_warps_with_the_reflection_plane():
    """``pose_source: reflection``: the warp's pose is the mirror pose of the plane the
    reflection gives (near the true tilted plane, far from the pose net's level start), at
    unit distance and without gradient; estimates are cached; predictors of such a model
    default to the reflection plane."""
    batch = default_collate([rendered_sample(2, "pond"), rendered_sample(3, "river")])
    system = DepthSystem(load_config("depth", overrides={**SMALL, "pose_source": "reflection"}))
    out = system.shared_step(batch)
    normal, truth = out["pose"]["normal"], batch["plane_normal"]
    errors = torch.rad2deg(torch.arccos((normal * truth).sum(1).clamp(max=1.0)))
    level = torch.rad2deg(torch.arccos(truth[:, 1].clamp(max=1.0)))
    assert bool((errors < 1.0).all()) and bool((level > 6.0).all())
    R, t = geometry.mirror_pose(normal, torch.ones(2))
    torch.testing.assert_close(out["pose"]["R"], R)
    torch.testing.assert_close(out["pose"]["t"], t)
    assert not out["pose"]["R"].requires_grad and len(system.objective.reflection_normals) == 2
    out["loss"].backward()  # the depth net still learns through the warp
    assert any(p.grad is not None for p in system.depth_net.parameters())
    system.shared_step(batch)
    assert len(system.objective.reflection_normals) == 2  # cached
    with pytest.raises(UserError, match="pose_source=reflection is for supervision=self"):
        load_config("depth", overrides={"pose_source": "reflection", "supervision": "gt"})


# ----------------------------------------------------------------------------- depth steps


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"multiscale": True, "pe_cap": "auto", "loss": "ssim+l1"},
        {"pose_supervision": "gt", "pose_weight": 0.5, "pe_cap": 0.3},
        {"supervision": "gt"},
    ],
)
def test_the_objective_alone_is_the_systems_shared_step(overrides):
    """DepthObjective, a fresh one on copies of a DepthSystem's networks (no Lightning
    module), gives exactly the loss, its terms and their gradients of ``shared_step``."""
    batch = default_collate([analytic_scene(seed=3), analytic_scene(seed=4)])
    system = DepthSystem(load_config("depth", overrides={**SMALL, **overrides}))
    nets = copy.deepcopy(system.depth_net), copy.deepcopy(system.pose_net)
    expected = system.shared_step(batch)
    got = DepthObjective(system.cfg)(*nets, batch)
    assert set(got) == set(expected)
    terms = ("loss", "depth", "photometric", "smoothness", "valid_frac", "capped_frac", "pe_cap")
    for key in (*terms, "silog", "pose_loss"):
        if key in expected:
            assert torch.equal(got[key], expected[key]), key
    expected["loss"].backward()
    got["loss"].backward()
    for ours, theirs in zip(nets[0].parameters(), system.depth_net.parameters(), strict=True):
        assert torch.equal(ours.grad, theirs.grad)


@pytest.mark.parametrize("pose", ["free", "mirror"])
@pytest.mark.parametrize("loss", ["l1", "ssim+l1", "passim+l1"])
def test_one_step_per_loss_and_pose_head_updates_both_networks(loss, pose):
    cfg = load_config("depth", overrides={**SMALL, "loss": loss, "pose": pose, "multiscale": True})
    system = DepthSystem(cfg)
    depth_before = [p.detach().clone() for p in system.depth_net.parameters()]
    pose_before = [p.detach().clone() for p in system.pose_net.parameters()]
    _fit(system, [analytic_scene(seed=0), analytic_scene(seed=1)], steps=1, batch_size=2)
    changed = lambda new, old: sum(not torch.equal(a, b) for a, b in zip(new, old, strict=True))  # noqa: E731
    assert changed(system.depth_net.parameters(), depth_before) > len(depth_before) // 2
    assert changed(system.pose_net.parameters(), pose_before) >= 2  # at least the last layer


def test_gt_supervision_step_and_validation_metrics():
    cfg = load_config("depth", overrides={**SMALL, "supervision": "gt"})
    system = DepthSystem(cfg)
    assert system.pose_net is None
    before = [p.detach().clone() for p in system.depth_net.parameters()]
    _fit(system, [analytic_scene(seed=2)], steps=2)
    assert any(
        not torch.equal(a, b) for a, b in zip(system.depth_net.parameters(), before, strict=True)
    )
    batch = default_collate([analytic_scene(seed=2)])
    system.eval()
    with torch.no_grad():
        out = system.shared_step(batch)
        completed = system.completed_depth(batch, out)
    water = batch["mask"] > 0.5
    # the oracle plane at unit distance is exact on the water (camera height 1 here)
    torch.testing.assert_close(completed[water], batch["depth"][water], rtol=1e-4, atol=1e-4)


def test_gt_pose_supervision_learns_a_tilted_plane():
    """pose_supervision=gt regresses the GT plane: a tilted target normal is approached."""
    cfg = load_config(
        "depth",
        overrides={
            **SMALL,
            "supervision": "gt",
            "pose_supervision": "gt",
            "pose_optimizer": "adam",
            "pose_lr": 1e-3,
        },
    )
    system = DepthSystem(cfg)
    assert system.pose_net is not None
    p, r = np.radians(8.0), np.radians(2.0)
    target = torch.tensor([-np.sin(r), np.cos(r) * np.cos(p), np.cos(r) * np.sin(p)]).float()
    samples = [{**analytic_scene(seed=s), "plane_normal": target} for s in (3, 4)]

    def error_deg() -> float:
        system.eval()
        with torch.no_grad():
            out = system.shared_step(default_collate(samples))
        assert out["pose_loss"] > 0
        cos = (out["pose"]["normal"] * target).sum(dim=1).clamp(-1, 1)
        return float(torch.rad2deg(torch.acos(cos)).mean())

    before = error_deg()
    _fit(system, samples, steps=30, batch_size=2)
    after = error_deg()
    assert before > 7.0  # the untrained head predicts the level plane
    assert after < 0.4 * before


def test_gt_pose_supervision_adds_the_plane_term_to_the_photometric_loss():
    overrides = {**SMALL, "pose_supervision": "gt", "pose_weight": 0.5}
    system = DepthSystem(load_config("depth", overrides=overrides))
    sample = analytic_scene(seed=5)
    p = np.radians(5.0)
    sample["plane_normal"] = torch.tensor([0.0, np.cos(p), np.sin(p)]).float()
    out = system.shared_step(default_collate([sample]))
    # the untrained mirror head predicts the level plane: chord 2 sin(2.5 deg)
    assert float(out["pose_loss"]) == pytest.approx(2 * np.sin(np.radians(2.5)), rel=1e-3)
    expected = out["photometric"] + 1e-3 * out["smoothness"] + 0.5 * out["pose_loss"]
    torch.testing.assert_close(out["loss"], expected)


def test_degenerate_pose_raises_a_clear_error(monkeypatch):
    system = DepthSystem(load_config("depth", overrides=SMALL))
    real_forward = system.pose_net.forward

    def nan_pose(real, virtual):
        out = real_forward(real, virtual)
        return {**out, "t": out["t"] * float("nan")}

    monkeypatch.setattr(system.pose_net, "forward", nan_pose)
    with pytest.raises(FloatingPointError, match="PoseNet output t is not finite.*pose_lr"):
        system.shared_step(default_collate([analytic_scene()]))


def _evaluate(system: DepthSystem, batch: dict) -> tuple[float, float]:
    system.eval()
    with torch.no_grad():
        out = system.shared_step(batch)
    system.train()
    non_water = batch["mask"] < 0.5
    return float(out["photometric"]), depth_metrics(out["depth"], batch["depth"], non_water)[
        "abs_rel"
    ]


def test_self_supervised_overfit_lowers_photometric_loss_and_abs_rel():
    pl.seed_everything(0, verbose=False)
    sample = analytic_scene(seed=0)
    cfg = load_config("depth", overrides={**SMALL, "batch_size": 1, "lr": 1e-3, "smoothness": 1e-2})
    system = DepthSystem(cfg)
    batch = default_collate([sample])
    photo0, abs_rel0 = _evaluate(system, batch)
    _fit(system, [sample], steps=150)
    photo1, abs_rel1 = _evaluate(system, batch)
    assert photo1 < 0.8 * photo0
    assert abs_rel0 > 0.4  # the untrained, constant-depth prediction
    assert abs_rel1 < 0.5 * abs_rel0


def test_segmentation_overfits_a_few_images_to_dice_above_0_9():
    pl.seed_everything(0, verbose=False)
    samples = []
    for seed in range(4):
        scene = render_scene(200 + seed, 64, 32)
        samples.append(
            {
                "image": torch.from_numpy(scene.rgb).permute(2, 0, 1).float() / 255.0,
                "mask": torch.from_numpy(scene.mask.astype(np.float32))[None],
            }
        )
    system = SegmentationSystem(load_config("segmentation", overrides={**SMALL, "lr": 1e-2}))
    _fit(system, samples, steps=120, batch_size=4)
    batch = default_collate(samples)
    system.eval()
    with torch.no_grad():
        prob = system(batch["image"])
    hard = (prob > 0.5).float()
    dice = 2 * (hard * batch["mask"]).sum() / (hard.sum() + batch["mask"].sum())
    assert dice > 0.9


# ----------------------------------------------------------------------------- entry points


class _KillAt(pl.Callback):
    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step:
            raise RuntimeError("killed")


def _ckpt_step(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=True)["global_step"])


def test_killed_run_resumes_from_last_checkpoint_at_the_same_step(dataset, tmp_path):
    out = tmp_path / "run"
    overrides = {**SMALL, "max_steps": 7, "checkpoint_every_n_steps": 2, "limit_val_batches": 0}
    with pytest.raises(RuntimeError, match="killed"):
        train_depth(dataset, out, overrides=overrides, logger=False, callbacks=[_KillAt(5)])
    assert _ckpt_step(out / "last.ckpt") == 4  # the last periodic save before the kill
    with pytest.raises(UserError, match="already holds a run"):
        train_depth(dataset, out, overrides=overrides, logger=False)

    class Record(pl.Callback):
        def __init__(self) -> None:
            self.steps: list[int] = []

        def on_train_batch_start(self, trainer, *args) -> None:
            self.steps.append(trainer.global_step)

    record = Record()
    train_depth(dataset, out, overrides={"max_steps": 7}, resume=True, logger=False,
                callbacks=[record])  # fmt: skip
    assert record.steps == [4, 5, 6]  # continues at the saved step, config from the run folder
    assert _ckpt_step(out / "last.ckpt") == 7
    with pytest.raises(UserError, match="nothing to resume"):
        train_depth(dataset, tmp_path / "other", resume=True)


def test_entry_points_write_config_checkpoints_and_exports(dataset, tmp_path):
    seg_out = tmp_path / "seg"
    best = train_segmentation(dataset, seg_out, overrides={**SMALL, "max_epochs": 2})
    assert best == seg_out / "best.ckpt" and best.is_file() and (seg_out / "last.ckpt").is_file()
    saved = yaml.safe_load((seg_out / "config.yaml").read_text())
    assert saved["width"] == 8 and saved["max_epochs"] == 2 and "dice_eps" in saved
    metrics = (next((seg_out / "csv").glob("version_*")) / "metrics.csv").read_text()
    assert "val/dice_loss" in metrics and "val/recall" in metrics
    nets, config = load_networks(seg_out / "model.safetensors")
    assert set(nets) == {"segmentation"} and config["kind"] == "segmentation"

    config_file = tmp_path / "depth.yaml"
    config_file.write_text(yaml.safe_dump({**SMALL, "max_epochs": 1, "pose": "free"}))
    depth_out = tmp_path / "depth"
    overrides = [
        "mask_source=predicted",
        f"seg_weights={seg_out / 'model.safetensors'}",
        "log_every_n_steps=1",
    ]
    train_depth(dataset, depth_out, config=config_file, overrides=overrides)
    saved = yaml.safe_load((depth_out / "config.yaml").read_text())
    assert saved["pose"] == "free" and saved["mask_source"] == "predicted"
    metrics = (next((depth_out / "csv").glob("version_*")) / "metrics.csv").read_text()
    for key in (
        "train/photometric",
        "train/valid_frac",
        "val/entire/abs_rel",
        "val/non_reflective/abs_rel",
        "val/water/abs_rel",
        "val/normal_error_deg",
    ):
        assert key in metrics, key  # fmt: skip
    assert list((depth_out / "tensorboard").glob("version_*/events.*"))

    nets, config = load_networks(depth_out / "model")
    assert set(nets) == {"depth", "pose", "segmentation"}
    assert config["train_config"]["pose"] == "free" and config["checkpoint"] == "best.ckpt"
    system = DepthSystem.load_from_checkpoint(depth_out / "best.ckpt", weights_only=True)
    system.eval()
    image = torch.rand(1, 3, 32, 64)
    mask = torch.zeros(1, 1, 32, 64)
    with torch.no_grad():
        torch.testing.assert_close(nets["depth"](image, mask).depth, system(image, mask))
    # the final state instead of the best one, on request
    path = export_checkpoint(depth_out, "last.ckpt")
    assert path == depth_out / "last" / "model.safetensors"
    last_nets, last_config = load_networks(path)
    assert set(last_nets) == {"depth", "pose", "segmentation"}
    assert last_config["checkpoint"] == "last.ckpt"
    last = DepthSystem.load_from_checkpoint(depth_out / "last.ckpt", weights_only=True).eval()
    with torch.no_grad():
        torch.testing.assert_close(last_nets["depth"](image, mask).depth, last(image, mask))
    with pytest.raises(UserError, match="nope.ckpt"):
        export_checkpoint(depth_out, "nope.ckpt")
    (depth_out / "bad.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="bad.ckpt"):
        export_checkpoint(depth_out, "bad.ckpt")


def test_init_weights_starts_from_an_export_and_rejects_a_mismatch(tiny_model, tmp_path):
    from reflectdepth.training.export import export_networks, load_networks

    nets, _ = load_networks(tiny_model)
    overrides = {**SMALL, "width": 4, "init_weights": str(tiny_model)}
    system = DepthSystem(load_config("depth", overrides=overrides))
    for name, net in (("depth", system.depth_net), ("pose", system.pose_net)):
        for key, value in nets[name].state_dict().items():
            assert torch.equal(net.state_dict()[key], value), (name, key)
    with pytest.raises(UserError, match="init_weights: .*depth network does not match"):
        DepthSystem(load_config("depth", overrides={**overrides, "width": 8}))
    seg = SegmentationSystem(load_config("segmentation", overrides=overrides))
    for key, value in nets["segmentation"].state_dict().items():
        assert torch.equal(seg.net.state_dict()[key], value), key
    with pytest.raises(UserError, match="init_weights: .*segmentation network does not match"):
        SegmentationSystem(load_config("segmentation", overrides={**overrides, "width": 8}))
    depth_only = export_networks(tmp_path / "depth_only", {"depth": nets["depth"]}, {})
    with pytest.raises(UserError, match="holds no segmentation network"):
        SegmentationSystem(
            load_config("segmentation", overrides={**overrides, "init_weights": str(depth_only)})
        )


# ----------------------------------------------------------------------------- augmentation


def test_networks_see_the_augmented_image_and_the_loss_the_clean_one():
    batch = default_collate([analytic_scene(seed=3), analytic_scene(seed=4)])
    pl.seed_everything(0, verbose=False)
    system = DepthSystem(load_config("depth", overrides=SMALL))
    seen = {}
    system.depth_net.register_forward_hook(lambda m, args, out: seen.update(depth=args[0]))
    system.pose_net.register_forward_hook(lambda m, args, out: seen.update(pose=args[0]))
    with torch.no_grad():
        clean = system.shared_step(batch)
        assert seen["depth"] is batch["image"]
        aug = {**batch, "image_aug": 1.0 - batch["image"]}  # a drastic "augmentation"
        out = system.shared_step(aug)
    assert seen["depth"] is aug["image_aug"]
    keep = 1.0 - out["mask"]
    torch.testing.assert_close(seen["pose"], aug["image_aug"] * keep)  # PoseNet's I_real
    # the loss compares the CLEAN photo with its reflection warped by the new depth
    torch.testing.assert_close(out["real"], batch["image"] * keep)
    pe = photometric_error(batch["image"] * keep, out["warped"] * keep, "passim+l1", 0.75, 5)
    torch.testing.assert_close(out["photometric"], masked_mean(pe, out["valid"] * keep))
    assert not torch.equal(out["depth"], clean["depth"])  # the nets did get the other input


def test_photometric_aug_config_reaches_the_training_dataset_only(dataset):
    from reflectdepth.training.run import build_datamodule

    cfg = load_config("depth", overrides={**SMALL, "photometric_aug": 1.0, "size": [64, 32]})
    dm = build_datamodule(cfg, dataset)
    dm.setup("fit")
    train, val = dm.datasets["train"][0], dm.datasets["val"][0]
    assert "image_aug" in train and "image_aug" not in val
    assert train["image_aug"].shape == train["image"].shape
    assert not torch.equal(train["image_aug"], train["image"])
    with pytest.raises(UserError, match="photometric_aug"):
        load_config("depth", overrides={"photometric_aug": 1.5})
