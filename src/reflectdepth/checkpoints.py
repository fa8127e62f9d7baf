"""Checkpoints: safetensors weights with their configuration as JSON beside them
(``NAME.safetensors`` + ``NAME.json``; the config is in the safetensors metadata too).
``.ckpt``/``.pt`` files load with ``torch.load(weights_only=True)`` only. Written atomically
(:func:`reflectdepth.io.atomic_path`); a missing, corrupt or unsafe file raises
:class:`UserError` naming it. Also reachable as ``reflectdepth.io.save_weights`` /
``load_weights``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from reflectdepth.errors import UserError
from reflectdepth.io import (
    PathLike,
    _existing_file,
    _json_default,
    _nan_to_none,
    _reason,
    atomic_path,
    read_json,
    write_json,
)

__all__ = ["load_weights", "save_weights"]


def _weights_paths(path: PathLike) -> tuple[Path, Path]:
    path = Path(path)
    base = path.with_suffix("") if path.suffix.lower() == ".safetensors" else path
    return base.with_name(base.name + ".safetensors"), base.with_name(base.name + ".json")


def save_weights(path: PathLike, state_dict: Mapping[str, Any], config: Mapping[str, Any]) -> Path:
    """Save ``state_dict`` as ``NAME.safetensors`` and ``config`` as ``NAME.json`` beside it.

    ``path`` is ``NAME`` or ``NAME.safetensors``. Both files are written atomically; the config
    is also stored in the safetensors metadata (key ``"config"``), so the weights file alone is
    enough to rebuild the model. Tensors are copied to CPU and made contiguous. Returns the
    safetensors path.
    """
    import torch
    from safetensors.torch import save_file

    weights_path, config_path = _weights_paths(path)
    tensors = {}
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"state_dict['{key}'] is a {type(value).__name__}, not a tensor")
        tensors[key] = value.detach().to("cpu").contiguous().clone()  # clone: no shared storage
    config_text = json.dumps(_nan_to_none(dict(config)), default=_json_default, allow_nan=False)
    with atomic_path(weights_path) as tmp:
        save_file(tensors, str(tmp), metadata={"config": config_text, "format": "pt"})
    write_json(config_path, json.loads(config_text))
    return weights_path


def load_weights(path: PathLike) -> tuple[dict[str, Any], dict[str, Any]]:
    """Load ``(state_dict, config)`` saved by :func:`save_weights` (tensors on CPU).

    ``path`` is ``NAME``, ``NAME.safetensors``, or a ``.ckpt``/``.pt``/``.pth`` file loaded
    with ``torch.load(weights_only=True)`` (a Lightning checkpoint gives its ``state_dict`` and
    ``hyper_parameters``). The config comes from ``NAME.json`` beside the weights, else from
    the safetensors metadata, else ``{}``. Missing, corrupt or unsafe files raise
    :class:`UserError` naming the file.
    """
    import torch

    path = Path(path)
    if path.suffix.lower() in (".ckpt", ".pt", ".pth"):
        path = _existing_file(path)
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # pickle, zip and safety errors all surface here
            raise UserError(f"cannot read checkpoint: {path} ({_reason(exc)})") from None
        if isinstance(obj, Mapping) and "state_dict" in obj:
            state, config = obj["state_dict"], obj.get("hyper_parameters") or {}
        else:
            state, config = obj, {}
        if not isinstance(state, Mapping) or not all(
            isinstance(v, torch.Tensor) for v in state.values()
        ):
            raise UserError(f"cannot read checkpoint: {path} (no state_dict of tensors in it)")
        return dict(state), dict(config)

    from safetensors import safe_open

    weights_path, config_path = _weights_paths(path)
    weights_path = _existing_file(weights_path)
    try:
        state, metadata = {}, {}
        with safe_open(str(weights_path), framework="pt", device="cpu") as fh:
            metadata = fh.metadata() or {}
            for key in fh.keys():
                state[key] = fh.get_tensor(key)
    except Exception as exc:  # safetensors raises its own SafetensorError and others
        raise UserError(f"cannot read checkpoint: {weights_path} ({_reason(exc)})") from None
    if config_path.is_file():
        config = read_json(config_path)
    elif "config" in metadata:
        try:
            config = json.loads(metadata["config"])
        except json.JSONDecodeError:
            raise UserError(
                f"cannot read checkpoint: {weights_path} (bad config metadata)"
            ) from None
    else:
        config = {}
    if not isinstance(config, dict):
        raise UserError(f"cannot read checkpoint config: {config_path} (not a JSON object)")
    return state, config
