"""Assembling the shipped model: merging a segmentation export and a depth export."""

import pytest
import torch

from reflectdepth.errors import UserError
from reflectdepth.networks import DepthNet, PoseNet, SegmentationNet
from reflectdepth.training.export import export_networks, load_networks, merge_exports


def test_merge_exports_keeps_every_network_and_the_depth_config(tmp_path):
    seg = SegmentationNet(width=4)
    depth, pose = DepthNet(width=4), PoseNet(head="mirror")
    a = export_networks(tmp_path / "seg", {"segmentation": seg}, {"kind": "segmentation"})
    b = export_networks(
        tmp_path / "depth",
        {"depth": depth, "pose": pose},
        {"kind": "depth", "input_size": [64, 32]},
    )
    merged = merge_exports(tmp_path / "default", [a, b])
    nets, config = load_networks(merged)
    assert set(nets) == {"segmentation", "depth", "pose"}
    assert config["kind"] == "depth" and config["input_size"] == [64, 32]
    assert config["sources"] == [str(a), str(b)]
    for name, net in (("segmentation", seg), ("depth", depth), ("pose", pose)):
        for key, value in net.state_dict().items():
            assert torch.equal(nets[name].state_dict()[key], value), (name, key)


def test_merge_exports_needs_sources(tmp_path):
    with pytest.raises(UserError, match="no source"):
        merge_exports(tmp_path / "x", [])


def test_float16_storage_halves_the_file_and_loads_float32_networks(tmp_path):
    torch.manual_seed(0)
    nets = {"depth": DepthNet(width=4).eval(), "pose": PoseNet(head="mirror").eval()}
    full = export_networks(tmp_path / "full", nets)
    half = export_networks(tmp_path / "half", nets, storage_dtype="float16")
    assert half.stat().st_size < 0.55 * full.stat().st_size
    loaded, config = load_networks(half)
    assert config["storage_dtype"] == "float16"
    x = torch.rand(1, 3, 32, 64)
    mask = torch.zeros(1, 1, 32, 64)
    mask[..., 20:, :] = 1
    for name, net in loaded.items():
        for key, value in net.state_dict().items():
            ref = nets[name].state_dict()[key]
            assert value.dtype == ref.dtype  # float32 modules, int64 BatchNorm counters
            if ref.is_floating_point():
                torch.testing.assert_close(value, ref, rtol=1e-3, atol=1e-4)
    with torch.no_grad():
        a = nets["depth"](x, mask).depth
        b = loaded["depth"](x, mask).depth
    assert float(((a - b).abs() / a).max()) < 5e-3
    with pytest.raises(UserError, match="storage_dtype"):
        export_networks(tmp_path / "x", nets, storage_dtype="int8")
