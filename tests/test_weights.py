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
