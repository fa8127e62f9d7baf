"""The photos of an adaptation run: discovery, intrinsics, and what each photo teaches.

``reflectdepth adapt PHOTOS`` takes a plain folder of photos (jpg/png...) or a dataset in our
layout (only ``rgb/`` and the ``K`` of ``cameras.json`` are read; depth, masks and planes are
never opened). ``K`` per photo: ``cameras.json`` when it names the photo, else ``--intrinsics``
/ ``--fov`` / EXIF / the default, as ``predict`` resolves it
(:func:`reflectdepth.intrinsics.resolve_intrinsics`).

:func:`prepare_photos` runs the initial model once over every photo and keeps, at the network
size ``(W, H)``:

* ``image``  uint8 ``(N, 3, H, W)`` and ``K`` float32 ``(N, 3, 3)`` (rescaled with the image);
* ``mask``   uint8 ``(N, 1, H, W)`` the water, from the model's own segmentation;
* ``prior``  float32 ``(N, 1, H, W)`` the initial depth network's depth (camera heights),
  corrected towards the stereo depth where it matched (``fuse="stereo"``,
  :func:`~reflectdepth.mirror_stereo.stereo_correction`): the prior whose shape adaptation
  keeps;
* ``stereo`` float32 ``(N, 1, H, W)`` the reflection's stereo depth of the dry pixels
  (:mod:`reflectdepth.mirror_stereo`, at the photo's resolution through the photo's
  reflection plane, at unit distance: camera heights; 0 = no trusted match). Photos whose
  reflection gives no plane (fewer than 4 agreeing SIFT matches) get no stereo depth: a
  wrong plane gives confidently wrong matches;
* ``normal`` float32 ``(N, 3)`` the plane normal used;

and per photo (``info``) the slope of the stereo depth against the network's in log depth
(:func:`reflectdepth.depth_range.stereo_log_slope`, on the photo's matched dry pixels
before the correction; ``None`` without enough of them): what the folder's depth range is
measured from.

Photos that cannot teach anything are skipped with their reason (unreadable, smaller than
the network, no water found); nothing else is lost.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth import geometry, io
from reflectdepth.errors import UserError
from reflectdepth.intrinsics import IntrinsicsSpec, resolve_intrinsics
from reflectdepth.outputs import find_images
from reflectdepth.predictor import Predictor

#: Photos whose predicted water covers less than this fraction show no usable reflection.
MIN_WATER_FRACTION = 0.01

TENSOR_KEYS = ("image", "K", "mask", "prior", "stereo", "normal")


@dataclasses.dataclass
class Photo:
    """One photo to adapt on: its file and ``K`` (3×3, pixels, at the file's resolution)."""

    path: Path
    K: np.ndarray | None  # None: resolved when the photo is read (EXIF needs the file)
    k_source: str


@dataclasses.dataclass
class PreparedPhotos:
    """The cached teaching signals of the usable photos (module docstring for the keys).

    Attributes:
        tensors: name → tensor, first dimension = photo.
        names: the photos' file names, in tensor order.
        skipped: ``(file name, reason)`` of each photo left out.
        info: per used photo ``{"plane_source", "stereo_coverage", "stereo_slope",
            "stereo_slope_pixels", "k_source"}``.
    """

    tensors: dict[str, torch.Tensor]
    names: list[str]
    skipped: list[tuple[str, str]]
    info: list[dict[str, Any]]

    def __len__(self) -> int:
        return len(self.names)

    def save(self, path: Path) -> None:
        """Write to ``path`` (``.safetensors``) + ``path.json``, atomically."""
        from safetensors.torch import save_file

        path = Path(path)
        with io.atomic_path(path) as tmp:
            save_file({k: v.contiguous() for k, v in self.tensors.items()}, str(tmp))
        meta = {"names": self.names, "skipped": self.skipped, "info": self.info}
        io.write_json(path.with_suffix(".json"), meta)

    def with_prior_slope(self, slope: float | Sequence[float]) -> PreparedPhotos:
        """A copy whose ``prior`` has its log depth scaled by ``slope`` (one for all, or one
        per photo) about each photo's median over its dry pixels
        (:func:`reflectdepth.depth_range.with_log_slope`); the same object where every
        slope is 1."""
        from reflectdepth.depth_range import with_log_slope

        slopes = [float(slope)] * len(self) if np.isscalar(slope) else [float(b) for b in slope]
        if len(slopes) != len(self):
            raise ValueError(f"{len(slopes)} slopes for {len(self)} photos")
        if all(b == 1.0 for b in slopes) or len(self) == 0:
            return self
        prior = self.tensors["prior"].numpy()
        dry = self.tensors["mask"].numpy() == 0
        rows = zip(prior, dry, slopes, strict=True)
        scaled = np.stack([with_log_slope(p, b, where=m) for p, m, b in rows])
        tensors = {**self.tensors, "prior": torch.from_numpy(scaled)}
        return PreparedPhotos(tensors, self.names, self.skipped, self.info)

    def with_prior_bound(self, min_cells: int = 20) -> PreparedPhotos:
        """A copy whose ``prior`` keeps each dry cell below the horizon no farther than the
        water plane (:func:`reflectdepth.shoreline.plane_bound` at network size, the photo's
        ``normal`` at unit distance), the prior first levelled to the photo's stereo depth
        (the median ratio over its matched dry cells) and the bound taken back to the
        prior's own level; only photos whose plane is the reflection's with ``min_cells``
        matched cells."""
        from reflectdepth.shoreline import plane_bound

        prior = self.tensors["prior"].numpy().copy()
        stereo, masks, Ks, normals = (
            self.tensors[k].numpy() for k in ("stereo", "mask", "K", "normal")
        )
        for i, meta in enumerate(self.info):
            water = masks[i, 0] > 0
            matched = (stereo[i, 0] > 0) & ~water & (prior[i, 0] > 0)
            if meta.get("plane_source") != "reflection" or matched.sum() < min_cells:
                continue
            level = float(np.median(stereo[i, 0][matched] / prior[i, 0][matched]))
            bounded, _ = plane_bound(prior[i, 0] * level, water, Ks[i], normals[i], 1.0)
            prior[i, 0] = bounded / level
        tensors = {**self.tensors, "prior": torch.from_numpy(prior)}
        return PreparedPhotos(tensors, self.names, self.skipped, self.info)

    def with_shoreline(self, planes: Sequence[str] = ("reflection",)) -> PreparedPhotos:
        """A copy whose ``stereo`` targets also hold the plane's depth at each photo's
        waterline where they have no match (:func:`reflectdepth.shoreline.shoreline_depth`
        at network size, through the photo's ``normal`` at unit distance: camera heights),
        for the photos whose ``plane_source`` is one of ``planes``."""
        from reflectdepth.shoreline import shoreline_depth, with_shoreline

        stereo = self.tensors["stereo"].numpy().copy()
        masks, Ks, normals = (self.tensors[k].numpy() for k in ("mask", "K", "normal"))
        for i, meta in enumerate(self.info):
            if meta.get("plane_source") in planes:
                shore = shoreline_depth(masks[i, 0] > 0, Ks[i], normals[i], 1.0)
                stereo[i, 0] = with_shoreline(stereo[i, 0], shore)
        tensors = {**self.tensors, "stereo": torch.from_numpy(stereo)}
        return PreparedPhotos(tensors, self.names, self.skipped, self.info)

    @classmethod
    def load(cls, path: Path) -> PreparedPhotos:
        from safetensors.torch import load_file

        path = Path(path)
        meta = io.read_json(path.with_suffix(".json"))
        skipped = [(str(a), str(b)) for a, b in meta["skipped"]]
        return cls(load_file(str(path)), list(meta["names"]), skipped, list(meta["info"]))


def find_photos(root: str | Path) -> list[Photo]:
    """The photos of ``root`` (module docstring), with the ``K`` of ``cameras.json`` where it
    names them (the others' ``K`` is resolved when :func:`prepare_photos` reads them).
    Raises :class:`UserError` for a missing or empty folder."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root}: photo folder not found")
    folder = root / "rgb" if (root / "rgb").is_dir() else root
    files = find_images([folder])
    cameras: dict[str, Any] = {}
    if folder != root and (root / "cameras.json").is_file():
        cameras = io.read_json(root / "cameras.json") or {}
    photos = []
    for f in files:
        entry = cameras.get(f.stem)
        if isinstance(entry, dict) and entry.get("K") is not None:
            K = np.asarray(entry["K"], np.float64)
            photos.append(Photo(f, K, "cameras.json"))
        else:
            photos.append(Photo(f, None, ""))
    return photos


def _resize(array: np.ndarray, size: tuple[int, int], interp: int) -> np.ndarray:
    return cv2.resize(array, size, interpolation=interp)


def _image_to_network(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (3, h, w) at ``size`` (W, H), resized as the Predictor
    resizes its input (bilinear, antialiased)."""
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
    x = F.interpolate(x, size=size[::-1], mode="bilinear", align_corners=False, antialias=True)
    return (x[0].clamp(0.0, 1.0) * 255.0).round().to(torch.uint8).numpy()


def stereo_to_network(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Stereo depth (H, W), 0 = none, down to ``size`` (W, H): the geometric mean of each
    cell's matched pixels, 0 where under half of the cell matched (a lone match is not
    trusted)."""
    h, w = depth.shape
    net_w, net_h = size
    if (w, h) == (net_w, net_h):
        return depth
    valid = (depth > 0).astype(np.float32)
    frac = _resize(valid, size, cv2.INTER_AREA)
    log_d = np.where(depth > 0, np.log(np.maximum(depth, 1e-6)), 0.0).astype(np.float32)
    mean_log = _resize(log_d, size, cv2.INTER_AREA) / np.maximum(frac, 1e-6)
    return np.where(frac >= 0.5, np.exp(mean_log), 0.0).astype(np.float32)


def prepare_photos(
    photos: Sequence[Photo],
    predictor: Predictor,
    network_size: tuple[int, int],
    *,
    fov: float | None = None,
    intrinsics: IntrinsicsSpec | None = None,
    stereo: bool = True,
    stereo_options: dict[str, Any] | None = None,
    min_water_fraction: float = MIN_WATER_FRACTION,
    progress: bool = False,
    on_skip: Callable[[str, str], None] | None = None,
) -> PreparedPhotos:
    """Run ``predictor`` (plane from the reflection, no stereo fusion: this corrects the
    prior itself, with the stereo depth it keeps) over ``photos``; module docstring."""
    from reflectdepth.depth_range import stereo_log_slope
    from reflectdepth.mirror_stereo import mirror_stereo_depth, stereo_correction

    if predictor.fuse != "none":
        raise ValueError("prepare_photos fuses the prior itself: pass a predictor with fuse='none'")
    net_w, net_h = network_size
    rows: dict[str, list[np.ndarray]] = {k: [] for k in TENSOR_KEYS}
    names: list[str] = []
    skipped: list[tuple[str, str]] = []
    info: list[dict[str, Any]] = []
    iterator: Any = photos
    if progress:
        from tqdm import tqdm

        iterator = tqdm(photos, desc="prepare", unit="photo")
    for photo in iterator:
        reason = None
        try:
            image = io.read_image(photo.path)
        except UserError as exc:
            reason = f"unreadable: {exc}"
        if reason is None:
            height, width = image.shape[:2]
            if width < net_w or height < net_h:
                reason = f"smaller ({width}x{height}) than the network ({net_w}x{net_h})"
        if reason is None:
            K, k_source = photo.K, photo.k_source
            if K is None:
                K, k_source = resolve_intrinsics(photo.path, width, height, fov, intrinsics)
            pred = predictor.predict(image, K=K)
            if pred.mask.mean() < min_water_fraction:
                reason = f"no water found (under {min_water_fraction:.0%} of the photo)"
        if reason is not None:
            skipped.append((photo.path.name, reason))
            if on_skip is not None:
                on_skip(photo.path.name, reason)
            continue
        size = (net_w, net_h)
        mask_n = _resize(pred.mask.astype(np.uint8), size, cv2.INTER_NEAREST)
        stereo_n = np.zeros((net_h, net_w), np.float32)
        coverage, slope, slope_pixels = 0.0, None, 0
        prior = pred.network_depth / max(pred.scale, 1e-12)  # model units (camera heights)
        if stereo and pred.plane_source == "reflection":
            found = mirror_stereo_depth(image, pred.mask, K, pred.normal, **(stereo_options or {}))
            stereo_n = stereo_to_network(found.depth, size) * (mask_n == 0)
            coverage = found.coverage
            slope, slope_pixels = stereo_log_slope(prior, found.depth, ~pred.mask)
            distance = pred.distance / max(pred.scale, 1e-12)  # the plane in model units
            prior = stereo_correction(prior, found.depth * distance)
        K_t = torch.as_tensor(np.asarray(K, np.float64))[None]
        K_n = geometry.scale_intrinsics(K_t, net_w / width, net_h / height)[0].numpy()
        rows["image"].append(_image_to_network(image, size))
        rows["K"].append(K_n.astype(np.float32))
        rows["mask"].append(mask_n[None])
        rows["prior"].append(_resize(prior.astype(np.float32), size, cv2.INTER_AREA)[None])
        rows["stereo"].append(stereo_n[None])
        rows["normal"].append(np.asarray(pred.normal, np.float32))
        names.append(photo.path.name)
        info.append(
            {
                "plane_source": pred.plane_source,
                "stereo_coverage": coverage,
                "stereo_slope": slope,
                "stereo_slope_pixels": slope_pixels,
                "k_source": k_source,
            }
        )
    tensors = {k: torch.from_numpy(np.stack(v)) if v else torch.zeros(0) for k, v in rows.items()}
    return PreparedPhotos(tensors, names, skipped, info)
