"""File input/output: images, depth maps, masks, JSON and checkpoints, written atomically.

Readers return NumPy arrays in the project's conventions and raise :class:`UserError` naming
the file for anything unusable (missing, corrupt, wrong kind):

- :func:`read_image` -> ``uint8`` ``(H, W, 3)`` RGB in display orientation (EXIF applied);
- :func:`read_depth` -> ``float32`` ``(H, W)`` z-depth in metres, ``0`` = invalid;
- :func:`read_mask` -> ``bool`` ``(H, W)``, ``True`` = water.

Every writer goes through :func:`atomic_path`: the file is written under a temporary name in
the target folder and moved into place with :func:`os.replace`, so a reader never sees a
half-written file and a failed write leaves nothing behind (atomic against crashes of the
process; no ``fsync``, so not against power loss).

Depth formats: 16-bit PNG holding ``metres * png_scale`` (KITTI convention, scale 256), ``.npy``
(float), and OpenEXR (:mod:`reflectdepth.exr`, imported only when an EXR file is met).

Checkpoints (:func:`save_weights`, :func:`load_weights`) live in :mod:`reflectdepth.checkpoints`
and :func:`write_depth_exr` in :mod:`reflectdepth.exr`; all three stay reachable here
(e.g. ``io.load_weights``), imported on first use.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import struct
import uuid
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageOps

from reflectdepth.errors import UserError

PathLike = str | os.PathLike

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_SUFFIXES = (".npy", ".exr", ".png")
MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".npy", ".jpg", ".jpeg")

_DEPTH_FORMATS = "use a 16-bit .png, .npy or .exr"
_DECODE_ERRORS = (OSError, ValueError, SyntaxError, EOFError, struct.error, zlib.error)


# --------------------------------------------------------------------------------------------
# helpers


def _existing_file(path: PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        if path.exists():
            raise UserError(f"{path}: not a file")
        raise UserError(f"{path}: file not found")
    return path


def _reason(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def _open_pil(path: Path, what: str) -> Image.Image:
    """Open and fully decode ``path`` with Pillow, in display orientation (EXIF applied)."""
    try:
        with Image.open(path) as im:
            im.load()
            return ImageOps.exif_transpose(im)
    except Image.DecompressionBombError as exc:
        raise UserError(f"cannot read {what}: {path} (image too large: {_reason(exc)})") from None
    except _DECODE_ERRORS as exc:
        raise UserError(f"cannot read {what}: {path} ({_reason(exc)})") from None


def _u16_to_u8(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values.astype(np.float64) / 257.0), 0, 255).astype(np.uint8)


def _float_to_u8(values: np.ndarray) -> np.ndarray:
    values = np.nan_to_num(values.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(np.rint(values * 255.0), 0, 255).astype(np.uint8)


def image_size(path: PathLike, what: str = "image") -> tuple[int, int]:
    """``(width, height)`` of an image file in display orientation, from its header only.

    Cheap (no pixel decoding); used to validate a dataset before training. Raises
    :class:`UserError` naming the file when it is missing or not an image.
    """
    return _header(_existing_file(path), what)[1]


def image_exif(im: Image.Image) -> Image.Exif:
    """The EXIF of an open image, without decoding a PNG's pixels (its ``getexif()`` reads
    past IDAT to find a trailing eXIf chunk)."""
    if im.format != "PNG":
        return im.getexif()
    exif = Image.Exif()
    if "exif" in im.info:
        exif.load(im.info["exif"])
    return exif


def _header(path: Path, what: str) -> tuple[str, tuple[int, int]]:
    """Pillow mode and display-orientation ``(width, height)`` from the header only."""
    try:
        with Image.open(path) as im:
            mode, (width, height) = im.mode, im.size
            orientation = image_exif(im).get(0x0112, 1)
    except _DECODE_ERRORS as exc:
        raise UserError(f"cannot read {what}: {path} ({_reason(exc)})") from None
    if orientation in (5, 6, 7, 8):  # EXIF rotations by 90 degrees swap the axes
        width, height = height, width
    return mode, (int(width), int(height))


# --------------------------------------------------------------------------------------------
# images and masks


def read_image(path: PathLike) -> np.ndarray:
    """Read an image file as ``uint8`` RGB ``(H, W, 3)`` in display orientation.

    PNG, JPEG and whatever else Pillow opens. EXIF orientation is applied. Grayscale is
    replicated to three channels; palette images are expanded; an alpha channel is dropped
    (not composited: rendered images often carry an alpha that is zero on the sky); 16-bit
    images are scaled to 8 bits (``round(v / 257)``; Pillow itself keeps the high byte of
    16-bit RGB PNGs); float images are taken as ``[0, 1]``.
    """
    path = _existing_file(path)
    im = _open_pil(path, "image")
    mode = im.mode
    if mode in ("RGB", "L"):
        arr = np.asarray(im)
    elif mode.startswith("I;16") or mode == "I":
        arr = _u16_to_u8(np.asarray(im))
    elif mode == "F":
        arr = _float_to_u8(np.asarray(im))
    elif mode in ("RGBA", "RGBX", "RGBa"):
        arr = np.asarray(im)[..., :3]
    elif mode in ("LA", "La"):
        arr = np.asarray(im)[..., 0]
    else:  # 1, P, PA, CMYK, YCbCr, LAB, HSV, ...
        try:
            arr = np.asarray(im.convert("RGB"))
        except _DECODE_ERRORS as exc:
            raise UserError(f"cannot read image: {path} ({_reason(exc)})") from None
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    return np.array(arr, dtype=np.uint8, order="C")  # a writable copy


def read_mask(path: PathLike) -> np.ndarray:
    """Read a water mask as ``bool`` ``(H, W)``: ``True`` (water) where the file is nonzero.

    Colour masks: water where any colour channel is nonzero (an alpha channel is ignored).
    JPEG masks are lossy, so there water is ``value >= 128`` instead. ``.npy`` masks: any
    2-D array (or ``1×H×W`` / ``H×W×1``), water where nonzero.
    """
    path = _existing_file(path)
    if path.suffix.lower() == ".npy":
        arr = _squeeze_2d(_load_npy(path, "mask"), path, "mask")
        return np.ascontiguousarray(np.nan_to_num(arr) != 0)
    im = _open_pil(path, "mask")
    if im.mode == "P":
        im = im.convert("RGB")
    arr = np.asarray(im)
    if arr.ndim == 3:
        arr = arr[..., :3] if arr.shape[2] >= 3 else arr[..., :1]
    if path.suffix.lower() in (".jpg", ".jpeg"):
        water = arr >= 128
    else:
        water = np.nan_to_num(arr) != 0
    if water.ndim == 3:
        water = water.any(axis=2)
    return np.ascontiguousarray(water)


def mask_size(path: PathLike) -> tuple[int, int]:
    """``(width, height)`` of a mask file (image or ``.npy``) from its header only."""
    path = _existing_file(path)
    if path.suffix.lower() == ".npy":
        return _npy_size(path, "mask")
    return _header(path, "mask")[1]


def _npy_size(path: Path, what: str) -> tuple[int, int]:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except _DECODE_ERRORS as exc:
        raise UserError(f"cannot read {what}: {path} ({_reason(exc)})") from None
    arr = _squeeze_2d(arr, path, what)
    return int(arr.shape[1]), int(arr.shape[0])


# --------------------------------------------------------------------------------------------
# depth


def _load_npy(path: Path, what: str) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except _DECODE_ERRORS as exc:
        raise UserError(f"cannot read {what}: {path} ({_reason(exc)})") from None
    if not isinstance(arr, np.ndarray):
        raise UserError(
            f"cannot read {what}: {path} (expected one array, got {type(arr).__name__})"
        )
    return arr


def _squeeze_2d(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise UserError(
            f"cannot read {what}: {path} (expected a 2-D array H×W, 1×H×W or H×W×1, "
            f"got shape {tuple(arr.shape)})"
        )
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise UserError(f"cannot read {what}: {path} (array of dtype {arr.dtype} is not numeric)")
    return arr


def clean_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """``float32`` copy of ``depth`` with invalid values (NaN, inf, ``<= 0``) set to 0.

    With ``max_depth``, depth beyond it is invalid too.
    """
    depth = np.asarray(depth, dtype=np.float32)
    bad = ~np.isfinite(depth) | (depth <= 0)
    if max_depth is not None:
        bad |= depth > max_depth
    return np.where(bad, np.float32(0.0), depth).astype(np.float32)


def read_depth(path: PathLike, png_scale: float = 256.0) -> np.ndarray:
    """Read a z-depth map as ``float32`` ``(H, W)`` metres; invalid (0, NaN, inf, < 0) -> 0.

    Formats by suffix: ``.png`` 16-bit single channel holding ``metres * png_scale`` (an 8-bit
    or colour PNG is rejected: it cannot hold metric depth); ``.npy`` a 2-D array (or
    ``1×H×W`` / ``H×W×1``); ``.exr`` channel ``Z`` (else ``Y``, ``R``, ``depth``, or the only
    channel). ``png_scale`` only applies to PNG.
    """
    path = _existing_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        arr = _squeeze_2d(_load_npy(path, "depth"), path, "depth")
        return clean_depth(arr.astype(np.float32))
    if suffix == ".exr":
        from reflectdepth.exr import read_exr

        return clean_depth(read_exr(path))
    if suffix == ".png":
        if not (png_scale > 0 and math.isfinite(png_scale)):
            raise UserError(f"png_scale must be a positive number, got {png_scale}")
        im = _open_pil(path, "depth")
        if not (im.mode.startswith("I;16") or im.mode == "I"):
            raise UserError(
                f"cannot read depth: {path} ({im.mode} PNG; depth PNGs must be 16-bit "
                f"single-channel holding metres*{png_scale:g}, or use .npy/.exr)"
            )
        arr = np.asarray(im).astype(np.float32)
        return clean_depth(arr / np.float32(png_scale))
    raise UserError(f"cannot read depth: {path} (unknown format '{path.suffix}'; {_DEPTH_FORMATS})")


def depth_size(path: PathLike, png_scale: float = 256.0) -> tuple[int, int]:
    """``(width, height)`` of a depth file from its header only; validates the format cheaply.

    Raises :class:`UserError` naming the file for what :func:`read_depth` would reject on sight
    (missing file, unknown suffix, 8-bit PNG, bad ``.npy`` shape, unreadable EXR header or
    no depth channel in it).
    """
    path = _existing_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _npy_size(path, "depth")
    if suffix == ".exr":
        from reflectdepth.exr import exr_size

        return exr_size(path)
    if suffix == ".png":
        mode, size = _header(path, "depth")
        if not (mode.startswith("I;16") or mode == "I"):
            raise UserError(
                f"cannot read depth: {path} ({mode} PNG; depth PNGs must be 16-bit "
                f"single-channel holding metres*{png_scale:g}, or use .npy/.exr)"
            )
        return size
    raise UserError(f"cannot read depth: {path} (unknown format '{path.suffix}'; {_DEPTH_FORMATS})")


# --------------------------------------------------------------------------------------------
# atomic writers


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it onto ``path`` atomically.

    The temporary name keeps the suffix (writers that pick a format from it work) and starts
    with a dot. If the block raises, the temporary file is removed and ``path`` is untouched.
    The target folder must exist (:class:`UserError` otherwise)::

        with atomic_path("scene.ply") as tmp:
            plydata.write(str(tmp))
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise UserError(f"{path}: output folder {path.parent} does not exist")
    if path.is_dir():
        raise UserError(f"{path}: is a folder, cannot write a file there")
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    try:
        yield tmp
        if not tmp.is_file():
            raise OSError(f"writer produced no file for {path}")
        # Some writers create private (0600) files; give outputs the user's usual mode.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _check_2d(arr: Any, what: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[2]):
        arr = arr[0] if arr.shape[0] == 1 else arr[:, :, 0]
    if arr.ndim != 2:
        raise ValueError(f"{what} must be 2-D (H, W), got shape {tuple(arr.shape)}")
    return arr


DEFAULT_PNG_COMPRESS_LEVEL = 6
"""zlib level of the PNG writers (Pillow's default). The pixels are lossless at every level;
lower levels write faster and larger files (``reflectdepth synth`` uses 1: a 512x256 scene's
three PNGs in ~15 instead of ~60 ms, ~10 % more bytes)."""


def write_image_png(
    path: PathLike, image: np.ndarray, compress_level: int | None = DEFAULT_PNG_COMPRESS_LEVEL
) -> Path:
    """Write an RGB ``(H, W, 3)`` or gray ``(H, W)`` image as 8-bit PNG, atomically.

    ``uint8`` is written as is; float images are taken as ``[0, 1]`` (clipped, rounded).
    ``compress_level`` 0..9 trades speed for size (``None`` = ``DEFAULT_PNG_COMPRESS_LEVEL``).
    """
    if compress_level is None:
        compress_level = DEFAULT_PNG_COMPRESS_LEVEL
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = _float_to_u8(image)
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise ValueError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image)).save(
            tmp, format="PNG", compress_level=compress_level
        )
    return Path(path)


def write_depth_png16(
    path: PathLike,
    depth: np.ndarray,
    scale: float = 256.0,
    compress_level: int = DEFAULT_PNG_COMPRESS_LEVEL,
) -> Path:
    """Write ``depth`` ``(H, W)`` metres as a 16-bit PNG holding ``round(metres * scale)``.

    Invalid depth (NaN, inf, ``<= 0``) is written as 0; valid depth is clipped to
    ``[1, 65535]`` so it stays valid (range ``1/scale`` .. ``65535/scale`` m, 256 m at the
    default scale). Atomic. ``compress_level`` as in :func:`write_image_png`.
    """
    depth = clean_depth(_check_2d(depth, "depth"))
    values = np.clip(np.rint(depth.astype(np.float64) * scale), 1, 65535).astype(np.uint16)
    values[depth <= 0] = 0
    with atomic_path(path) as tmp:
        Image.fromarray(values).save(tmp, format="PNG", compress_level=compress_level)
    return Path(path)


def write_mask_png(
    path: PathLike, mask: np.ndarray, compress_level: int = DEFAULT_PNG_COMPRESS_LEVEL
) -> Path:
    """Write a mask ``(H, W)`` (nonzero/True = water) as an 8-bit PNG with values 0/255
    (``compress_level`` as in :func:`write_image_png`)."""
    mask = _check_2d(mask, "mask")
    values = np.where(mask != 0, np.uint8(255), np.uint8(0)).astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(values).save(tmp, format="PNG", compress_level=compress_level)
    return Path(path)


def write_npy(path: PathLike, array: np.ndarray) -> Path:
    """Write ``array`` as ``.npy`` atomically (no pickled objects)."""
    array = np.asarray(array)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, array, allow_pickle=False)
    return Path(path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "detach") and hasattr(obj, "tolist"):  # torch.Tensor without importing torch
        return obj.detach().cpu().tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def json_text(obj: Any, indent: int | None = None) -> str:
    """``obj`` as strict JSON text (:func:`write_json`'s conversions; ``indent=None``: one
    compact line, as in a JSON Lines file)."""
    separators = (",", ":") if indent is None else None
    return json.dumps(
        _nan_to_none(obj), indent=indent, default=_json_default, allow_nan=False,
        separators=separators,
    )  # fmt: skip


def write_json(path: PathLike, obj: Any, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically; NumPy arrays/scalars, tensors and paths are converted.

    NaN/inf are written as ``null`` (strict JSON).
    """
    text = json_text(obj, indent)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    return Path(path)


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, np.ndarray | np.generic) or hasattr(obj, "detach"):
        return _nan_to_none(_json_default(obj))
    return obj


def read_json(path: PathLike) -> Any:
    """Read a JSON file; :class:`UserError` naming it when missing or malformed."""
    path = _existing_file(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read JSON: {path} ({_reason(exc)})") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"cannot read JSON: {path} (line {exc.lineno}: {exc.msg})") from None


# aliases used in DESIGN's API list
write_png = write_image_png
write_depth_png = write_depth_png16


_ELSEWHERE = {
    "write_depth_exr": "reflectdepth.exr",
    "save_weights": "reflectdepth.checkpoints",
    "load_weights": "reflectdepth.checkpoints",
}


def __getattr__(name: str) -> Any:
    """``io.write_depth_exr``, ``io.save_weights``, ``io.load_weights``: from their modules,
    imported on first use (PEP 562), so that reading a photo imports neither OpenEXR nor
    the checkpoint code."""
    if name in _ELSEWHERE:
        import importlib

        return getattr(importlib.import_module(_ELSEWHERE[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
