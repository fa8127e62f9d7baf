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

from reflectdepth import checkpoints
from reflectdepth.errors import UserError
from reflectdepth.networks import bundle_state, networks_from_bundle

EXPORT_FORMAT = "reflectdepth-networks"
EXPORT_NAME = "model"


STORAGE_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def export_networks(
    path: str | os.PathLike,
    networks: Mapping[str, torch.nn.Module],
    extra: Mapping[str, Any] | None = None,
    storage_dtype: str = "float32",
) -> Path:
    """Write ``networks`` (name → module) as one safetensors file + JSON config; returns it.

    ``path`` is ``NAME`` or ``NAME.safetensors``; ``extra`` adds keys to the JSON config
    (``kind``, ``input_size``, ``train_config``...). ``storage_dtype`` ``"float16"`` (or
    ``"bfloat16"``) stores the floating-point tensors at half the size; loading copies them
    into float32 modules, so inference still runs in float32 (the shipped model uses this).
    """
    if storage_dtype not in STORAGE_DTYPES:
        raise UserError(
            f"storage_dtype must be one of {sorted(STORAGE_DTYPES)}, got {storage_dtype!r}"
        )
    state, configs = bundle_state({k: v for k, v in networks.items() if v is not None})
    dtype = STORAGE_DTYPES[storage_dtype]
    state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    config = {"format": EXPORT_FORMAT, "version": 1, **dict(extra or {}), "networks": configs}
    config["storage_dtype"] = storage_dtype
    return checkpoints.save_weights(path, state, config)


def load_networks(
    path: str | os.PathLike, names: Iterable[str] | None = None
) -> tuple[dict[str, torch.nn.Module], dict[str, Any]]:
    """Networks (eval mode, CPU) and the JSON config of an :func:`export_networks` file."""
    state, config = checkpoints.load_weights(path)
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


def merge_exports(
    path: str | os.PathLike,
    sources: Iterable[str | os.PathLike],
    storage_dtype: str = "float32",
) -> Path:
    """Merge several exports (e.g. a segmentation run and a depth run) into one file.

    Networks and config as :func:`load_merged`, plus ``"sources"`` listing the merged files;
    ``storage_dtype`` as in :func:`export_networks`. This is how the shipped default model
    (``reflectdepth/weights/default``, float16 storage) is assembled.
    """
    sources = [Path(s) for s in sources]
    if not sources:
        raise UserError("merge_exports: no source exports given")
    networks, config = load_merged(sources)
    extra = {k: v for k, v in config.items() if k not in ("format", "version", "networks")}
    extra["sources"] = [str(s) for s in sources]
    extra.pop("storage_dtype", None)
    return export_networks(path, networks, extra, storage_dtype)
