"""Visualisation: colourised depth maps, side-by-side figures, contact sheets.

Raw outputs (``.npy`` depth, masks) are written elsewhere; this module only turns arrays
into pictures. Matplotlib runs on the non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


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
    rgb = (plt.get_cmap(cmap)(norm)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~valid] = np.asarray(invalid_color, dtype=np.uint8)
    return rgb


def save_depth_figure(
    path: str | Path,
    depth: np.ndarray,
    title: str | None = None,
    unit: str = "m",
    cmap: str = "magma_r",
) -> None:
    """Save a colourised depth map with a colour bar (labelled in ``unit``) as PNG."""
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
) -> None:
    """Save ``image | mask | depth`` (and ``| GT depth`` when given) as one PNG figure.

    ``image`` is ``H×W×3`` uint8, ``mask`` ``H×W`` bool, depths ``H×W``; prediction and GT
    share one colour scale so they can be compared by eye.
    """
    panels = 4 if gt_depth is not None else 3
    h, w = depth.shape
    vmin, vmax = depth_range(gt_depth if gt_depth is not None else depth)
    fig, axes = plt.subplots(1, panels, figsize=(3.2 * panels * w / max(h, 1) * 0.5, 2.2), dpi=130)
    axes[0].imshow(image)
    axes[1].imshow(mask, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    shown = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    im = axes[2].imshow(shown, cmap="magma_r", vmin=vmin, vmax=vmax, interpolation="nearest")
    names = list(titles) + (["GT depth"] if gt_depth is not None else [])
    if gt_depth is not None:
        gt_shown = np.where(np.isfinite(gt_depth) & (gt_depth > 0), gt_depth, np.nan)
        axes[3].imshow(gt_shown, cmap="magma_r", vmin=vmin, vmax=vmax, interpolation="nearest")
    for ax, name in zip(axes, names, strict=True):
        ax.set_axis_off()
        ax.set_title(name, fontsize=8)
    bar = fig.colorbar(im, ax=list(axes), fraction=0.02, pad=0.01)
    bar.set_label(f"depth [{unit}]", fontsize=7)
    bar.ax.tick_params(labelsize=6)
    _save(fig, path)


def colorbar_strip(
    height: int, vmin: float, vmax: float, unit: str = "m", cmap: str = "magma_r"
) -> np.ndarray:
    """A vertical colour bar with tick labels, ``uint8 (height, w, 3)`` on white.

    Rendered with Matplotlib at exactly ``height`` pixels so it can be put beside a
    colourised map of that height (:func:`depth_with_colorbar`).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colorbar import ColorbarBase
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    dpi = 100.0
    font = float(np.clip(height / 22.0, 4.0, 12.0))
    width = int(max(40, round(font * 7.5)))
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.08, 0.04, 0.18, 0.92))
    bar = ColorbarBase(ax, cmap=plt.get_cmap(cmap), norm=Normalize(vmin=vmin, vmax=vmax))
    bar.ax.tick_params(labelsize=font, length=2, pad=1)
    bar.set_label(unit, fontsize=font, labelpad=1)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    if rgb.shape[0] != height:  # rounding of the figure size: crop or pad to exactly height
        rgb = rgb[:height]
        pad = height - rgb.shape[0]
        rgb = np.pad(rgb, ((0, pad), (0, 0), (0, 0)), constant_values=255)
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def depth_with_colorbar(depth: np.ndarray, unit: str = "m", cmap: str = "magma_r") -> np.ndarray:
    """``uint8 (H, W + w, 3)``: the colourised ``depth`` at its own resolution (columns
    ``0..W-1`` align with the image pixel for pixel) and a labelled colour bar on the right."""
    vmin, vmax = depth_range(depth)
    rgb = colorize_depth(depth, vmin, vmax, cmap)
    bar = colorbar_strip(depth.shape[0], vmin, vmax, unit, cmap)
    return np.concatenate([rgb, bar], axis=1)


def save_depth_colorbar_png(
    path: str | Path, depth: np.ndarray, unit: str = "m", cmap: str = "magma_r"
) -> None:
    """Write :func:`depth_with_colorbar` as an 8-bit PNG, atomically."""
    from reflectdepth.io import write_image_png

    write_image_png(path, depth_with_colorbar(depth, unit, cmap))


def _save(fig: plt.Figure, path: str | Path) -> None:
    """Write a figure atomically (temporary file, then rename) and close it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, format="png", bbox_inches="tight")
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
