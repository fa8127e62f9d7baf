"""Lightning DataModule over :class:`~reflectdepth.data.dataset.WaterSceneDataset`.

Train, validation and test loaders for one dataset folder. Only the training set is
augmented (``crop="random"`` becomes a centre crop for validation/test, and ``hflip`` and
``photometric`` are off there). Worker processes persist between epochs when
``num_workers > 0``; memory is pinned only when CUDA is available. Batches are the
dataset's sample dicts collated by PyTorch's default collate (tensors stacked along a new
batch dim, ``"name"`` a list of str).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader

from reflectdepth.data.dataset import WaterSceneDataset, deterministic_split, parse_size
from reflectdepth.errors import UserError

__all__ = ["WaterSceneDataModule"]


class WaterSceneDataModule(pl.LightningDataModule):
    """Data for training and evaluating on one folder in the DESIGN.md §4 layout.

    Args:
        root: dataset folder.
        size: ``(W, H)`` or ``"WxH"`` network input size (``None`` = size on disk; then all
            images must share one size to be batched).
        batch_size: samples per batch (all loaders).
        num_workers: DataLoader worker processes (0 = load in the main process).
        train_split, val_split, test_split: split names or list files (see the dataset).
        val_holdout: when > 0, validate on this many samples of the training split instead
            of ``val_split``, and train on the others (drawn reproducibly with
            :func:`~reflectdepth.data.dataset.deterministic_split` and the dataset's
            ``seed``). For datasets with only train and test lists: checkpoints chosen by
            the validation score are then not chosen on the test split.
        crop: ``None``, ``"center"`` or ``"random"`` (random for training only).
        hflip: left-right flip probability for training.
        photometric: probability of a photometric variant (``"image_aug"``) for training.
        dataset_kwargs: other :class:`WaterSceneDataset` arguments (``depth_scale``,
            ``max_depth``, ``default_fov``, ``skip_bad``, ``test_fraction``, ``seed``,
            ``require_depth``, ``require_mask``, ``dirs``).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        size: tuple[int, int] | str | None = None,
        batch_size: int = 8,
        num_workers: int = 0,
        train_split: str | None = "train",
        val_split: str | None = "test",
        test_split: str | None = "test",
        val_holdout: int = 0,
        crop: str | None = None,
        hflip: float = 0.0,
        photometric: float = 0.0,
        **dataset_kwargs: Any,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise UserError(f"batch_size must be >= 1, got {batch_size}")
        if num_workers < 0:
            raise UserError(f"num_workers must be >= 0, got {num_workers}")
        if int(val_holdout) != val_holdout or val_holdout < 0:
            raise UserError(f"val_holdout must be an integer >= 0, got {val_holdout}")
        # save_hyperparameters() reads the arguments from this frame: store the root as a str
        # so checkpoints holding it load with weights_only=True.
        root = str(root)
        self.root = root
        self.size = parse_size(size)
        self.batch_size, self.num_workers = int(batch_size), int(num_workers)
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.val_holdout = int(val_holdout)
        self._holdout: tuple[list[str], list[str]] | None = None  # (train, val) names
        self.crop, self.hflip, self.photometric = crop, hflip, photometric
        self.dataset_kwargs: Mapping[str, Any] = dataset_kwargs
        self.datasets: dict[str, WaterSceneDataset] = {}
        self.save_hyperparameters()

    def _split(self, stage: str) -> str | list[str] | None:
        """The split argument of ``stage``'s dataset (name lists when holding out)."""
        if self.val_holdout == 0 or stage not in ("train", "val"):
            return self.splits[stage]
        if self._holdout is None:
            names = WaterSceneDataset(
                self.root, split=self.splits["train"], **self.dataset_kwargs
            ).names
            if self.val_holdout >= len(names):
                raise UserError(
                    f"val_holdout={self.val_holdout} leaves no training samples "
                    f"({len(names)} in split {self.splits['train']!r})"
                )
            seed = int(self.dataset_kwargs.get("seed", 0))
            self._holdout = deterministic_split(names, self.val_holdout / len(names), seed)
        train, val = self._holdout
        return train if stage == "train" else val

    def _dataset(self, stage: str) -> WaterSceneDataset:
        if stage not in self.datasets:
            train = stage == "train"
            crop = self.crop if train or self.crop is None else "center"
            self.datasets[stage] = WaterSceneDataset(
                self.root,
                split=self._split(stage),
                size=self.size,
                crop=crop,
                hflip=self.hflip if train else 0.0,
                photometric=self.photometric if train else 0.0,
                **self.dataset_kwargs,
            )
        return self.datasets[stage]

    def setup(self, stage: str | None = None) -> None:
        """Build (and validate) the datasets the Lightning ``stage`` needs."""
        wanted = {
            "fit": ("train", "val"),
            "validate": ("val",),
            "test": ("test",),
            "predict": ("test",),
        }.get(stage or "", ("train", "val", "test"))
        for name in wanted:
            self._dataset(name)

    def _loader(self, stage: str, shuffle: bool) -> DataLoader:
        dataset = self._dataset(stage)
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            pin_memory=torch.cuda.is_available(),
            # a last batch of one sample upsets batch norm; keep it when it is all there is
            drop_last=shuffle and len(dataset) > self.batch_size,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
