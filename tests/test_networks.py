"""Networks: U-Net shapes at any size, bounded depth, PoseNet stem adaptation and heads."""

import math

import pytest
import torch
from torchvision.models import resnet18

from reflectdepth import geometry
from reflectdepth.errors import UserError
from reflectdepth.io import load_weights, save_weights
from reflectdepth.networks import (
    DepthNet,
    PoseNet,
    SegmentationNet,
    UNet,
    adapt_input_conv,
    build_network,
    bundle_state,
    disp_to_depth,
    networks_from_bundle,
    upsample_to,
)

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- U-Net


@pytest.mark.parametrize("up_mode", ["bilinear", "transpose"])
@pytest.mark.parametrize("size", [(37, 53), (32, 64), (17, 16), (5, 3)])
def test_unet_any_size_forward_backward_batch1(up_mode, size):
    h, w = size
    net = UNet(3, 2, width=4, up_mode=up_mode, num_scales=4)
    x = torch.rand(1, 3, h, w, requires_grad=True)
    outs = net(x) if h * w > 16 else net.eval()(x)  # BN needs > 1 value at the bottleneck
    assert [tuple(o.shape) for o in outs] == [
        (1, 2, -(-h // 2**s), -(-w // 2**s)) for s in range(4)
    ]
    sum(o.square().mean() for o in outs).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)


def test_unet_width_doubles_per_level():
    net = UNet(3, 1, width=8)
    assert net.inc[0].out_channels == 8
    assert [d[0].out_channels for d in net.downs] == [16, 32, 64, 128]
    params = {w: sum(p.numel() for p in UNet(3, 1, width=w).parameters()) for w in (8, 16)}
    assert 3.5 < params[16] / params[8] < 4.1  # conv weights scale with width²


def test_unet_rejects_bad_arguments():
    with pytest.raises(ValueError, match="up_mode"):
        UNet(up_mode="nearest")
    with pytest.raises(ValueError, match="num_scales"):
        UNet(num_scales=5)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        UNet(width=4)(torch.rand(3, 16, 16))


def test_upsample_to_is_exact_for_the_pooled_grid():
    # A field linear in u on the fine grid, averaged 2x2 by pooling, is linear again at
    # coarse pixel i with value at fine coordinate 2i + 0.5: upsampling must undo that.
    h, w = 8, 12
    u = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w)
    coarse = torch.nn.functional.avg_pool2d(u, 2)
    up = upsample_to(coarse, 1, (h, w))
    assert up.shape == (1, 1, h, w)
    torch.testing.assert_close(up[..., 1:-1], u[..., 1:-1])


# ----------------------------------------------------------------------------- heads


def test_disp_to_depth_bounds_and_inverse():
    disp = torch.tensor([0.0, 0.5, 1.0])
    inv, depth = disp_to_depth(disp, 0.1, 100.0)
    torch.testing.assert_close(depth[[0, 2]], torch.tensor([100.0, 0.1]))
    torch.testing.assert_close(inv * depth, torch.ones(3))
    torch.testing.assert_close(inv[1], torch.tensor(0.01 + 9.99 * 0.5))


def test_segmentation_net_prob_is_sigmoid_of_logits():
    net = SegmentationNet(width=4)
    out = net(torch.rand(2, 3, 24, 40))
    assert out.prob.shape == (2, 1, 24, 40)
    torch.testing.assert_close(out.prob, torch.sigmoid(out.logits))


def test_depth_net_init_depth_range_and_multiscale():
    net = DepthNet(width=4, num_scales=4, init_depth=10.0, min_depth=0.1, max_depth=100.0)
    image, mask = torch.rand(2, 3, 32, 48), torch.zeros(2, 1, 32, 48)
    out = net(image, mask)
    assert len(out.depth_scales) == 4 and all(d.shape == (2, 1, 32, 48) for d in out.depth_scales)
    assert [tuple(d.shape[-2:]) for d in out.disp_scales] == [(32, 48), (16, 24), (8, 12), (4, 6)]
    assert out.depth_scales[0] is out.depth
    median = out.depth.median().item()
    assert 5.0 < median < 20.0  # the bias makes the untrained net predict ~10
    assert out.depth.min() >= 0.1 and out.depth.max() <= 100.0


def test_depth_net_input_modes():
    image = torch.rand(1, 3, 32, 32)
    mask = torch.zeros(1, 1, 32, 32)
    mask[..., 20:, :] = 1.0
    changed = image.clone()
    changed[..., 20:, :] = torch.rand(1, 3, 12, 32)  # a different reflection
    real = DepthNet(width=4, input_mode="real").eval()
    torch.testing.assert_close(real(image, mask).depth, real(changed, mask).depth)
    whole = DepthNet(width=4, input_mode="image").eval()
    assert not torch.allclose(whole(image, mask).depth, whole(changed, mask).depth)
    with pytest.raises(ValueError, match="water mask"):
        real(image)


# ----------------------------------------------------------------------------- PoseNet


def test_adapt_input_conv_repeats_and_halves():
    weight = torch.randn(8, 3, 7, 7)
    six = adapt_input_conv(weight, 6)
    assert six.shape == (8, 6, 7, 7)
    torch.testing.assert_close(six[:, :3], weight / 2)
    torch.testing.assert_close(six[:, 3:], weight / 2)
    x = torch.randn(2, 3, 16, 16)
    torch.testing.assert_close(
        torch.nn.functional.conv2d(torch.cat([x, x], 1), six),
        torch.nn.functional.conv2d(x, weight),
        atol=1e-4,
        rtol=1e-4,
    )


def _random_resnet18_state(tmp_path):
    ref = resnet18(weights=None)
    with torch.no_grad():  # non-trivial BN statistics, so eval mode really uses them
        for m in ref.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    path = tmp_path / "resnet18_imagenet.pth"
    torch.save(ref.state_dict(), path)
    return ref.eval(), path


def test_posenet_loads_local_weights_and_matches_rgb_resnet(tmp_path):
    ref, path = _random_resnet18_state(tmp_path)
    pose = PoseNet(head="free", pretrained_path=str(path)).eval()
    x = torch.rand(2, 3, 64, 96)
    trunk = torch.nn.Sequential(*list(ref.children())[:-2])  # up to layer4
    with torch.no_grad():
        expected = trunk(x)
        got = pose.encoder(torch.cat([x, x], 1))
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)


def test_posenet_random_init_logs_and_bad_files_raise(tmp_path, caplog):
    with caplog.at_level("INFO", logger="reflectdepth.networks.posenet"):
        PoseNet()
    assert "randomly initialised" in caplog.text
    with pytest.raises(UserError, match="no such file"):
        PoseNet(pretrained_path=str(tmp_path / "missing.pth"))
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="bad.pth"):
        PoseNet(pretrained_path=str(bad))
    wrong = tmp_path / "wrong.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, wrong)
    with pytest.raises(UserError, match="does not fit resnet18"):
        PoseNet(pretrained_path=str(wrong))


def _level_check(out):
    eye = torch.eye(3).expand_as(out["R"])
    torch.testing.assert_close(out["R"] @ out["R"].transpose(1, 2), eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(out["R"]), torch.ones(len(out["R"])))
    torch.testing.assert_close(out["normal"].norm(dim=1), torch.ones(len(out["R"])))


@pytest.mark.parametrize("distance", ["fixed", "learned"])
def test_mirror_head_gives_true_mirror_poses(distance):
    net = PoseNet(head="mirror", distance=distance, output_scale=1.0, max_angle_deg=20.0)
    with torch.no_grad():  # push the raw outputs far out: the angles must stay bounded
        net.head[-1].bias.copy_(torch.tensor([50.0, -50.0, 3.0][: net.head[-1].out_channels]))
    real = torch.rand(3, 3, 32, 64)
    out = net(real, geometry.flip_vertical(real, geometry.default_intrinsics(64, 32, 3)))
    _level_check(out)
    assert (out["distance"] > 0).all()
    if distance == "fixed":
        torch.testing.assert_close(out["distance"], torch.ones(3))
    # the pose is exactly the mirror of its plane, and the plane is recovered from the pose
    R, t = geometry.mirror_pose(out["normal"], out["distance"])
    torch.testing.assert_close(out["R"], R)
    torch.testing.assert_close(out["t"], t)
    n, d = geometry.plane_from_pose(out["R"], out["t"])
    torch.testing.assert_close(n, out["normal"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(d, out["distance"], atol=1e-5, rtol=1e-5)
    tilt = torch.rad2deg(torch.acos(out["normal"][:, 1].clamp(max=1.0)))
    assert (tilt <= math.sqrt(2) * 20.0 + 1e-3).all() and (tilt > 19.0).all()


@pytest.mark.parametrize("head", ["free", "mirror"])
def test_untrained_pose_is_near_the_level_unit_mirror(head):
    net = PoseNet(head=head)
    real = torch.rand(2, 3, 32, 64)
    out = net(real, real.flip(2))
    _level_check(out)
    torch.testing.assert_close(out["t"], torch.tensor([[0.0, -2.0, 0.0]] * 2), atol=0.05, rtol=0)
    torch.testing.assert_close(out["distance"], torch.ones(2), atol=0.05, rtol=0)
    torch.testing.assert_close(
        out["normal"], torch.tensor([[0.0, 1.0, 0.0]] * 2), atol=0.05, rtol=0
    )


def test_posenet_rejects_bad_arguments():
    with pytest.raises(ValueError, match="pose head"):
        PoseNet(head="stereo")
    with pytest.raises(ValueError, match="distance"):
        PoseNet(distance="free")
    with pytest.raises(ValueError, match="one shape"):
        PoseNet()(torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 16))


# ----------------------------------------------------------------------------- factory


def test_factory_rebuilds_and_bundle_round_trips(tmp_path):
    nets = {
        "segmentation": build_network("segmentation", width=4),
        "depth": build_network("depth", {"width": 4, "init_depth": 5.0}, input_mode="image"),
        "pose": build_network("pose", head="free"),
    }
    state, configs = bundle_state(nets)
    path = save_weights(tmp_path / "model", state, {"networks": configs})
    loaded_state, loaded_config = load_weights(path)
    rebuilt = networks_from_bundle(loaded_state, loaded_config["networks"])
    image = torch.rand(1, 3, 32, 48)
    mask = torch.zeros(1, 1, 32, 48)
    with torch.no_grad():
        torch.testing.assert_close(
            rebuilt["depth"](image, mask).depth, nets["depth"].eval()(image, mask).depth
        )
        torch.testing.assert_close(
            rebuilt["pose"](image, image)["t"], nets["pose"].eval()(image, image)["t"]
        )
        torch.testing.assert_close(
            rebuilt["segmentation"](image).prob, nets["segmentation"].eval()(image).prob
        )
    with pytest.raises(ValueError, match="unknown network"):
        build_network("flow")
    with pytest.raises(ValueError, match="valid: width"):
        build_network("segmentation", widht=4)
    with pytest.raises(ValueError, match="no 'segmentation' network"):
        networks_from_bundle(state, {"depth": configs["depth"]}, names=["segmentation"])
