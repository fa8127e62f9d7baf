"""ONNX export: the files and their manifest, onnxruntime parity with PyTorch on random and
synthetic inputs at untraced sizes, the Predictor's ``runtime="onnx"`` and the CLI."""

import json

import numpy as np
import onnx
import pytest
import torch

from reflectdepth import export
from reflectdepth.cli import main
from reflectdepth.data.synth import render_scene
from reflectdepth.errors import UserError
from reflectdepth.networks import DepthNet, PoseNet, SegmentationNet
from reflectdepth.pipeline import Predictor
from reflectdepth.runtime import OnnxNetwork
from reflectdepth.training.export import export_networks

TOL = 1e-4


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    pose = PoseNet(head="free")
    torch.nn.init.normal_(pose.head[-1].weight, std=0.05)  # zero at init: make outputs vary
    return {
        "segmentation": SegmentationNet(width=4).eval(),
        "depth": DepthNet(width=4, init_depth=10.0).eval(),
        "pose": pose.eval(),
    }


@pytest.fixture(scope="module")
def exported(nets, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx")
    return out, export.export_onnx(out, nets, meta={"input_size": [64, 32]})


def test_export_writes_graphs_and_manifest(exported):
    out, manifest = exported
    assert json.loads((out / "onnx.json").read_text()) == manifest
    assert manifest["format"] == export.ONNX_FORMAT and manifest["opset"] == 17
    assert manifest["input_size"] == [64, 32]
    for name in ("segmentation", "depth", "pose"):
        entry = manifest["networks"][name]
        model = onnx.load(out / entry["file"])
        onnx.checker.check_model(model)
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        assert [i.name for i in model.graph.input] == entry["inputs"]
        assert [o.name for o in model.graph.output] == entry["outputs"]
        dims = model.graph.input[0].type.tensor_type.shape.dim
        assert [d.dim_param for d in dims] == ["batch", "", "height", "width"]
        assert all(v < TOL for k, v in entry["parity_max_abs_diff"].items() if k != "depth")
    assert manifest["networks"]["depth"]["max_depth"] == 100.0
    assert manifest["networks"]["pose"]["config"]["head"] == "free"
    assert not list(out.glob(".*"))  # no temporary files left


@pytest.mark.parametrize("size,batch", [((96, 48), 2), ((50, 37), 1), ((128, 64), 1)])
def test_parity_on_random_inputs_at_untraced_sizes(nets, exported, size, batch):
    out, _ = exported
    for name in ("segmentation", "depth", "pose"):
        inputs = export.sample_inputs(name, size, batch=batch, seed=3)
        diffs = export.parity(name, nets[name], out / f"{name}.onnx", inputs)
        for key, value in diffs.items():
            if key != "depth":  # depth = 1/inv_depth: compared relatively (depth_rel)
                assert value < TOL, (name, key, value)
    pose = OnnxNetwork(out / "pose.onnx")(**export.sample_inputs("pose", size, batch, seed=3))
    assert pose["R"].shape == (batch, 3, 3) and pose["distance"].shape == (batch,)
    assert float(pose["t"].abs().max()) > 0


def test_parity_on_a_synthetic_scene(nets, exported):
    out, _ = exported
    scene = render_scene(0, 96, 64)
    image = torch.from_numpy(scene.rgb).permute(2, 0, 1)[None].float() / 255.0
    mask = torch.from_numpy(scene.mask.astype(np.float32))[None, None]
    inputs = {
        "segmentation": {"image": image},
        "depth": {"image": image, "mask": mask},
        "pose": {"real": image * (1 - mask), "virtual": torch.flip(image, dims=[2])},
    }
    for name, feed in inputs.items():
        diffs = export.parity(name, nets[name], out / f"{name}.onnx", feed)
        assert all(v < TOL for k, v in diffs.items() if k != "depth"), (name, diffs)


def test_predictor_onnx_runtime_matches_torch(nets):
    scene = render_scene(1, 96, 64)
    torch_pred = Predictor(nets, network_size=(64, 32)).predict(scene.rgb)
    onnx_pred = Predictor(nets, network_size=(64, 32), runtime="onnx").predict(scene.rgb)
    assert onnx_pred.depth.shape == (64, 96)
    np.testing.assert_allclose(onnx_pred.water_prob, torch_pred.water_prob, atol=TOL)
    np.testing.assert_allclose(onnx_pred.normal, torch_pred.normal, atol=TOL)
    same_mask = onnx_pred.mask == torch_pred.mask
    np.testing.assert_allclose(
        onnx_pred.depth[same_mask], torch_pred.depth[same_mask], rtol=1e-4, atol=1e-5
    )
    assert onnx_pred.to_json()["depth_range"] is not None
    with pytest.raises(UserError, match="runtime"):
        Predictor(nets, runtime="tensorrt")


def test_predictor_precision_options(nets):
    with pytest.raises(UserError, match="fp16 on CUDA only"):
        Predictor(nets, precision="fp16")
    image = render_scene(2, 64, 32).rgb
    ref = Predictor(nets).predict(image)
    cl = Predictor({k: v for k, v in nets.items()}, channels_last=True).predict(image)
    np.testing.assert_allclose(cl.water_prob, ref.water_prob, atol=1e-5)
    for net in nets.values():  # the option converted the modules; put them back
        net.to(memory_format=torch.contiguous_format)


def test_export_command(nets, tmp_path, capsys):
    weights = export_networks(tmp_path / "model", nets, {"input_size": [64, 32]})
    out = tmp_path / "onnx"
    assert main(["export", "--onnx", str(out), "--weights", str(weights), "--no-check"]) == 0
    printed = capsys.readouterr().out
    assert "onnx.json" in printed
    manifest = json.loads((out / "onnx.json").read_text())
    assert set(manifest["networks"]) == {"segmentation", "depth", "pose"}
    assert manifest["weights"] == [str(weights)] and manifest["input_size"] == [64, 32]
    assert "parity_max_abs_diff" not in manifest["networks"]["depth"]
    (tmp_path / "file").write_text("x")
    assert main(["export", "--onnx", str(tmp_path / "file"), "--weights", str(weights)]) == 1
    assert "not a folder" in capsys.readouterr().err
    assert main(["export", "--onnx", str(out), "--weights", str(tmp_path / "none")]) == 1
    assert main(["export", "--onnx", str(out), "--weights", str(weights), "--opset", "13"]) == 1
    assert "opset" in capsys.readouterr().err
