"""A ``torch`` Dataset for water scenes on disk (DESIGN.md §4), with K-aware resize and crop.

Layout (folder names configurable through ``dirs``)::

    ROOT/rgb/NAME.png|jpg        8-bit RGB (any image Pillow reads; see io.read_image)
    ROOT/depth/NAME.npy|exr|png  z-depth, metres; 16-bit PNG = metres * depth_scale;
                                 0 / NaN / inf = invalid
    ROOT/mask/NAME.png           water = nonzero
    ROOT/cameras.json            optional: {"NAME": {"K": 3x3, "camera_height": h,
                                   "plane": {"normal": [3], "distance": d},
                                   "width": W, "height": H, ...}}
    ROOT/splits/train.txt, test.txt   optional, one NAME per line ('#' comments allowed)

A sample is a dict (the batch schema, written once here)::

    "image"          float32 (3, H, W) RGB in [0, 1]
    "image_aug"      float32 (3, H, W) photometric variant (only with ``photometric > 0``)
    "depth"          float32 (1, H, W) z-depth, 0 = invalid (all 0 when has_depth is False)
    "mask"           float32 (1, H, W) water = 1, else 0 (all 0 when has_mask is False)
    "K"              float32 (3, 3) intrinsics of this (resized/cropped/flipped) image, pixels
    "plane_normal"   float32 (3,) unit water-plane normal, camera frame (0 when unknown)
    "plane_distance" float32 () camera-to-plane distance d (0 when unknown)
    "has_plane"      bool ()
    "camera_height"  float32 () metres, NaN when unknown
    "has_depth"      bool ()   depth file present
    "has_mask"       bool ()   mask file present
    "original_size"  int64 (2,) (W, H) of the files on disk
    "name"           str

Intrinsics come from ``cameras.json`` ``"K"`` (for the image size on disk; if the entry also
gives ``"width"``/``"height"`` and they differ from the files, K is rescaled to the files),
else from ``default_fov`` (horizontal field of view, degrees, centred principal point), else
:func:`reflectdepth.geometry.default_intrinsics` (``fx = fy = 0.58·W``, centred).

Resizing (``size=(W, H)``) follows the pixel-edge convention ``u' = sx·(u + 0.5) - 0.5`` of
:func:`reflectdepth.geometry.scale_intrinsics`: the image is resized bilinearly (antialiased
when shrinking), depth and mask by nearest neighbour at exactly that mapping, so every
output depth is one of the input depths (invalid pixels never blend into valid ones, no
"flying pixels" at edges) and masks stay binary. With ``crop="center"|"random"`` the image is
first scaled uniformly to cover ``size`` and then cropped (the crop shifts ``cx, cy``).
``hflip`` mirrors left-right with that probability (``cx' = W - 1 - cx``, ``n_x' = -n_x``).
``photometric`` adds ``"image_aug"``, a colour/tone/blur/noise/JPEG variant for the networks'
input (:mod:`reflectdepth.data.augment`), with that probability (else the clean image).

Files are checked when the dataset is built, from their headers only (existence, format,
sizes of rgb/depth/mask agree, cameras.json entries): a bad sample raises a
:class:`UserError` naming the file, or with ``skip_bad=True`` is dropped with a logged
warning. A file that is corrupt past its header is found when it is loaded: then
:class:`SampleError` (a ``UserError``) names it, and stays a one-line message even when
raised inside a DataLoader worker; with ``skip_bad=True`` the next good sample is returned
instead, with a warning.
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from reflectdepth import geometry, io
from reflectdepth.data.augment import photometric_augment
from reflectdepth.errors import UserError

__all__ = [
    "DEFAULT_DIRS",
    "SampleError",
    "WaterSceneDataset",
    "convert_folder",
    "crop_sample",
    "deterministic_split",
    "hflip_sample",
    "parse_size",
    "resize_sample",
]

log = logging.getLogger(__name__)

DEFAULT_DIRS = {"rgb": "rgb", "depth": "depth", "mask": "mask"}


class SampleError(UserError):
    """A sample that could not be loaded; the message names the file.

    DataLoader workers re-raise an exception in the main process as ``type(text)`` where
    ``text`` embeds the worker's whole traceback; this class keeps only the original
    one-line message so the CLI can still print one clear line.
    """

    def __init__(self, message: str) -> None:
        marker = f"{type(self).__module__}.{type(self).__qualname__}: "
        if message.startswith("Caught ") and marker in message:
            message = message.rsplit(marker, 1)[1].strip()
        super().__init__(message)


# --------------------------------------------------------------------------------------------
# sizes and splits


def parse_size(size: Any, name: str = "size") -> tuple[int, int] | None:
    """``(W, H)`` from ``None``, ``"WxH"`` or a pair of positive ints; :class:`UserError`
    naming ``name`` otherwise."""
    if size is None:
        return None
    if isinstance(size, str):
        parts = size.lower().split("x")
        try:
            size = tuple(int(p) for p in parts)
        except ValueError:
            raise UserError(f"{name} must be WxH (e.g. 512x256), got '{size}'") from None
    try:
        width, height = (int(s) for s in size)
    except (TypeError, ValueError):
        raise UserError(f"{name} must be (W, H) or 'WxH', got {size!r}") from None
    if width < 1 or height < 1:
        raise UserError(f"{name} must be positive, got {width}x{height}")
    return width, height


def deterministic_split(
    names: Sequence[str], test_fraction: float = 0.2, seed: int = 0
) -> tuple[list[str], list[str]]:
    """Split ``names`` into ``(train, test)``, both sorted, reproducibly.

    The sorted names are shuffled with ``numpy.random.default_rng(seed)`` and the first
    ``round(test_fraction · N)`` go to test (at least one sample stays in train when
    ``N >= 2``). WRS's 2600/651 is ``test_fraction ≈ 0.2``.
    """
    if not 0.0 <= test_fraction <= 1.0:
        raise UserError(f"test_fraction must be in [0, 1], got {test_fraction}")
    ordered = sorted(names)
    n_test = int(round(test_fraction * len(ordered)))
    if test_fraction < 1.0 and len(ordered) >= 2:
        n_test = min(n_test, len(ordered) - 1)
    order = np.random.default_rng(seed).permutation(len(ordered))
    test = {ordered[i] for i in order[:n_test]}
    return [n for n in ordered if n not in test], [n for n in ordered if n in test]


def _read_split_file(path: Path) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read split file: {path} ({exc})") from None
    names = []
    for line in lines:
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        stem, suffix = os.path.splitext(line)
        names.append(stem if suffix.lower() in io.IMAGE_SUFFIXES else line)
    return names


# --------------------------------------------------------------------------------------------
# transforms on samples (tensors; usable outside the dataset, e.g. by evaluation)


def _nearest_indices(n_in: int, n_out: int) -> torch.Tensor:
    # The input pixel containing the output pixel's centre under u' = s·(u + 0.5) - 0.5.
    idx = torch.floor((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out))
    return idx.clamp_(0, n_in - 1).long()


def resize_sample(sample: Mapping[str, Any], size: tuple[int, int]) -> dict[str, Any]:
    """Resize a sample to ``size = (W, H)``, updating ``K`` (see the module docstring).

    ``"image"`` ``(C, H, W)`` bilinear with antialiasing when shrinking; ``"depth"`` and
    ``"mask"`` nearest neighbour (values from the input only); ``"K"`` ``(3, 3)`` through
    :func:`reflectdepth.geometry.scale_intrinsics`. Other keys are copied.
    """
    out = dict(sample)
    height, width = sample["image"].shape[-2:]
    new_w, new_h = size
    if (new_w, new_h) == (width, height):
        return out
    image = sample["image"][None].float()
    image = F.interpolate(
        image, size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=True
    )
    out["image"] = image[0].clamp_(0.0, 1.0)
    rows, cols = _nearest_indices(height, new_h), _nearest_indices(width, new_w)
    for key in ("depth", "mask"):
        if key in sample:
            out[key] = sample[key][:, rows][:, :, cols].contiguous()
    sx, sy = new_w / width, new_h / height
    out["K"] = geometry.scale_intrinsics(sample["K"][None], sx, sy)[0]
    return out


def crop_sample(
    sample: Mapping[str, Any], left: int, top: int, width: int, height: int
) -> dict[str, Any]:
    """Crop pixels ``[top:top+height, left:left+width]``; ``cx -= left``, ``cy -= top``."""
    img_h, img_w = sample["image"].shape[-2:]
    if left < 0 or top < 0 or left + width > img_w or top + height > img_h:
        raise ValueError(
            f"crop {width}x{height} at ({left}, {top}) does not fit an image of {img_w}x{img_h}"
        )
    out = dict(sample)
    for key in ("image", "depth", "mask"):
        if key in sample:
            out[key] = sample[key][:, top : top + height, left : left + width].contiguous()
    out["K"] = geometry.crop_intrinsics(sample["K"][None], left, top)[0]
    return out


def hflip_sample(sample: Mapping[str, Any]) -> dict[str, Any]:
    """Mirror left-right: pixel ``u -> W - 1 - u``, so ``cx' = W - 1 - cx`` and the camera
    frame's x axis flips (plane normal ``n_x -> -n_x``; ``d`` unchanged)."""
    out = dict(sample)
    width = sample["image"].shape[-1]
    for key in ("image", "depth", "mask"):
        if key in sample:
            out[key] = sample[key].flip(-1)
    K = sample["K"].clone()
    K[0, 2] = (width - 1) - K[0, 2]
    K[0, 1] = -K[0, 1]
    out["K"] = K
    if "plane_normal" in sample:
        normal = sample["plane_normal"].clone()
        normal[0] = -normal[0]
        out["plane_normal"] = normal
    return out


# --------------------------------------------------------------------------------------------
# the dataset


@dataclass(frozen=True)
class _Record:
    """Files and camera metadata of one sample (validated at construction)."""

    name: str
    rgb: Path
    depth: Path | None
    mask: Path | None
    size: tuple[int, int]  # (W, H) on disk
    K: np.ndarray  # (3, 3) float64 for the size on disk
    normal: np.ndarray | None
    distance: float
    camera_height: float


class WaterSceneDataset(Dataset):
    """Water scenes in the DESIGN.md §4 layout (see the module docstring for the sample dict).

    Args:
        root: dataset folder.
        split: ``None`` (all samples), a split name (``splits/NAME.txt`` if present; else
            ``"train"``/``"test"`` is the complement of the other list when only that one
            exists, or else :func:`deterministic_split`), a path to a list file, or a
            list/tuple of sample names.
        size: ``(W, H)`` (or ``"WxH"``) output size, ``None`` = size on disk.
        crop: ``None`` resizes to ``size`` directly (aspect may change; K stays exact);
            ``"center"`` / ``"random"`` scale uniformly to cover ``size``, then crop.
        hflip: probability of a left-right flip (augmentation; 0 = never).
        photometric: probability of a photometric variant of the image, stored as
            ``"image_aug"`` beside the clean ``"image"`` (:mod:`reflectdepth.data.augment`;
            0 = no ``"image_aug"`` key).
        depth_scale: 16-bit PNG depth holds ``metres * depth_scale``.
        max_depth: depth beyond this is set invalid (``None`` keeps all).
        default_fov: horizontal FOV in degrees for samples without K (``None``: 0.58·W focal).
        skip_bad: drop unusable samples (warning) instead of raising.
        test_fraction, seed: deterministic split when no split file exists.
        require_depth, require_mask: a missing depth/mask file is an error; when ``False`` the
            sample gets zeros and ``has_depth``/``has_mask`` ``False``.
        dirs: folder names, default ``{"rgb": "rgb", "depth": "depth", "mask": "mask"}``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | os.PathLike | Sequence[str] | None = None,
        size: tuple[int, int] | str | None = None,
        *,
        crop: str | None = None,
        hflip: float = 0.0,
        photometric: float = 0.0,
        depth_scale: float = 256.0,
        max_depth: float | None = None,
        default_fov: float | None = None,
        skip_bad: bool = False,
        test_fraction: float = 0.2,
        seed: int = 0,
        require_depth: bool = True,
        require_mask: bool = True,
        dirs: Mapping[str, str] | None = None,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise UserError(f"{self.root}: dataset folder not found")
        self.size = parse_size(size)
        if crop not in (None, "center", "random"):
            raise UserError(f"crop must be None, 'center' or 'random', got {crop!r}")
        if crop is not None and self.size is None:
            raise UserError("crop needs a size (W, H)")
        if not 0.0 <= hflip <= 1.0:
            raise UserError(f"hflip must be a probability in [0, 1], got {hflip}")
        if not 0.0 <= photometric <= 1.0:
            raise UserError(f"photometric must be a probability in [0, 1], got {photometric}")
        if not (depth_scale > 0 and math.isfinite(depth_scale)):
            raise UserError(f"depth_scale must be a positive number, got {depth_scale}")
        if default_fov is not None and not 0.0 < default_fov < 180.0:
            raise UserError(f"default_fov must be in (0, 180) degrees, got {default_fov}")
        unknown = set(dirs or {}) - set(DEFAULT_DIRS)
        if unknown:
            raise UserError(f"dirs: unknown keys {sorted(unknown)} (expected rgb, depth, mask)")
        self.crop, self.hflip, self.photometric = crop, float(hflip), float(photometric)
        self.depth_scale, self.max_depth = float(depth_scale), max_depth
        self.default_fov, self.skip_bad = default_fov, skip_bad
        self.require_depth, self.require_mask = require_depth, require_mask
        self.dirs = {**DEFAULT_DIRS, **(dirs or {})}
        self.split = split
        label = f"<{len(split)} names>" if isinstance(split, (list, tuple)) else split

        rgb_files = self._scan_rgb()
        names = self._select(split, sorted(rgb_files), test_fraction, seed)
        cameras = self._read_cameras()
        records, problems = [], []
        for name in names:
            try:
                if name not in rgb_files:
                    raise UserError(
                        f"{self.root / self.dirs['rgb'] / name}.*: listed in split "
                        f"'{label}' but no such image"
                    )
                records.append(self._record(name, rgb_files[name], cameras.get(name)))
            except UserError as exc:
                problems.append(str(exc))
        if problems:
            if not skip_bad:
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise UserError(f"{problems[0]}{more}; pass skip_bad=True to drop bad samples")
            for problem in problems:
                log.warning("skipping sample: %s", problem)
        if not records:
            raise UserError(f"{self.root}: no usable samples (split {label!r})")
        self.records: list[_Record] = records
        self._bad: set[int] = set()

    # ------------------------------------------------------------------ construction

    def _scan_rgb(self) -> dict[str, Path]:
        rgb_dir = self.root / self.dirs["rgb"]
        if not rgb_dir.is_dir():
            raise UserError(f"{rgb_dir}: image folder not found")
        files: dict[str, Path] = {}
        for path in sorted(rgb_dir.iterdir()):
            if path.name.startswith(".") or path.suffix.lower() not in io.IMAGE_SUFFIXES:
                continue
            if path.stem in files:
                raise UserError(f"{path}: two images named '{path.stem}' ({files[path.stem].name})")
            files[path.stem] = path
        if not files:
            raise UserError(f"{rgb_dir}: no images ({', '.join(io.IMAGE_SUFFIXES)})")
        return files

    def _select(
        self,
        split: str | os.PathLike | Sequence[str] | None,
        names: list[str],
        test_fraction: float,
        seed: int,
    ) -> list[str]:
        if split is None:
            return names
        if isinstance(split, (list, tuple)):
            return [str(name) for name in split]
        is_name = isinstance(split, str) and not split.endswith(".txt")
        if not (is_name and "/" not in split and os.sep not in split):
            path = Path(split)
            if not path.is_file() and (self.root / path).is_file():
                path = self.root / path
            if not path.is_file():
                raise UserError(f"{path}: split file not found")
            return _read_split_file(path)
        splits_dir = self.root / "splits"
        if (splits_dir / f"{split}.txt").is_file():
            return _read_split_file(splits_dir / f"{split}.txt")
        if split in ("train", "test"):
            other = splits_dir / f"{'test' if split == 'train' else 'train'}.txt"
            if other.is_file():  # only the other list exists: this split is its complement
                excluded = set(_read_split_file(other))
                return [n for n in names if n not in excluded]
            train, test = deterministic_split(names, test_fraction, seed)
            return train if split == "train" else test
        raise UserError(
            f"split '{split}': no file {splits_dir / split}.txt; "
            "use 'train', 'test', None or a list file"
        )

    def _read_cameras(self) -> dict[str, Any]:
        path = self.root / "cameras.json"
        if not path.exists():
            return {}
        cameras = io.read_json(path)
        if not isinstance(cameras, dict):
            raise UserError(f"{path}: expected an object {{NAME: {{...}}}}")
        return cameras

    def _find(self, kind: str, name: str, suffixes: Sequence[str]) -> Path | None:
        folder = self.root / self.dirs[kind]
        for suffix in suffixes:
            for candidate in (folder / f"{name}{suffix}", folder / f"{name}{suffix.upper()}"):
                if candidate.is_file():
                    return candidate
        return None

    def _record(self, name: str, rgb: Path, entry: Any) -> _Record:
        size = io.image_size(rgb, "image")
        depth = self._find("depth", name, io.DEPTH_SUFFIXES)
        mask = self._find("mask", name, io.MASK_SUFFIXES)
        if depth is None and self.require_depth:
            folder = self.root / self.dirs["depth"]
            raise UserError(f"{folder / name}.(npy|exr|png): depth file not found (for {rgb})")
        if mask is None and self.require_mask:
            raise UserError(
                f"{self.root / self.dirs['mask'] / name}.png: mask not found (for {rgb})"
            )
        if depth is not None:
            _check_same_size(rgb, size, depth, io.depth_size(depth, self.depth_scale))
        if mask is not None:
            _check_same_size(rgb, size, mask, io.mask_size(mask))
        K, normal, distance, height = self._camera(name, entry, size)
        return _Record(name, rgb, depth, mask, size, K, normal, distance, height)

    def _camera(
        self, name: str, entry: Any, size: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray | None, float, float]:
        where = f"{self.root / 'cameras.json'} entry '{name}'"
        width, height = size
        entry = {} if entry is None else entry
        if not isinstance(entry, dict):
            raise UserError(f"{where}: expected an object")
        if entry.get("K") is not None:
            K = _float_array(entry["K"], (3, 3), f"{where}: K")
            if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]):
                raise UserError(f"{where}: K must be [[fx,s,cx],[0,fy,cy],[0,0,1]], fx, fy > 0")
            if entry.get("width") is not None and entry.get("height") is not None:
                ref_w, ref_h = parse_size(
                    (entry["width"], entry["height"]), f"{where}: width/height"
                )
                if (ref_w, ref_h) != size:  # K was given for another resolution of this image
                    K_t = torch.as_tensor(K, dtype=torch.float64)[None]
                    K = geometry.scale_intrinsics(K_t, width / ref_w, height / ref_h)[0].numpy()
        elif self.default_fov is not None:
            focal = (width / 2.0) / math.tan(math.radians(self.default_fov) / 2.0)
            K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
        else:
            K = geometry.default_intrinsics(width, height, dtype=torch.float64)[0].numpy()

        normal, distance = None, 0.0
        plane = entry.get("plane")
        if plane is not None:
            if not isinstance(plane, dict) or "normal" not in plane or "distance" not in plane:
                raise UserError(f"{where}: plane must be {{'normal': [3], 'distance': d}}")
            normal = _float_array(plane["normal"], (3,), f"{where}: plane normal")
            norm = float(np.linalg.norm(normal))
            if not norm > 1e-9:
                raise UserError(f"{where}: plane normal must be non-zero")
            normal = normal / norm
            distance = _positive(plane["distance"], f"{where}: plane distance")
        camera_height = entry.get("camera_height")
        camera_height = (
            math.nan
            if camera_height is None
            else _positive(camera_height, f"{where}: camera_height")
        )
        return K, normal, distance, camera_height

    # ------------------------------------------------------------------ loading

    def __len__(self) -> int:
        return len(self.records)

    @property
    def names(self) -> list[str]:
        """Sample names in index order."""
        return [r.name for r in self.records]

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index %= len(self)
        try:
            return self.load(index)
        except UserError as exc:
            if not self.skip_bad:
                raise SampleError(str(exc)) from None
            self._bad.add(index)
            log.warning("skipping sample '%s': %s", self.records[index].name, exc)
            first = exc
        for step in range(1, len(self)):
            other = (index + step) % len(self)
            if other in self._bad:
                continue
            try:
                return self.load(other)
            except UserError as exc:
                self._bad.add(other)
                log.warning("skipping sample '%s': %s", self.records[other].name, exc)
        raise SampleError(f"{self.root}: no sample could be loaded (first error: {first})")

    def load(self, index: int) -> dict[str, Any]:
        """Load and transform sample ``index``; raises :class:`UserError` for a bad file."""
        rec = self.records[index]
        image = io.read_image(rec.rgb)
        width, height = rec.size
        if image.shape[:2] != (height, width):
            raise UserError(f"{rec.rgb}: decoded as {image.shape[1]}x{image.shape[0]}")
        if rec.depth is not None:
            depth = io.read_depth(rec.depth, self.depth_scale)
            depth = io.clean_depth(depth, self.max_depth)
            _check_same_size(rec.rgb, rec.size, rec.depth, depth.shape[::-1])
        else:
            depth = np.zeros((height, width), np.float32)
        if rec.mask is not None:
            mask = io.read_mask(rec.mask)
            _check_same_size(rec.rgb, rec.size, rec.mask, mask.shape[::-1])
        else:
            mask = np.zeros((height, width), bool)

        sample: dict[str, Any] = {
            "image": torch.from_numpy(image).permute(2, 0, 1).float().div_(255.0),
            "depth": torch.from_numpy(depth)[None],
            "mask": torch.from_numpy(mask.astype(np.float32))[None],
            "K": torch.as_tensor(rec.K, dtype=torch.float64),
            "plane_normal": torch.as_tensor(
                rec.normal if rec.normal is not None else np.zeros(3), dtype=torch.float32
            ),
        }
        sample = self._transform(sample)
        sample["K"] = sample["K"].float()
        sample.update(
            plane_distance=torch.tensor(rec.distance, dtype=torch.float32),
            has_plane=torch.tensor(rec.normal is not None),
            camera_height=torch.tensor(rec.camera_height, dtype=torch.float32),
            has_depth=torch.tensor(rec.depth is not None),
            has_mask=torch.tensor(rec.mask is not None),
            original_size=torch.tensor(rec.size, dtype=torch.int64),
            name=rec.name,
        )
        return sample

    def _transform(self, sample: dict[str, Any]) -> dict[str, Any]:
        if self.size is not None:
            out_w, out_h = self.size
            if self.crop is None:
                sample = resize_sample(sample, self.size)
            else:
                height, width = sample["image"].shape[-2:]
                scale = max(out_w / width, out_h / height)
                cover = (max(out_w, round(width * scale)), max(out_h, round(height * scale)))
                sample = resize_sample(sample, cover)
                spare_w, spare_h = cover[0] - out_w, cover[1] - out_h
                if self.crop == "random":
                    left = int(torch.randint(spare_w + 1, ()).item())
                    top = int(torch.randint(spare_h + 1, ()).item())
                else:
                    left, top = spare_w // 2, spare_h // 2
                sample = crop_sample(sample, left, top, out_w, out_h)
        if self.hflip > 0 and float(torch.rand(())) < self.hflip:
            sample = hflip_sample(sample)
        if self.photometric > 0:  # every sample gets the key, so batches collate
            augment = float(torch.rand(())) < self.photometric
            image = sample["image"]
            sample["image_aug"] = photometric_augment(image) if augment else image
        return sample


def _check_same_size(rgb: Path, size: tuple[int, int], other: Path, other_size: Any) -> None:
    other_size = tuple(int(s) for s in other_size)
    if other_size != tuple(size):
        raise UserError(
            f"{other}: size {other_size[0]}x{other_size[1]} does not match the image "
            f"{rgb} ({size[0]}x{size[1]})"
        )


def _float_array(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"{what} must be numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape or not np.isfinite(arr).all():
        raise UserError(f"{what} must be finite numbers of shape {shape}, got {value!r}")
    return arr


def _positive(value: Any, what: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{what} must be a positive number, got {value!r}") from None
    if not (number > 0 and math.isfinite(number)):
        raise UserError(f"{what} must be a positive number, got {value!r}")
    return number


# --------------------------------------------------------------------------------------------
# converting another layout into this one

_TAG = r"(rgb|image|img|color|colour|left|depth|disp|mask|masks|seg|water|gt)"
_TAG_SUFFIX = re.compile(rf"[_\-. ]{_TAG}$", re.IGNORECASE)
_TAG_PREFIX = re.compile(rf"^{_TAG}[_\-. ]", re.IGNORECASE)


def _scene_key(path: Path) -> str:
    """``0001`` for ``0001_rgb.png``, ``rgb_0001.png``, ``0001-depth.npy``, ``0001.png``."""
    return _TAG_PREFIX.sub("", _TAG_SUFFIX.sub("", path.stem))


def _by_key(folder: Path | None, suffixes: Sequence[str]) -> dict[str, Path]:
    if folder is None:
        return {}
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: folder not found")
    files: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.name.startswith(".") or path.suffix.lower() not in suffixes:
            continue
        key = _scene_key(path)
        if key in files:
            raise UserError(f"{path}: same scene name '{key}' as {files[key]}")
        files[key] = path
    return files


def convert_folder(
    rgb_dir: str | os.PathLike,
    depth_dir: str | os.PathLike | None,
    mask_dir: str | os.PathLike | None,
    out: str | os.PathLike,
    *,
    depth_scale: float = 256.0,
    depth_unit: float = 1.0,
    require_all: bool = True,
    progress: bool = False,
) -> list[str]:
    """Copy RGB/depth/mask files from another layout into the DESIGN.md §4 layout at ``out``.

    Files pair by scene name: the stem without a tag such as ``_rgb``, ``_depth``, ``_mask``,
    ``_seg`` or a prefix ``rgb_``... (``0001_rgb.jpg`` + ``0001_depth.png`` -> ``0001``). RGB
    PNG/JPEG files are copied unchanged (other formats re-encoded as PNG); depth is read with
    :func:`reflectdepth.io.read_depth` (``depth_scale``: a 16-bit PNG holds ``units *
    depth_scale``), multiplied by ``depth_unit`` to metres (e.g. 0.001 for millimetres) and
    written as 16-bit PNG metres·256; masks are written as 0/255 PNG (water = nonzero in the
    source). Every file is written atomically. A scene missing its depth or mask raises
    :class:`UserError` (``require_all=True``) or is left out with a warning.

    Returns the converted scene names (sorted).
    """
    out = Path(out)
    images = _by_key(Path(rgb_dir), io.IMAGE_SUFFIXES)
    depths = _by_key(None if depth_dir is None else Path(depth_dir), io.DEPTH_SUFFIXES)
    masks = _by_key(None if mask_dir is None else Path(mask_dir), io.MASK_SUFFIXES)
    if not images:
        raise UserError(f"{rgb_dir}: no images")
    names = []
    for key in images:
        missing = [
            kind
            for kind, files, folder in (("depth", depths, depth_dir), ("mask", masks, mask_dir))
            if folder is not None and key not in files
        ]
        if missing and require_all:
            raise UserError(f"{images[key]}: no {' or '.join(missing)} file for scene '{key}'")
        if missing:
            log.warning("leaving out %s: no %s file", images[key], " or ".join(missing))
            continue
        names.append(key)
    for sub in ("rgb", "depth", "mask"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    iterator = names
    if progress:
        from tqdm import tqdm

        iterator = tqdm(names, desc="convert", unit="scene")
    for key in iterator:
        src = images[key]
        if src.suffix.lower() in (".png", ".jpg", ".jpeg"):
            with io.atomic_path(out / "rgb" / f"{key}{src.suffix.lower()}") as tmp:
                shutil.copyfile(src, tmp)
        else:
            io.write_image_png(out / "rgb" / f"{key}.png", io.read_image(src))
        if key in depths:
            depth = io.read_depth(depths[key], png_scale=depth_scale) * np.float32(depth_unit)
            io.write_depth_png16(out / "depth" / f"{key}.png", depth)
        if key in masks:
            io.write_mask_png(out / "mask" / f"{key}.png", io.read_mask(masks[key]))
    return sorted(names)
