"""Network exports: several networks in one safetensors file with a JSON config.

Keys are ``"<network>.<parameter>"`` with the registry names of
:mod:`reflectdepth.networks` (``segmentation``, ``depth``, ``pose``); the JSON config is
``{"format": "reflectdepth-networks", "version": 1, "networks": {name: net.config}, ...}``
plus whatever the writer adds (a training run adds ``kind``, ``input_size``,
``train_config``, ``checkpoint``). Loading needs neither Lightning nor a checkpoint.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from reflectdepth import io
from reflectdepth.errors import UserError
from reflectdepth.networks import bundle_state, networks_from_bundle

EXPORT_FORMAT = "reflectdepth-networks"
EXPORT_NAME = "model"


def export_networks(
    path: str | os.PathLike,
    networks: Mapping[str, torch.nn.Module],
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``networks`` (name → module) as one safetensors file + JSON config; returns it.

    ``path`` is ``NAME`` or ``NAME.safetensors``; ``extra`` adds keys to the JSON config
    (``kind``, ``input_size``, ``train_config``...).
    """
    state, configs = bundle_state({k: v for k, v in networks.items() if v is not None})
    config = {"format": EXPORT_FORMAT, "version": 1, **dict(extra or {}), "networks": configs}
    return io.save_weights(path, state, config)


def load_networks(
    path: str | os.PathLike, names: Iterable[str] | None = None
) -> tuple[dict[str, torch.nn.Module], dict[str, Any]]:
    """Networks (eval mode, CPU) and the JSON config of an :func:`export_networks` file."""
    state, config = io.load_weights(path)
    if config.get("format") != EXPORT_FORMAT or "networks" not in config:
        raise UserError(f"{path}: not a reflectdepth network export (model.safetensors)")
    try:
        return networks_from_bundle(state, config["networks"], names), config
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None


def load_merged(
    sources: Iterable[str | os.PathLike],
) -> tuple[dict[str, torch.nn.Module], dict[str, Any]]:
    """Networks of several exports merged (later sources win for a shared network).

    The config returned is that of the source holding the depth network (else the first).
    """
    networks: dict[str, torch.nn.Module] = {}
    config: dict[str, Any] = {}
    for source in sources:
        nets, cfg = load_networks(source)
        networks.update(nets)
        if "depth" in nets or not config:
            config = cfg
    return networks, config


def merge_exports(path: str | os.PathLike, sources: Iterable[str | os.PathLike]) -> Path:
    """Merge several exports (e.g. a segmentation run and a depth run) into one file.

    Networks and config as :func:`load_merged`, plus ``"sources"`` listing the merged files.
    This is how the shipped default model (``reflectdepth/weights/default``) is assembled.
    """
    sources = [Path(s) for s in sources]
    if not sources:
        raise UserError("merge_exports: no source exports given")
    networks, config = load_merged(sources)
    extra = {k: v for k, v in config.items() if k not in ("format", "version", "networks")}
    extra["sources"] = [str(s) for s in sources]
    return export_networks(path, networks, extra)
