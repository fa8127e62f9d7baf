"""Water the mask missed, found by its reflection (reflectdepth.reflection_mask): on rendered
calm scenes with a block of their water hidden from the mask, and against the geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from reflectdepth import predict_steps
from reflectdepth.data.synth.generate import render_scene
from reflectdepth.lean import plane_depth
from reflectdepth.reflection_mask import (
    below_horizon,
    candidate_land,
    fill_candidates,
    fill_missed_water,
    water_top,
)
from reflectdepth.reflection_plane import estimate_plane_normal

SCENES = [(1, "town"), (4, "town"), (2, "pond"), (3, "lake")]


def hidden_block(seed, family):
    """A calm rendered scene, and its GT water with a block of it (the middle rows of the
    water, most columns) hidden: ``(scene, gt, mask, missed)``."""
    s = render_scene(seed, 256, 128, family=family, pitch_deg=6.0, roll_deg=2.0, ripple=0.0)
    gt = s.mask.astype(bool)
    rows = np.where(gt.any(1))[0]
    top, height = rows.min(), rows.max() - rows.min()
    missed = np.zeros_like(gt)
    missed[top + height // 5 : top + 3 * height // 4, 40:200] = True
    missed &= gt
    return s, gt, gt & ~missed, missed


@pytest.fixture(scope="module")
def scenes():
    return [hidden_block(seed, family) for seed, family in SCENES]


def test_candidates_leave_the_waters_keypoints_and_the_plane_as_they_were(scenes):
    """One SIFT detection over the water and the candidates: the water's keypoints, and so
    the plane, are bit-identical to the detection over the water alone."""
    for s, _, mask, _ in scenes:
        alone = estimate_plane_normal(s.rgb, mask, s.K)
        both = estimate_plane_normal(s.rgb, mask, s.K, candidates=candidate_land(mask))
        assert alone.keypoints is None and both.keypoints is not None
        assert np.array_equal(alone.normal, both.normal)
        assert (alone.matches, alone.inliers) == (both.matches, both.inliers)
        keys = both.keypoints
        u, v = np.round(keys.candidates).astype(int).T
        assert not mask[v.clip(0, 127), u.clip(0, 255)].any()  # candidates are the mask's land
    assert sum(int(missed.sum()) for *_, missed in scenes) > 5000  # water hidden


def test_the_hidden_reflections_are_found_and_only_water_is_added(scenes):
    """A calm scene's hidden water shows its shore's reflection: seeds land there and their
    regions (water probability 0.3 >= the 0.2 limit) come back, every added pixel water."""
    recovered = []
    for s, gt, mask, missed in scenes:
        prob = np.where(mask, 0.9, np.where(missed, 0.3, 0.0)).astype(np.float32)
        est = estimate_plane_normal(s.rgb, mask, s.K, candidates=fill_candidates(mask, prob))
        filled, added = fill_missed_water(est, mask, prob, s.K, s.plane_normal)
        assert added == int((filled & ~mask).sum()) and (filled >= mask).all()
        assert (filled & ~gt).sum() == 0
        recovered.append(added / missed.sum())
    assert min(recovered) > 0.2 and np.mean(recovered) > 0.5


def test_nothing_is_added_where_nothing_was_missed_or_the_probability_is_low(scenes):
    """With the whole water in the mask no land is taken for water (the candidates, shore
    below the water's top, show no reflection); with the hidden block's probability under
    the limit, its seeds grow nothing; without keypoints the mask is returned as it was."""
    for s, gt, mask, missed in scenes:
        prob = np.where(gt, 0.9, 0.3).astype(np.float32)
        est = estimate_plane_normal(s.rgb, gt, s.K, candidates=fill_candidates(gt, prob))
        filled, added = fill_missed_water(est, gt, prob, s.K, s.plane_normal)
        assert added == 0 and np.array_equal(filled, gt)
        low = np.where(mask, 0.9, np.where(missed, 0.1, 0.0)).astype(np.float32)
        est = estimate_plane_normal(s.rgb, mask, s.K, candidates=candidate_land(mask))
        assert fill_missed_water(est, mask, low, s.K, s.plane_normal)[1] == 0
    assert fill_missed_water(None, mask, prob, s.K, s.plane_normal) == (mask, 0)
    plain = estimate_plane_normal(s.rgb, mask, s.K)  # found without candidates
    assert fill_missed_water(plain, mask, prob, s.K, s.plane_normal) == (mask, 0)


def test_the_torch_predictors_plane_step_fills_the_mask_in_place(scenes):
    """``predict_steps.reflection_normal`` with the water probability: the reflection's
    normal goes into ``normal[i]`` and the found water into the mask tensor itself."""
    s, gt, mask, missed = scenes[0]
    x = torch.from_numpy(s.rgb).permute(2, 0, 1).float() / 255.0
    prob = np.where(mask, 0.9, np.where(missed, 0.3, 0.0)).astype(np.float32)
    m = torch.from_numpy(mask.copy())
    normal = torch.from_numpy(s.plane_normal).float()[None].clone()
    source, checks, rejected, added = predict_steps.reflection_normal(
        x, m, torch.from_numpy(s.K), normal, 0, torch.from_numpy(prob)
    )
    assert source == "reflection" and checks == [] and rejected is None
    assert added > 0 and int(m.sum()) == int(mask.sum()) + added and not (m.numpy() & ~gt).any()
    m2 = torch.from_numpy(mask.copy())
    assert predict_steps.reflection_normal(x, m2, torch.from_numpy(s.K), normal, 0)[3] == 0
    assert torch.equal(m2, torch.from_numpy(mask))


def test_below_horizon_is_where_the_rays_meet_the_plane():
    """With no margin, the pixels below the horizon are those the plane's depth reaches."""
    K = np.array([[180.0, 0.0, 127.5], [0.0, 180.0, 63.5], [0.0, 0.0, 1.0]])
    for normal in ([0.0, 1.0, 0.0], [0.05, 0.99, 0.12], [-0.03, 0.98, -0.15]):
        n = np.asarray(normal) / np.linalg.norm(normal)
        hit = plane_depth(n.astype(np.float32), 1.0, K.astype(np.float32), 128, 256) > 0
        assert np.array_equal(below_horizon(K, n, (128, 256), margin_deg=0.0), hit)
        assert below_horizon(K, n, (128, 256)).sum() < hit.sum()  # the margin's rows


def test_water_top_ignores_specks_and_candidates_lie_under_it():
    """A column's water top is its first row of a water component of >= 0.2 % of the photo;
    the candidates are the land under it."""
    mask = np.zeros((100, 50), bool)
    mask[60:, :] = True
    mask[20, 10] = True  # a speck (1 px < 10 px) sets no top
    mask[70:80, 30:40] = False  # land in the water (a boat)
    assert water_top(mask).tolist() == [60] * 50
    cand = candidate_land(mask)
    assert cand.sum() == 100 and cand[70:80, 30:40].all() and not cand[20, 10]
    prob = np.zeros(mask.shape, np.float32)
    prob[70:75, 30:40] = 0.2  # at the limit
    assert np.array_equal(fill_candidates(mask, prob), cand & (prob > 0))
    assert water_top(np.zeros((4, 3), bool)).tolist() == [4, 4, 4]
