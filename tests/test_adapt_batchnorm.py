"""The segmentation net's BatchNorm statistics re-estimated on a folder (adapt_batchnorm)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.BatchNorm2d(4))
    with torch.no_grad():  # statistics and affine values far from what the data will give
        net[1].running_mean.fill_(5.0)
        net[1].running_var.fill_(9.0)
        net[1].weight.uniform_(0.5, 2.0)
        net[1].bias.uniform_(-1.0, 1.0)
    return net.eval()


def _batches(sizes, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand(n, 3, 8, 12, generator=gen) * 0.5 + 0.25 * i for i, n in enumerate(sizes)]


def test_statistics_are_the_average_of_the_batch_statistics_and_weights_stay():
    net = _net()
    weights = {k: v.clone() for k, v in net.state_dict().items() if "running" not in k}
    batches = _batches([3, 3, 3])
    with torch.no_grad():
        feats = [net[0](b) for b in batches]
    mean = torch.stack([f.mean((0, 2, 3)) for f in feats]).mean(0)
    var = torch.stack([f.var((0, 2, 3), unbiased=True) for f in feats]).mean(0)
    assert recalibrate_batchnorm(net, batches) == 9
    torch.testing.assert_close(net[1].running_mean, mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(net[1].running_var, var, rtol=1e-5, atol=1e-6)
    assert not net.training and net[1].momentum == 0.1  # eval mode, momentum restored
    for k, v in weights.items():
        if "num_batches" not in k:
            assert torch.equal(net.state_dict()[k], v), k


def test_a_lone_last_image_joins_the_previous_batch():
    net, merged = _net(), _net()
    batches = _batches([2, 1])
    assert recalibrate_batchnorm(net, batches) == 3
    assert recalibrate_batchnorm(merged, [torch.cat(batches)]) == 3
    torch.testing.assert_close(net[1].running_mean, merged[1].running_mean)
    torch.testing.assert_close(net[1].running_var, merged[1].running_var)


@pytest.mark.parametrize("sizes, min_images", [([], 2), ([1], 2), ([3, 2], 6)])
def test_too_few_images_leave_the_net_unchanged(sizes, min_images):
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    assert recalibrate_batchnorm(net, _batches(sizes), min_images=min_images) == 0
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_folder_batches_resize_skip_and_transform(tmp_path):
    rgb = (np.arange(64 * 32 * 3) % 251).astype(np.uint8).reshape(32, 64, 3)
    for i in range(5):
        Image.fromarray(rgb).save(tmp_path / f"p{i}.png")
    Image.fromarray(rgb[:8, :16]).save(tmp_path / "small.png")  # under the network size
    (tmp_path / "broken.png").write_bytes(b"not a png")
    paths = sorted(str(p) for p in tmp_path.iterdir())
    batches = list(folder_batches(paths, (32, 16), batch_size=2))
    assert [b.shape for b in batches] == [(2, 3, 16, 32), (2, 3, 16, 32), (1, 3, 16, 32)]
    assert all(0.0 <= float(b.min()) and float(b.max()) <= 1.0 for b in batches)
    dark = list(folder_batches(paths, (32, 16), batch_size=8, transform=lambda im: im // 2))
    assert dark[0].shape[0] == 5
    assert float(dark[0].mean()) < 0.6 * float(torch.cat(batches).mean())
