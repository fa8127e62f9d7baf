"""Training: Lightning systems composing the plain networks and losses, configs, entry points.

``train_segmentation`` / ``train_depth`` (see :mod:`reflectdepth.training.run`) are what the
CLI calls; :class:`SegmentationSystem` and :class:`DepthSystem` are the LightningModules;
:func:`load_config` resolves a run's configuration; :func:`load_networks` reads an exported
``model.safetensors`` without Lightning (:mod:`reflectdepth.training.export`);
:class:`DepthObjective` is DepthSystem's loss without Lightning (test-time refinement calls
it, :mod:`reflectdepth.training.objective`). Attributes are imported lazily, so importing
``reflectdepth.training.config``, ``.export`` or ``.objective`` does not pull in Lightning.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "train_segmentation": "run",
    "train_depth": "run",
    "export_checkpoint": "run",
    "export_networks": "export",
    "load_networks": "export",
    "build_trainer": "run",
    "SegmentationSystem": "segmentation",
    "DepthSystem": "depth",
    "complete_with_plane": "depth",
    "silog_loss": "objective",
    "DepthObjective": "objective",
    "load_config": "config",
    "config_keys": "config",
    "parse_overrides": "config",
    "write_config": "config",
    "DepthConfig": "config",
    "SegConfig": "config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'reflectdepth.training' has no attribute {name!r}")
    module = importlib.import_module(f"reflectdepth.training.{_EXPORTS[name]}")
    return getattr(module, name)


def __dir__() -> list[str]:
    return __all__
