"""Synthetic generator: determinism, ground truth against DESIGN.md §2, the written layout.

The physical check warps the reflection with the GT depth and the GT mirror pose
(``geometry.reflection_warp``) and scores it against the real pixels with PASSIM. The paper's
warp knows nothing about occlusion: a real pixel whose mirror image is hidden behind something
nearer in the reflection (common: the virtual camera looks from below the water) samples that
nearer thing. Two occlusion-aware scores are therefore reported beside the plain "valid" one
(``reflectdepth.data.synth.check``): the warp's own ``occlusion=True`` valid set (a z-buffer
of the GT depth in the virtual camera, ``geometry.reflection_visibility`` — no generator
internals), which carries the 0.9 bound, and the generator's exact visibility (it returns the
virtual-camera depth of what each water pixel reflects, ``reflection_depth``), which checks
that z-buffer.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from reflectdepth.data.synth import (
    FAMILIES,
    FAMILIES_V2,
    render_scene,
    scene_name,
    scene_seed,
    split_names,
    write_dataset,
)
from reflectdepth.data.synth.check import reflection_scores
from reflectdepth.errors import UserError

# ----------------------------------------------------------------------------- helpers


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """The warps here are small; extra torch threads only fight the machine's other work."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _plane_depth_np(K: np.ndarray, n: np.ndarray, d: float, h: int, w: int) -> np.ndarray:
    """z = d / (n·r), r = K⁻¹[u, v, 1] (DESIGN.md §2), 0 where the ray misses the plane."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    r = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    nr = n @ r
    return np.where(nr > 1e-9, d / np.where(nr > 1e-9, nr, 1.0), 0.0).reshape(h, w)


# ----------------------------------------------------------------------------- single scenes


def test_render_is_deterministic_and_seeds_differ():
    a = render_scene(7, 128, 64)
    b = render_scene(7, 128, 64)
    c = render_scene(8, 128, 64)
    assert np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.mask, b.mask)
    assert a.camera_entry() == b.camera_entry()
    assert not np.array_equal(a.rgb, c.rgb)
    assert a.camera_height != c.camera_height


def test_scene_seeds_are_distinct_and_stable():
    seeds = {scene_seed(0, i) for i in range(200)} | {scene_seed(1, i) for i in range(200)}
    assert len(seeds) == 400
    assert scene_seed(3, 5) == scene_seed(3, 5)


@pytest.mark.parametrize(
    ("family", "generator"), [(f, 1) for f in FAMILIES] + [(f, 2) for f in FAMILIES_V2]
)
def test_ground_truth_follows_design_geometry(family, generator):
    s = render_scene(11, 128, 64, generator=generator, family=family)
    h, w = s.depth.shape
    assert s.rgb.shape == (h, w, 3) and s.rgb.dtype == np.uint8
    assert s.depth.dtype == np.float32 and s.mask.dtype == bool
    # intrinsics: square pixels, centred principal point, focal length from the hfov
    assert s.K[0, 0] == pytest.approx(s.K[1, 1])
    assert s.K[0, 2] == pytest.approx((w - 1) / 2) and s.K[1, 2] == pytest.approx((h - 1) / 2)
    assert s.K[0, 0] == pytest.approx(0.5 * w / np.tan(np.radians(s.hfov_deg) / 2))
    # plane: unit normal towards the water, d = camera height, n = R_cam·(world down)
    assert np.linalg.norm(s.plane_normal) == pytest.approx(1.0)
    assert s.plane_distance == pytest.approx(s.camera_height)
    p, r = np.radians(s.pitch_deg), np.radians(s.roll_deg)
    expected = [np.sin(r) * np.cos(p), np.cos(r) * np.cos(p), -np.sin(p)]  # down: n_z > 0
    assert s.plane_normal == pytest.approx(expected, abs=1e-9)
    # water depth = plane depth z = d/(n·r)
    plane = _plane_depth_np(s.K, s.plane_normal, s.plane_distance, h, w)
    water = s.mask
    assert water.any()
    abs_rel = np.abs(s.depth[water] - plane[water]) / plane[water]
    assert abs_rel.mean() < 0.005, abs_rel.mean()
    # every other pixel: sky (0) or a solid point within (0, 120] m
    solid = ~water & (s.depth > 0)
    assert solid.any()
    assert s.depth[~water].min() >= 0 and s.depth.max() <= 120.0
    assert (s.depth[water] > 0).all()


def test_camera_parameters_vary_within_the_documented_ranges():
    scenes = [render_scene(100 + i, 64, 32) for i in range(10)]
    h = [s.camera_height for s in scenes]
    assert min(h) >= 1.5 and max(h) <= 15.0 and np.std(h) > 0.5
    assert all(-15.0 <= s.pitch_deg <= 3.0 for s in scenes)
    assert all(abs(s.roll_deg) <= 3.0 for s in scenes)
    assert all(55.0 <= s.hfov_deg <= 80.0 for s in scenes)
    assert len({s.family for s in scenes}) >= 3
    assert len({s.sunny for s in scenes}) == 2


def test_water_covers_a_sensible_fraction():
    fractions = [render_scene(200 + i, 128, 64).mask.mean() for i in range(8)]
    assert all(0.1 <= f <= 0.8 for f in fractions), fractions
    assert 0.2 <= float(np.mean(fractions)) <= 0.6, fractions


def test_reflection_reproduces_real_pixels_on_calm_water(record_property):
    """Warping with GT depth and GT mirror pose reproduces the real view; wrong planes don't.

    Low camera (2 m, level): the viewpoint of WRS and of a boat, where most of the shore
    is seen in the reflection."""
    results = []
    for i, family in enumerate(FAMILIES):
        s = render_scene(
            40 + i, 384, 192, family=family, ripple=0.0, camera_height=2.0, pitch_deg=-2.0
        )
        true = reflection_scores(s)
        near = reflection_scores(s, 0.7)
        far = reflection_scores(s, 1.4)
        results.append((family, true, near["passim_valid"], far["passim_valid"]))
    keys = ("passim_aware", "passim_visible", "passim_valid", "found_fraction")
    keys += ("aware_fraction", "visible_fraction", "aware_precision", "aware_recall")
    summary = {k: float(np.mean([r[1][k] for r in results])) for k in keys}
    summary["passim_valid_0.7d"] = float(np.mean([r[2] for r in results]))
    summary["passim_valid_1.4d"] = float(np.mean([r[3] for r in results]))
    for key, value in summary.items():
        record_property(key, round(value, 4))
    detail = "; ".join(
        f"{f}: aware {t['passim_aware']:.3f} vis {t['passim_visible']:.3f} "
        f"valid {t['passim_valid']:.3f} "
        f"0.7d {a:.3f} 1.4d {b:.3f} found {t['found_fraction']:.2f}"
        for f, t, a, b in results
    )
    print(f"\nreflection consistency {summary}\n{detail}")
    # the bound, on the occlusion-aware warp's valid pixels (GT depth only)
    assert summary["passim_aware"] > 0.9, (summary, detail)
    assert summary["passim_visible"] > 0.9, (summary, detail)
    # the z-buffer keeps what is truly visible and drops what is not
    assert summary["aware_precision"] > 0.9 and summary["aware_recall"] > 0.85, summary
    assert summary["passim_aware"] > summary["passim_valid"] + 0.05, (summary, detail)
    assert summary["found_fraction"] > 0.5, (summary, detail)
    for _, true, near, far in results:
        assert true["passim_valid"] > max(near, far) + 0.2, (summary, detail)


def test_wrong_plane_scores_lower_from_a_high_camera():
    s = render_scene(5, 256, 128, family="town", ripple=0.0, camera_height=8.0, pitch_deg=-8.0)
    true = reflection_scores(s)["passim_valid"]
    assert true > reflection_scores(s, 0.7)["passim_valid"] + 0.2
    assert true > reflection_scores(s, 1.4)["passim_valid"] + 0.2


def test_ripples_move_the_reflection_but_not_the_ground_truth():
    calm = render_scene(3, 256, 128, family="lake", ripple=0.0, camera_height=2.5)
    rough = render_scene(3, 256, 128, family="lake", ripple=0.006, camera_height=2.5)
    assert np.array_equal(calm.depth, rough.depth)
    assert np.array_equal(calm.mask, rough.mask)
    diff = np.abs(calm.rgb.astype(np.float32) - rough.rgb.astype(np.float32)).mean(2)
    # exposure is automatic, so dry pixels may shift by a level or so; the water far more
    assert diff[calm.mask].mean() > 3 * diff[~calm.mask].mean() + 1.0
    assert reflection_scores(calm)["passim_valid"] > reflection_scores(rough)["passim_valid"]


def test_rejects_unknown_family():
    with pytest.raises(ValueError, match="family"):
        render_scene(0, 64, 32, family="ocean")
    with pytest.raises(ValueError, match="generator version 1"):
        render_scene(0, 64, 32, family="canal")  # version 2's family
    with pytest.raises(ValueError, match="generator"):
        render_scene(0, 64, 32, generator=3)


# sha256 (first 16 hex digits) of rgb + depth + mask bytes of render_scene(3, 96, 48,
# family=F), computed with the generator of commit 2db492f (before version 2 existed)
V1_SCENES = {
    "lake": "60eb4657b5252774",
    "town": "b8c4101f04e061c6",
    "pond": "a39d3fc39934a681",
    "river": "1802cf7747b1a9b5",
}


@pytest.mark.parametrize("family", FAMILIES)
def test_generator_version_1_renders_the_scenes_it_always_rendered(family):
    """Every accuracy figure up to December 2026 was measured on version 1's scenes; the
    default stays version 1 and its scenes stay bit-identical (same draws, same pixels)."""
    import hashlib

    s = render_scene(3, 96, 48, family=family)
    digest = hashlib.sha256(s.rgb.tobytes() + s.depth.tobytes() + s.mask.tobytes())
    assert digest.hexdigest()[:16] == V1_SCENES[family]
    explicit = render_scene(3, 96, 48, generator=1, family=family)
    assert np.array_equal(explicit.rgb, s.rgb)


def test_generator_version_2_draws_its_own_scenes_with_the_new_structures():
    from reflectdepth.data.synth.primitives import Box
    from reflectdepth.data.synth.scenes import build_scene

    families = {render_scene(i, 64, 32, generator=2).family for i in range(30)}
    assert families == set(FAMILIES_V2)
    assert not np.array_equal(
        render_scene(3, 96, 48, family="town").rgb,
        render_scene(3, 96, 48, generator=2, family="town").rgb,
    )
    # a canal is lined with buildings on both banks; towns grow taller
    canal = build_scene(np.random.default_rng(4), 64, 32, 2, family="canal")
    boxes = [p for p in canal.prims if isinstance(p, Box)]
    xs = np.array([p.centre[0] for p in boxes])
    assert (xs < -5).sum() >= 3 and (xs > 5).sum() >= 3

    def tallest(version: int) -> float:  # metres above the water of the highest box top
        tops = []
        for seed in range(6):
            scene = build_scene(np.random.default_rng(seed), 64, 32, version, family="town")
            h = scene.camera.height_m
            tops += [h - (2 * p.centre[1] - p.y_base) for p in scene.prims if isinstance(p, Box)]
        return max(tops)

    assert tallest(1) < 5 * 3.4 + 3 < tallest(2)  # version 1: at most 5 floors (+ quay)


def test_canal_reflection_is_consistent_with_its_ground_truth():
    """Version 2's structures keep the ground truth exact: warping the canal's reflection
    with the GT depth and mirror pose reproduces the real view; wrong planes do not."""
    s = render_scene(
        41, 384, 192, generator=2, family="canal", ripple=0.0, camera_height=2.0, pitch_deg=-2.0
    )
    true = reflection_scores(s)
    assert true["passim_aware"] > 0.85, true
    assert true["passim_valid"] > reflection_scores(s, 0.7)["passim_valid"] + 0.2
    assert true["passim_valid"] > reflection_scores(s, 1.4)["passim_valid"] + 0.2


# ----------------------------------------------------------------------------- datasets


def _read_u16(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_write_dataset_layout_and_round_trip(tmp_path):
    out = write_dataset(
        tmp_path / "ds", 3, size=(64, 32), seed=5, workers=1, progress=False, test_fraction=0.34
    )
    names = [scene_name(i) for i in range(3)]
    for sub in ("rgb", "depth", "mask"):
        assert sorted(p.stem for p in (out / sub).glob("*.png")) == names
    cameras = json.loads((out / "cameras.json").read_text())
    assert sorted(cameras) == names
    entry = cameras[names[1]]
    for key in (
        "K",
        "plane",
        "camera_height",
        "pitch_deg",
        "roll_deg",
        "yaw_deg",
        "hfov_deg",
        "family",
    ):
        assert key in entry
    assert set(entry["plane"]) == {"normal", "distance"}
    train = (out / "splits" / "train.txt").read_text().split()
    test = (out / "splits" / "test.txt").read_text().split()
    assert sorted(train + test) == names and len(test) == 1
    assert (train, test) == split_names(names, 0.34, 5)
    # files hold what render_scene gives for the scene's seed
    scene = render_scene(scene_seed(5, 1), 64, 32)
    rgb = cv2.cvtColor(cv2.imread(str(out / "rgb" / f"{names[1]}.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(rgb, scene.rgb)
    raw = _read_u16(out / "depth" / f"{names[1]}.png")
    assert raw.dtype == np.uint16
    depth = raw.astype(np.float64) / 256.0
    assert np.all(np.abs(depth - scene.depth) <= 0.5 / 256 + 1e-6)
    assert np.array_equal(depth == 0, scene.depth == 0)
    mask = cv2.imread(str(out / "mask" / f"{names[1]}.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(mask)) <= {0, 255}
    assert np.array_equal(mask == 255, scene.mask)
    assert np.allclose(entry["K"], scene.K)
    assert entry["plane"]["normal"] == pytest.approx(scene.plane_normal.tolist())
    assert not list(out.rglob(".*tmp*"))  # no temporary files left behind


def test_write_dataset_does_not_depend_on_worker_count(tmp_path):
    a = write_dataset(tmp_path / "a", 3, size=(48, 32), seed=2, workers=1, progress=False)
    b = write_dataset(tmp_path / "b", 3, size=(48, 32), seed=2, workers=2, progress=False)
    for sub in ("rgb", "depth", "mask"):
        for p in sorted((a / sub).glob("*.png")):
            assert np.array_equal(_read_u16(p), _read_u16(b / sub / p.name)), p
    assert (a / "cameras.json").read_text() == (b / "cameras.json").read_text()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num": 0}, "num"),
        ({"num": -3}, "num"),
        ({"num": 2, "size": (16, 64)}, "too small"),
        ({"num": 2, "size": (64,)}, "size"),
        ({"num": 2, "test_fraction": 1.0}, "test_fraction"),
        ({"num": 2, "workers": 0}, "workers"),
    ],
)
def test_write_dataset_rejects_bad_arguments(tmp_path, kwargs, message):
    with pytest.raises(UserError, match=message):
        write_dataset(tmp_path / "x", progress=False, **kwargs)


def test_write_dataset_protects_foreign_folders_and_replaces_its_own(tmp_path):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"not ours")
    with pytest.raises(UserError, match="not empty"):
        write_dataset(foreign, 1, size=(48, 32), workers=1, progress=False)
    assert (foreign / "holiday.jpg").read_bytes() == b"not ours"
    assert sorted(p.name for p in foreign.iterdir()) == ["holiday.jpg"]

    out = tmp_path / "ds"
    write_dataset(out, 3, size=(48, 32), seed=1, workers=1, progress=False)
    write_dataset(out, 2, size=(48, 32), seed=9, workers=1, progress=False)
    assert sorted(p.stem for p in (out / "rgb").glob("*.png")) == [scene_name(0), scene_name(1)]
    assert sorted(json.loads((out / "cameras.json").read_text())) == [scene_name(i) for i in (0, 1)]
    assert json.loads((out / "synth.json").read_text())["complete"] is True


def test_every_primitive_lies_inside_its_bounding_sphere():
    """Culling by bounding spheres is exact only if no surface pokes out of its sphere."""
    from reflectdepth.data.synth.scenes import build_scene

    rng = np.random.default_rng(0)
    checked = 0
    kinds = [(f, 1) for f in FAMILIES] + [("canal", 2), ("town", 2), ("river", 2)]
    for i, (family, version) in enumerate(kinds):
        scene = build_scene(np.random.default_rng(i), 64, 32, version, family=family)
        for prim in scene.prims:
            # rays from a shell around the bound, aimed at random points inside it
            n = 400
            start = rng.normal(size=(3, n))
            start = prim.centre[:, None] + 3 * prim.radius * start / np.linalg.norm(start, axis=0)
            target = prim.centre[:, None] + prim.radius * rng.uniform(-1, 1, (3, n))
            D = target - start
            D /= np.linalg.norm(D, axis=0)
            with np.errstate(all="ignore"):
                t = prim.intersect(start.astype(np.float32), D.astype(np.float32), 1e-3)
            hit = np.isfinite(t)
            X = start[:, hit] + D[:, hit] * t[hit]
            dist = np.linalg.norm(X - prim.centre[:, None], axis=0)
            assert np.all(dist <= prim.radius * (1 + 1e-4) + 1e-4), type(prim).__name__
            checked += int(hit.sum())
    assert checked > 1000


def test_render_scene_rejects_bad_options():
    with pytest.raises(ValueError, match="unknown"):
        render_scene(0, 64, 32, camera_hieght=3.0)
    with pytest.raises(ValueError, match="camera_height"):
        render_scene(0, 64, 32, camera_height=-1.0)
    with pytest.raises(ValueError, match="hfov"):
        render_scene(0, 64, 32, hfov_deg=200.0)
