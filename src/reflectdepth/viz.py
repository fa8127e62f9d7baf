"""Visualisation: colourised depth maps, side-by-side figures, colour bars.

Raw outputs (``.npy`` depth, masks) are written elsewhere; this module only turns arrays
into pictures. What ``predict`` writes for every photo (the colourised depth with its colour
bar, the image | mask | depth figure) is composed with NumPy and Pillow from the colour
tables of :mod:`reflectdepth.colormap`: no Matplotlib figure per photo. Only
:func:`save_depth_figure` (a titled one-off figure) uses Matplotlib, imported when called,
on its non-interactive Agg backend.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from reflectdepth import colormap

if TYPE_CHECKING:
    from PIL import ImageFont


def depth_range(depth: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
    """Robust display range (percentiles) of the valid (> 0, finite) depths of ``depth``."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return 0.0, 1.0
    vmin, vmax = np.percentile(valid, [lo, hi])
    if vmax <= vmin:
        vmax = vmin + 1e-6
    return float(vmin), float(vmax)


def colorize_depth(
    depth: np.ndarray,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "magma_r",
    invalid_color: Sequence[int] = (0, 0, 0),
) -> np.ndarray:
    """Colour-map a depth map ``H×W`` (metres or relative) to ``H×W×3`` uint8.

    Near is bright, far is dark (``magma_r``); invalid pixels (0, NaN, inf) get
    ``invalid_color``. The range defaults to the 2–98 % percentiles of the valid depths.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"colorize_depth expects an H×W array, got shape {depth.shape}")
    lo, hi = depth_range(depth)
    vmin = lo if vmin is None else vmin
    vmax = hi if vmax is None else vmax
    valid = np.isfinite(depth) & (depth > 0)
    norm = np.clip((np.where(valid, depth, vmin) - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    rgb = colormap.apply(norm, cmap)
    rgb[~valid] = np.asarray(invalid_color, dtype=np.uint8)
    return rgb


def save_depth_figure(
    path: str | Path,
    depth: np.ndarray,
    title: str | None = None,
    unit: str = "m",
    cmap: str = "magma_r",
) -> None:
    """Save a colourised depth map with a colour bar (labelled in ``unit``) as PNG
    (Matplotlib, for one-off figures)."""
    plt = _pyplot()
    vmin, vmax = depth_range(depth)
    h, w = depth.shape
    fig, ax = plt.subplots(figsize=(max(4.0, 6.0 * w / max(h, 1) * 0.5), 3.2), dpi=120)
    shown = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    im = ax.imshow(shown, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    bar.set_label(f"depth [{unit}]", fontsize=8)
    _save(fig, path)


def save_side_by_side(
    path: str | Path,
    image: np.ndarray,
    mask: np.ndarray,
    depth: np.ndarray,
    unit: str = "m",
    titles: Sequence[str] = ("image", "water mask", "depth"),
    gt_depth: np.ndarray | None = None,
    compress_level: int | None = None,
) -> None:
    """Save :func:`side_by_side` as a PNG, atomically (``compress_level``: zlib level,
    default :data:`reflectdepth.io.DEFAULT_PNG_COMPRESS_LEVEL`)."""
    from reflectdepth.io import write_image_png

    write_image_png(path, side_by_side(image, mask, depth, unit, titles, gt_depth), compress_level)


PANEL_WIDTH = 480
"""Largest width of one panel of :func:`side_by_side`, pixels (larger photos are shrunk)."""


def side_by_side(
    image: np.ndarray,
    mask: np.ndarray,
    depth: np.ndarray,
    unit: str = "m",
    titles: Sequence[str] = ("image", "water mask", "depth"),
    gt_depth: np.ndarray | None = None,
    value_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """``image | mask | depth`` (and ``| GT depth`` when given) with titles and a colour bar,
    ``uint8 (H', W', 3)`` on white.

    ``image`` is ``H×W×3`` uint8, ``mask`` ``H×W`` bool, depths ``H×W``; prediction and GT
    share one colour scale (``value_range`` = ``(vmin, vmax)`` when given, e.g. a video's
    steady range; else the GT's range when given, else the prediction's) so they can be
    compared by eye. Each panel is the photo's size, shrunk to at most :data:`PANEL_WIDTH`
    pixels wide.
    """
    import cv2

    h, w = depth.shape
    if value_range is not None:
        vmin, vmax = (float(v) for v in value_range)
    else:
        vmin, vmax = depth_range(gt_depth if gt_depth is not None else depth)
    water = np.where(np.asarray(mask, bool), np.uint8(255), np.uint8(0))
    panels = [np.asarray(image, np.uint8), np.repeat(water[..., None], 3, axis=2)]
    panels.append(colorize_depth(depth, vmin, vmax))
    names = list(titles)
    if gt_depth is not None:
        panels.append(colorize_depth(gt_depth, vmin, vmax))
        names.append("GT depth")
    if len(names) != len(panels):
        raise ValueError(f"{len(panels)} panels but {len(names)} titles")
    pw = min(w, PANEL_WIDTH)
    ph = max(1, round(h * pw / w))
    if (pw, ph) != (w, h):
        panels = [cv2.resize(p, (pw, ph), interpolation=cv2.INTER_AREA) for p in panels]
    font_px = int(np.clip(round(ph / 14), 9, 16))
    margin, title_h = 8, font_px + 6
    bar = colorbar_strip(ph, vmin, vmax, f"depth [{unit}]")
    width = margin + len(panels) * (pw + margin) + bar.shape[1] + margin
    height = margin + title_h + ph + margin
    canvas = np.full((height, width, 3), 255, np.uint8)
    top = margin + title_h
    for i, panel in enumerate(panels):
        x = margin + i * (pw + margin)
        canvas[top - 1 : top + ph + 1, x - 1 : x + pw + 1] = 160  # a grey frame
        canvas[top : top + ph, x : x + pw] = panel
        _draw_text(canvas, names[i], font_px, (x + pw / 2, margin + title_h / 2), anchor="mm")
    x_bar = margin + len(panels) * (pw + margin)
    canvas[top : top + ph, x_bar : x_bar + bar.shape[1]] = bar
    return canvas


def nice_ticks(vmin: float, vmax: float, max_ticks: int = 6) -> tuple[list[float], int]:
    """Round tick values within ``[vmin, vmax]`` (steps 1, 2, 2.5 or 5 × 10^k, at most
    ``max_ticks`` of them) and the number of decimals that labels them."""
    span = vmax - vmin
    if not (math.isfinite(span) and span > 0):
        return [float(vmin)], 2
    raw = span / max(1, max_ticks - 1)
    power = 10.0 ** math.floor(math.log10(raw))
    mult = next(m for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * power >= raw * (1 - 1e-9))
    step = mult * power
    first = math.ceil(vmin / step - 1e-9)
    ticks = [k * step for k in range(first, math.floor(vmax / step + 1e-9) + 1)]
    decimals = max(0, -math.floor(math.log10(step) + 1e-9) + (1 if mult == 2.5 else 0))
    return ticks or [float(vmin)], min(decimals, 6)


def colorbar_strip(
    height: int, vmin: float, vmax: float, unit: str = "m", cmap: str = "magma_r"
) -> np.ndarray:
    """A vertical colour bar with tick labels and ``unit``, ``uint8 (height, w, 3)`` on white.

    Exactly ``height`` pixels tall so it can be put beside a colourised map of that height
    (:func:`depth_with_colorbar`); ``vmax`` at the top, ``vmin`` at the bottom, in the
    colours of :func:`colorize_depth`. Drawn with NumPy and Pillow's built-in font.
    """
    font_px = int(np.clip(round(height / 22.0), 6, 12))
    font = _font(font_px)
    ticks, decimals = nice_ticks(vmin, vmax, int(np.clip(height // (3 * font_px), 2, 6)))
    labels = [f"{t:.{decimals}f}" for t in ticks]
    bar_x0, bar_w = 3, max(6, round(font_px * 1.3))
    y0 = font_px // 2 + 1
    y1 = max(y0 + 1, height - y0)
    label_w = max(math.ceil(font.getlength(t)) for t in labels)
    unit_ink = _text_mask(unit, font_px).T[::-1]  # rotated 90° anticlockwise
    width = bar_x0 + bar_w + 5 + label_w + 3 + unit_ink.shape[1] + 3
    strip = np.full((height, width, 3), 255, np.uint8)
    values = 1.0 - (np.arange(y1 - y0) + 0.5) / (y1 - y0)  # normalised, 1 at the top
    strip[y0:y1, bar_x0 : bar_x0 + bar_w] = colormap.apply(values, cmap)[:, None, :]
    span = vmax - vmin if vmax > vmin else 1.0
    x_tick = bar_x0 + bar_w
    for t, text in zip(ticks, labels, strict=True):
        y = y0 + (vmax - t) / span * (y1 - y0)
        strip[int(np.clip(round(y), y0, y1 - 1)), x_tick : x_tick + 3] = 0
        _draw_text(strip, text, font_px, (x_tick + 5, y), anchor="lm")
    _draw_ink(strip, unit_ink, width - 3 - unit_ink.shape[1], (height - unit_ink.shape[0]) // 2)
    return strip


@functools.lru_cache(maxsize=16)
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """Pillow's built-in font at ``size`` pixels (no font file needed)."""
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


@functools.lru_cache(maxsize=256)
def _text_mask(text: str, size: int) -> np.ndarray:
    """``uint8 (h, w)`` coverage of ``text`` at ``size`` pixels (255 = ink; cached)."""
    from PIL import Image, ImageDraw

    font = _font(size)
    left, top, right, bottom = font.getbbox(text)
    img = Image.new("L", (max(1, right - left), max(1, bottom - top)), 0)
    ImageDraw.Draw(img).text((-left, -top), text, fill=255, font=font)
    return np.asarray(img)


def _draw_text(
    canvas: np.ndarray, text: str, size: int, xy: tuple[float, float], anchor: str
) -> None:
    """Draw black ``text`` into the uint8 RGB ``canvas`` in place, its left edge
    (``anchor="lm"``) or its centre (``"mm"``) at ``xy`` (pixels), vertically centred."""
    ink = _text_mask(text, size)
    th, tw = ink.shape
    x = xy[0] - (tw / 2 if anchor == "mm" else 0)
    _draw_ink(canvas, ink, int(round(x)), int(round(xy[1] - th / 2)))


def _draw_ink(canvas: np.ndarray, ink: np.ndarray, x0: int, y0: int) -> None:
    """Blend black ``ink`` (uint8 coverage) into ``canvas`` at its top-left ``(x0, y0)``,
    clipped at the borders."""
    h, w = canvas.shape[:2]
    th, tw = ink.shape
    ys, xs = slice(max(0, y0), min(h, y0 + th)), slice(max(0, x0), min(w, x0 + tw))
    sub = ink[ys.start - y0 : ys.stop - y0, xs.start - x0 : xs.stop - x0]
    if sub.size:
        region = canvas[ys, xs]
        region[:] = (region * (1.0 - sub[..., None] / 255.0) + 0.5).astype(np.uint8)


def depth_with_colorbar(depth: np.ndarray, unit: str = "m", cmap: str = "magma_r") -> np.ndarray:
    """``uint8 (H, W + w, 3)``: the colourised ``depth`` at its own resolution (columns
    ``0..W-1`` align with the image pixel for pixel) and a labelled colour bar on the right."""
    vmin, vmax = depth_range(depth)
    rgb = colorize_depth(depth, vmin, vmax, cmap)
    bar = colorbar_strip(depth.shape[0], vmin, vmax, unit, cmap)
    return np.concatenate([rgb, bar], axis=1)


def save_depth_colorbar_png(
    path: str | Path,
    depth: np.ndarray,
    unit: str = "m",
    cmap: str = "magma_r",
    compress_level: int | None = None,
) -> None:
    """Write :func:`depth_with_colorbar` as an 8-bit PNG, atomically (``compress_level`` as
    in :func:`save_side_by_side`)."""
    from reflectdepth.io import write_image_png

    write_image_png(path, depth_with_colorbar(depth, unit, cmap), compress_level)


def _pyplot():  # noqa: ANN202 (matplotlib.pyplot)
    """Matplotlib's pyplot on the Agg backend (imported on first use: ~0.6 s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> None:  # noqa: ANN001 (a matplotlib Figure)
    """Write a figure atomically (temporary file, then rename) and close it."""
    plt = _pyplot()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, format="png", bbox_inches="tight")
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
