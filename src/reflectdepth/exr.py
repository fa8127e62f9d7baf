"""OpenEXR depth maps, read and written through the ``OpenEXR`` package (the reference
implementation: every compression, scanline and tiled files, HALF/FLOAT/UINT channels).

:func:`reflectdepth.io.read_depth` and :func:`~reflectdepth.io.depth_size` come here for an
``.exr`` file, and import it then only: the package's import took 22–34 ms of a
command's start-up (``python -X importtime -c "import reflectdepth.io"`` before the split).
Depth is ``float32`` ``(H, W)`` z-depth in metres; errors are :class:`UserError` naming the
file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from reflectdepth.errors import UserError
from reflectdepth.io import PathLike, _check_2d, _reason, _squeeze_2d, atomic_path, clean_depth

__all__ = ["exr_size", "read_exr", "write_depth_exr"]

_EXR_DEPTH_CHANNELS = ("Z", "Y", "R", "depth", "Depth", "depth.Z", "Depth.Z", "depth.V")


def _open_exr(path: Path, header_only: bool = False) -> tuple[list[str], tuple[int, int], dict]:
    """``(channel names, (width, height), {name: pixels})`` of the first part of an EXR file.

    With ``header_only`` the pixels are not decoded and the pixel dict is empty. Everything is
    taken out inside the ``with``: closing the file empties the header dict it handed out.
    """
    try:
        with OpenEXR.File(str(path), separate_channels=True, header_only=header_only) as exr:
            header = exr.header()
            names = [channel.name for channel in header.get("channels", [])]
            (x0, y0), (x1, y1) = header["dataWindow"]
            size = (int(x1) - int(x0) + 1, int(y1) - int(y0) + 1)
            planes = {} if header_only else {n: c.pixels for n, c in exr.channels().items()}
    except Exception as exc:  # the bindings raise plain Exception/RuntimeError/ValueError
        raise UserError(
            f"cannot read depth: {path} (not a readable OpenEXR file: {_reason(exc)})"
        ) from None
    if not names:
        raise UserError(f"cannot read depth: {path} (OpenEXR file has no channels)")
    return names, size, planes


def _pick_exr_channel(names: list[str], path: Path) -> str:
    if len(names) == 1:
        return names[0]
    for name in _EXR_DEPTH_CHANNELS:
        if name in names:
            return name
    for name in names:
        if name.endswith((".Z", ".Depth", ".depth")):
            return name
    raise UserError(
        f"cannot read depth: {path} (no depth channel among {sorted(names)}; "
        f"expected one of {', '.join(_EXR_DEPTH_CHANNELS[:4])})"
    )


def read_exr(path: Path) -> np.ndarray:
    """EXR depth as float32 ``(H, W)`` (not yet cleaned)."""
    names, _, planes = _open_exr(path)
    pixels = planes.get(_pick_exr_channel(names, path))
    if pixels is None:
        raise UserError(f"cannot read depth: {path} (OpenEXR depth channel has no pixel data)")
    return _squeeze_2d(np.asarray(pixels), path, "depth").astype(np.float32)


def exr_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an EXR file's data window, from its header only."""
    names, size, _ = _open_exr(path, header_only=True)
    _pick_exr_channel(names, path)  # a file read_depth would refuse fails here already
    return size


def write_depth_exr(path: PathLike, depth: np.ndarray, channel: str = "Z") -> Path:
    """Write ``depth`` ``(H, W)`` metres as a single-channel float32 OpenEXR file, atomically.

    Invalid values (NaN, inf, ``<= 0``) are written as 0. ZIP-compressed scanlines, written by
    the OpenEXR package; ``channel`` names the channel (``Z`` by default).
    """
    if not isinstance(channel, str) or not channel:
        raise ValueError(f"channel must be a non-empty string, got {channel!r}")
    depth = np.ascontiguousarray(clean_depth(_check_2d(depth, "depth")), dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:  # the temporary name keeps the .exr suffix
        OpenEXR.File(header, {channel: depth}).write(str(tmp))
    return Path(path)
