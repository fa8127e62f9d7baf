"""The segmentation self-trained on the user's photos (reflectdepth.training.adapt_segmentation)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from reflectdepth import cli, io
from reflectdepth.data.synth.generate import render_scene, scene_seed
from reflectdepth.networks.unet import SegmentationNet, SegmentationOutput
from reflectdepth.pipeline import default_weights_path
from reflectdepth.training.adapt import SEGMENTATION_NAME, adapt
from reflectdepth.training.adapt_segmentation import (
    SOURCE_SEED,
    pseudo_labels,
    self_train,
    synthetic_source,
)

SHIPPED = default_weights_path()


class _Fixed(torch.nn.Module):
    """A 'network' whose water probability is a fixed map (1, 1, H, W), whatever the input."""

    def __init__(self, prob):
        super().__init__()
        self.p = prob

    def forward(self, x):
        p = self.p.expand(x.shape[0], -1, -1, -1)
        return SegmentationOutput(p, torch.logit(p))


def test_pseudo_labels_take_the_flip_average_and_leave_the_unsure_out():
    # left half 0.9, right half 0.1: the flip average is 0.5 everywhere (unsure)
    half = torch.cat([torch.full((1, 1, 2, 2), 0.9), torch.full((1, 1, 2, 2), 0.1)], -1)
    target, weight, prob = pseudo_labels(_Fixed(half), torch.zeros(3, 3, 2, 4), 0.2, 0.8)
    assert prob.shape == (3, 1, 2, 4) and torch.allclose(prob, torch.full_like(prob, 0.5))
    assert weight.sum() == 0
    # a symmetric map: confident water 0.95, confident dry 0.05, unsure 0.5
    row = torch.tensor([0.95, 0.5, 0.5, 0.95])
    sym = torch.stack([row, torch.full((4,), 0.05)])[None, None]
    target, weight, prob = pseudo_labels(_Fixed(sym), torch.zeros(2, 3, 2, 4), 0.2, 0.8)
    assert torch.equal(target[0, 0], torch.tensor([[1.0, 0, 0, 1], [0, 0, 0, 0]]))
    assert torch.equal(weight[0, 0], torch.tensor([[1.0, 0, 0, 1], [1, 1, 1, 1]]))


def test_synthetic_source_renders_the_generators_scenes_and_their_masks():
    images, masks = synthetic_source(2, (64, 32))
    assert images.shape == (2, 3, 32, 64) and masks.shape == (2, 1, 32, 64)
    scene = render_scene(scene_seed(SOURCE_SEED, 1), 64, 32)
    np.testing.assert_array_equal(masks[1, 0].numpy(), scene.mask.astype(np.float32))
    rgb = (images[1].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(rgb, np.asarray(scene.rgb))
    again, _ = synthetic_source(2, (64, 32))
    assert torch.equal(images, again)


def test_self_train_learns_the_confident_pixels_and_leaves_the_teacher_and_its_statistics():
    torch.manual_seed(0)
    net = SegmentationNet(width=4).eval()
    images = torch.rand(6, 3, 32, 64)
    target = torch.zeros(6, 1, 32, 64)
    target[..., 16:, :] = 1.0  # the lower half water
    weight = torch.ones_like(target)
    weight[..., 12:20, :] = 0.0  # a band left out
    before = {k: v.clone() for k, v in net.state_dict().items()}

    def error(m):
        with torch.no_grad():
            p = m(images).prob
        return float(((p - target).abs() * weight).sum() / weight.sum())

    student = self_train(net, images, target, weight, steps=40, batch=4, lr=3e-3)
    assert error(student) < 0.5 * error(net)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())  # teacher kept
    stats = [k for k in before if "running_" in k]
    assert stats and all(torch.equal(before[k], student.state_dict()[k]) for k in stats)
    # a strong pull to the teacher's own probability keeps the student near it
    with torch.no_grad():
        teacher = net(images).prob
    pulled = self_train(net, images, target, weight, steps=40, batch=4, lr=3e-3,
                        anchor=50.0, teacher=teacher)  # fmt: skip
    with torch.no_grad():
        moved = float((student(images).prob - teacher).abs().mean())
        held = float((pulled(images).prob - teacher).abs().mean())
    assert held < 0.5 * moved
    # half of each batch from a labelled source: all-dry source labels hold the water back
    source = (torch.rand(4, 3, 32, 64), torch.zeros(4, 1, 32, 64))
    mixed = self_train(net, images, target, weight, steps=40, batch=4, lr=3e-3, source=source)
    with torch.no_grad():
        assert float(mixed(images).prob.mean()) < float(student(images).prob.mean())


@pytest.fixture(scope="module")
def photo_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("photos")
    for i in range(3):
        Image.fromarray(render_scene(30 + i, 256, 128, ripple=0.0).rgb).save(root / f"p{i}.png")
    return root


def _seg(path):
    state, _ = io.load_weights(path)
    return {k: v for k, v in state.items() if k.startswith("segmentation.")}


def test_adapt_self_trains_the_segmentation_and_resume_reuses_it(photo_folder, tmp_path, capsys):
    run = tmp_path / "run"
    common = ["batch_size=2", "seg_batchnorm_min_photos=3", "seg_self_train_steps=2",
              "seg_source_scenes=2", "seg_self_train_lr=1e-3"]  # fmt: skip
    summary = adapt(photo_folder, run, progress=False, overrides=[*common, "max_steps=1"])
    assert summary["seg_self_train_photos"] == 3 and (run / SEGMENTATION_NAME).is_file()
    before, after = _seg(SHIPPED), _seg(run / "model.safetensors")
    weights = [k for k in before if "running_" not in k and "num_batches" not in k]
    assert any(not torch.equal(before[k].float(), after[k].float()) for k in weights)
    # --resume takes the student from the run folder instead of training it again
    resumed = adapt(photo_folder, run, progress=False, resume=True, overrides=["max_steps=2"])
    assert resumed["seg_self_train_photos"] == 3 and resumed["steps"] == 2
    again = _seg(run / "model.safetensors")
    assert all(torch.equal(after[k], again[k]) for k in after)
    assert json.loads((run / "summary.json").read_text())["seg_self_train_photos"] == 3
    assert cli.main(["adapt", str(photo_folder), "--out", str(run), "--resume", "--no-progress",
                     "max_steps=3"]) == 0  # fmt: skip
    assert "statistics of 3 photos, self-trained on 3 photos" in capsys.readouterr().out
    # without the photos' statistics there is no teacher to learn from: the initial net stays
    kept = adapt(photo_folder, tmp_path / "kept", progress=False,
                 overrides=[*common, "max_steps=1", "seg_batchnorm=false"])  # fmt: skip
    assert kept["seg_self_train_photos"] is None
    initial = _seg(tmp_path / "kept" / "model.safetensors")
    assert all(torch.equal(before[k].float(), initial[k].float()) for k in before)
    assert cli.main(["adapt", str(photo_folder), "--out", str(tmp_path / "neg"), "--no-progress",
                     "seg_self_train_steps=-1"]) == 1  # fmt: skip
