"""Data: the on-disk dataset (DESIGN.md §4), its Lightning DataModule, and the generator.

``WaterSceneDataset`` reads the layout with K-aware resize/crop (``dataset.py``);
``WaterSceneDataModule`` wraps it for Lightning (``datamodule.py``). Both are imported lazily
on first use, so ``reflectdepth.data.synth`` pays for neither torch nor Lightning.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SampleError": "dataset",
    "WaterSceneDataset": "dataset",
    "convert_folder": "dataset",
    "crop_sample": "dataset",
    "deterministic_split": "dataset",
    "hflip_sample": "dataset",
    "parse_size": "dataset",
    "resize_sample": "dataset",
    "WaterSceneDataModule": "datamodule",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f"reflectdepth.data.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'reflectdepth.data' has no attribute '{name}'")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
