"""ONNX export of the three networks, and the in-memory export behind ``runtime="onnx"``.

Each network becomes one ONNX graph with named inputs and outputs, batch, height and width
dynamic (opset :data:`OPSET`):

=================  ============================  ==========================================
file               inputs (float32)              outputs
=================  ============================  ==========================================
segmentation.onnx  image (B,3,H,W) in [0, 1]     prob (B,1,H,W), logits (B,1,H,W)
depth.onnx         image (B,3,H,W), mask (B,1,   depth (B,1,H,W) model units, disp (B,1,H,W)
                   H,W) water = 1
pose.onnx          real, virtual (B,3,H,W)       R (B,3,3), t (B,3), normal (B,3),
                                                 distance (B,) — ``X_v = R X + t``, plane n·X = d
=================  ============================  ==========================================

``virtual`` is the vertically flipped photo (:func:`reflectdepth.geometry.flip_vertical`)
and ``real`` the photo with water zeroed, exactly as :class:`~reflectdepth.predictor.Predictor`
feeds the PoseNet. The graphs are traced at :data:`SAMPLE_SIZE`, which is not a multiple of
16 in either direction, so the U-Net's replicate padding is part of the graph and any H, W
(≥ 32) works. ``onnx.json`` beside the files records inputs, outputs, the network configs,
the source weights and the measured parity against PyTorch.

Two exporters: ``"torchscript"`` (the tracing exporter, ``torch.onnx.export(dynamo=False)``;
needs only ``onnx``; the default: it is several times faster to export and gives the same
graphs here) and ``"dynamo"`` (``torch.export``-based; needs ``onnxscript``; writes
opset ≥ 18, its lowest).
"""

from __future__ import annotations

import io as _io
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from reflectdepth import io
from reflectdepth.errors import UserError

OPSET = 17
EXPORTERS = ("torchscript", "dynamo")
ONNX_FORMAT = "reflectdepth-onnx"
#: (W, H) the graphs are traced at: both sides ≡ 8 (mod 16) so the U-Net padding is traced.
SAMPLE_SIZE = (72, 40)
SPECS: dict[str, dict[str, tuple[str, ...]]] = {
    "segmentation": {"inputs": ("image",), "outputs": ("prob", "logits")},
    "depth": {"inputs": ("image", "mask"), "outputs": ("depth", "disp")},
    "pose": {"inputs": ("real", "virtual"), "outputs": ("R", "t", "normal", "distance")},
}


class _SegmentationGraph(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(image)
        return out.prob, out.logits


class _DepthGraph(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(image, mask)
        return out.depth, out.disp


class _PoseGraph(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, real: torch.Tensor, virtual: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(real, virtual)
        return out["R"], out["t"], out["normal"], out["distance"]


_GRAPHS = {"segmentation": _SegmentationGraph, "depth": _DepthGraph, "pose": _PoseGraph}


def sample_inputs(
    name: str, size: tuple[int, int] = SAMPLE_SIZE, batch: int = 1, seed: int = 0,
    device: torch.device | str = "cpu",
) -> dict[str, torch.Tensor]:  # fmt: skip
    """Random inputs of network ``name`` at ``size = (W, H)``: images in [0, 1], the mask
    water in the lower half (as in a photo of a shore), ``real`` the image with water zeroed,
    ``virtual`` the image flipped vertically."""
    w, h = size
    gen = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, h, w, generator=gen)
    mask = torch.zeros(batch, 1, h, w)
    mask[:, :, h // 2 :] = 1.0
    inputs = {
        "image": image,
        "mask": mask,
        "real": image * (1.0 - mask),
        "virtual": torch.flip(image, dims=[2]),
    }
    return {k: inputs[k].to(device) for k in SPECS[name]["inputs"]}


def _dynamic_axes(name: str) -> dict[str, dict[int, str]]:
    axes: dict[str, dict[int, str]] = {}
    for inp in SPECS[name]["inputs"]:
        axes[inp] = {0: "batch", 2: "height", 3: "width"}
    for out in SPECS[name]["outputs"]:
        axes[out] = {0: "batch"} if name == "pose" else {0: "batch", 2: "height", 3: "width"}
    return axes


def onnx_model(
    name: str, net: nn.Module, opset: int = OPSET, exporter: str = "torchscript"
) -> bytes:
    """Serialised ONNX model of network ``name`` (``segmentation``, ``depth``, ``pose``).

    ``net`` is exported in eval mode on CPU (a copy; the module itself is not changed).
    Raises :class:`UserError` when the exporter is missing or fails.
    """
    if name not in SPECS:
        raise ValueError(f"unknown network {name!r}; valid: {', '.join(SPECS)}")
    if exporter not in EXPORTERS:
        raise UserError(f"--exporter must be one of {', '.join(EXPORTERS)}, got {exporter!r}")
    if opset < 17:
        raise UserError(f"--opset must be >= 17, got {opset}")
    import copy

    graph = _GRAPHS[name](copy.deepcopy(net).float().cpu().eval()).eval()
    inputs = sample_inputs(name)
    args = tuple(inputs.values())
    spec = SPECS[name]
    buffer = _io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if exporter == "torchscript":
                torch.onnx.export(
                    graph, args, buffer, dynamo=False, opset_version=opset,
                    input_names=list(spec["inputs"]), output_names=list(spec["outputs"]),
                    dynamic_axes=_dynamic_axes(name), do_constant_folding=True,
                )  # fmt: skip
                return buffer.getvalue()
            return _dynamo_export(graph, name, inputs, opset)
        except (ImportError, ModuleNotFoundError) as exc:
            raise UserError(
                f"ONNX export needs the onnx package (and onnxscript for --exporter dynamo): {exc}"
            ) from None


def _dynamo_export(
    graph: nn.Module, name: str, inputs: Mapping[str, torch.Tensor], opset: int
) -> bytes:
    batch = torch.export.Dim("batch", min=1, max=1024)
    height = torch.export.Dim("height", min=32, max=8192)
    width = torch.export.Dim("width", min=32, max=8192)
    params = list(inputs)  # the forward's argument names equal the input names
    shapes = {p: {0: batch, 2: height, 3: width} for p in params}
    program = torch.onnx.export(
        graph, tuple(inputs.values()), dynamo=True, opset_version=max(opset, 18),
        input_names=list(SPECS[name]["inputs"]), output_names=list(SPECS[name]["outputs"]),
        dynamic_shapes=shapes, verbose=False,
    )  # fmt: skip
    return program.model_proto.SerializeToString()


def _torch_outputs(name: str, net: nn.Module, inputs: Mapping[str, torch.Tensor]) -> list:
    with torch.inference_mode():
        out = _GRAPHS[name](net).eval()(*inputs.values())
    return [o.float() for o in out]


def parity(
    name: str,
    net: nn.Module,
    model: bytes | str | os.PathLike,
    inputs: Mapping[str, torch.Tensor] | None = None,
    size: tuple[int, int] = (96, 48),
) -> dict[str, float]:
    """Max abs difference between onnxruntime and PyTorch per output of network ``name``.

    ``inputs`` default to :func:`sample_inputs` at ``size`` (not the traced size). For
    ``depth`` the relative difference is reported too (``depth_rel``): depth is ``1/inv``
    and its absolute error grows with depth.
    """
    from reflectdepth.runtime import OnnxNetwork

    inputs = dict(inputs if inputs is not None else sample_inputs(name, size, seed=1))
    net = net.eval()
    ref = _torch_outputs(name, net, inputs)
    got = OnnxNetwork(model)(**inputs)
    diffs = {}
    for key, r in zip(SPECS[name]["outputs"], ref, strict=True):
        g = got[key].to(r.device)
        if g.shape != r.shape:
            raise RuntimeError(f"{name}.onnx output {key}: shape {tuple(g.shape)} != {r.shape}")
        diffs[key] = float((g - r).abs().max())
        if key == "depth":
            diffs["depth_rel"] = float(((g - r).abs() / r.abs().clamp_min(1e-6)).max())
    return diffs


def export_onnx(
    out_dir: str | os.PathLike,
    networks: Mapping[str, nn.Module],
    *,
    opset: int = OPSET,
    exporter: str = "torchscript",
    check: bool = True,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``NAME.onnx`` for each of ``networks`` and ``onnx.json`` into ``out_dir``.

    ``check`` runs each graph in onnxruntime against PyTorch (:func:`parity`) and records
    the differences. Files are written atomically (all graphs are built before any is
    written). Returns the manifest (the content of ``onnx.json``).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"--onnx {out}: exists and is not a folder")
    nets = {k: v for k, v in networks.items() if v is not None and k in SPECS}
    if not nets:
        raise UserError("no segmentation, depth or pose network to export")
    models = {name: onnx_model(name, net, opset, exporter) for name, net in nets.items()}
    manifest: dict[str, Any] = {
        "format": ONNX_FORMAT,
        "version": 1,
        "opset": opset,
        "exporter": exporter,
        "torch": torch.__version__,
        **dict(meta or {}),
        "networks": {},
    }
    for name, net in nets.items():
        entry: dict[str, Any] = {
            "file": f"{name}.onnx",
            "inputs": list(SPECS[name]["inputs"]),
            "outputs": list(SPECS[name]["outputs"]),
            "dynamic_axes": {k: list(v.values()) for k, v in _dynamic_axes(name).items()},
            "config": dict(getattr(net, "config", {})),
        }
        if name == "depth":
            entry.update(min_depth=net.min_depth, max_depth=net.max_depth)
        if check:
            entry["parity_max_abs_diff"] = parity(name, net, models[name])
        manifest["networks"][name] = entry
    out.mkdir(parents=True, exist_ok=True)
    for name, model in models.items():
        with io.atomic_path(out / f"{name}.onnx") as tmp:
            Path(tmp).write_bytes(model)
    io.write_json(out / "onnx.json", manifest)
    return manifest


def onnx_runtime_networks(
    networks: Mapping[str, nn.Module], device: torch.device | str = "cpu"
) -> dict[str, Any]:
    """onnxruntime stand-ins for ``networks``, exported in memory (used by the Predictor)."""
    models = {name: onnx_model(name, net) for name, net in networks.items() if name in SPECS}
    from reflectdepth.runtime import onnx_networks

    return onnx_networks({k: networks[k] for k in models}, models, device)
