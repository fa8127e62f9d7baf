"""Plain ``nn.Module`` networks of the method, and one factory that builds them by name.

Every network keeps its constructor arguments in ``net.config`` (a JSON-serialisable dict),
so ``build_network(name, net.config)`` rebuilds the same architecture — that is how saved
weights (safetensors + JSON config) are loaded back. Nothing here imports Lightning.

=================  ==================================================================
name               network
=================  ==================================================================
``segmentation``   :class:`SegmentationNet`: image -> water probability (+ logits)
``depth``          :class:`DepthNet`: image (+ water mask) -> bounded z-depth
``pose``           :class:`PoseNet`: (I_real, I_virtual) -> mirror pose and water plane
=================  ==================================================================
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import nn

from reflectdepth.networks.posenet import PoseNet, adapt_input_conv
from reflectdepth.networks.unet import (
    DepthNet,
    DepthOutput,
    SegmentationNet,
    SegmentationOutput,
    UNet,
    disp_to_depth,
    upsample_to,
)

NETWORKS: dict[str, type[nn.Module]] = {
    "segmentation": SegmentationNet,
    "depth": DepthNet,
    "pose": PoseNet,
}


def build_network(
    name: str, config: Mapping[str, Any] | None = None, **overrides: Any
) -> nn.Module:
    """Build the network ``name`` (a key of :data:`NETWORKS`) from a config dict.

    ``config`` is a network's ``.config`` (or any subset of its constructor arguments);
    ``overrides`` replace entries of it (e.g. ``pretrained_path=`` for the PoseNet).
    Unknown names or arguments raise ``ValueError`` listing the valid ones.
    """
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; valid: {', '.join(NETWORKS)}")
    cls = NETWORKS[name]
    kwargs = {**dict(config or {}), **overrides}
    valid = [p for p in inspect.signature(cls).parameters]
    unknown = sorted(set(kwargs) - set(valid))
    if unknown:
        raise ValueError(f"{name} network: unknown arguments {unknown}; valid: {', '.join(valid)}")
    return cls(**kwargs)


def bundle_state(
    networks: Mapping[str, nn.Module],
) -> tuple[dict[str, torch.Tensor], dict[str, dict[str, Any]]]:
    """Flatten named networks into one state dict and their configs, for one weights file.

    ``networks`` maps registry names (``"segmentation"``, ``"depth"``, ``"pose"``) to
    modules; keys become ``"<name>.<parameter>"``. Returns ``(state_dict, configs)`` where
    ``configs[name]`` is that network's ``.config`` — save them with
    :func:`reflectdepth.checkpoints.save_weights` (e.g. under a ``"networks"`` key of the
    JSON config).
    """
    state: dict[str, torch.Tensor] = {}
    configs: dict[str, dict[str, Any]] = {}
    for name, net in networks.items():
        if name not in NETWORKS or not isinstance(net, NETWORKS[name]):
            raise ValueError(f"bundle_state: {name!r} must be a {', '.join(NETWORKS)} network")
        configs[name] = dict(net.config)
        state.update({f"{name}.{k}": v for k, v in net.state_dict().items()})
    return state, configs


def networks_from_bundle(
    state: Mapping[str, torch.Tensor],
    configs: Mapping[str, Mapping[str, Any]],
    names: Iterable[str] | None = None,
) -> dict[str, nn.Module]:
    """Rebuild networks from :func:`bundle_state` output, loading weights strictly.

    ``names`` selects some of the bundled networks (default: all in ``configs``). Returned
    modules are in eval mode on CPU. Missing or mismatched weights raise ``ValueError``.
    """
    out: dict[str, nn.Module] = {}
    for name in list(names) if names is not None else list(configs):
        if name not in configs:
            raise ValueError(f"no {name!r} network in this bundle (has: {', '.join(configs)})")
        net = build_network(name, configs[name])
        prefix = f"{name}."
        own = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
        try:
            net.load_state_dict(own, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"{name} weights do not fit its config: {exc}") from None
        out[name] = net.eval()
    return out


__all__ = [
    "NETWORKS",
    "DepthNet",
    "DepthOutput",
    "PoseNet",
    "SegmentationNet",
    "SegmentationOutput",
    "UNet",
    "adapt_input_conv",
    "build_network",
    "bundle_state",
    "networks_from_bundle",
    "disp_to_depth",
    "upsample_to",
]
