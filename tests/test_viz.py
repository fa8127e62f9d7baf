"""Colour maps and figures: valid PNGs, invalid pixels marked, near is bright; the lookup
tables equal Matplotlib's colours; the per-photo pictures need no Matplotlib."""

import subprocess
import sys

import matplotlib
import numpy as np
import pytest
from PIL import Image

from reflectdepth import colormap
from reflectdepth.viz import (
    PANEL_WIDTH,
    colorbar_strip,
    colorize_depth,
    depth_range,
    depth_with_colorbar,
    nice_ticks,
    save_depth_figure,
    save_side_by_side,
    side_by_side,
)


@pytest.mark.parametrize("name", ["magma_r", "viridis", "gray"])
def test_lookup_table_equals_matplotlib_bit_for_bit(name):
    x = np.random.default_rng(0).random(200_000)
    x[:6] = [0.0, 1.0, 1 / 256, 255 / 256, 0.5, np.nextafter(1.0, 0.0)]
    want = (matplotlib.colormaps[name](x)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    assert np.array_equal(colormap.apply(x, name), want)
    assert np.array_equal(colormap.apply(np.array([-0.5, 1.5, np.nan]), name)[[0, 1, 2]],
                          colormap.table(name)[[0, 255, 0]])  # fmt: skip


@pytest.mark.parametrize(
    ("vmin", "vmax", "want", "decimals"),
    [(0.0, 1.0, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0], 1), (2.3, 47.1, [10, 20, 30, 40], 0),
     (1.02, 1.13, [1.025, 1.05, 1.075, 1.1, 1.125], 3), (0.0, 0.9, [0, 0.2, 0.4, 0.6, 0.8], 1),
     (3.0, 3.0, [3.0], 2)],
)  # fmt: skip
def test_nice_ticks_are_round_and_inside(vmin, vmax, want, decimals):
    ticks, places = nice_ticks(vmin, vmax, max_ticks=6)
    np.testing.assert_allclose(ticks, want, atol=1e-12)
    assert places == decimals


def test_colorbar_strip_runs_far_dark_at_top_to_near_bright_with_labels():
    strip = colorbar_strip(128, 2.0, 40.0, "m")
    assert strip.shape[0] == 128 and strip.dtype == np.uint8
    column = strip[:, 6].astype(int).sum(axis=1)  # through the colour bar
    assert column[10] < column[64] < column[117]  # magma_r: far (top) dark, near bright
    labels = strip[:, 22:]  # right of the bar: tick labels and the unit, black on white
    assert (labels < 100).any() and (labels == 255).mean() > 0.5


def test_depth_png_keeps_the_colours_of_colorize_depth():
    depth = np.random.default_rng(1).uniform(1, 30, (40, 70))
    depth[0, 0] = 0.0
    rgb = depth_with_colorbar(depth, "camera heights")
    assert np.array_equal(rgb[:, :70], colorize_depth(depth))
    assert rgb.shape[0] == 40 and rgb.shape[1] > 70


def test_side_by_side_panels_and_shrinking():
    rng = np.random.default_rng(2)
    depth = rng.uniform(1, 50, (32, 64))
    image = rng.integers(0, 255, (32, 64, 3), dtype=np.uint8)
    fig = side_by_side(image, depth > 25, depth, gt_depth=depth)
    top = 8 + 9 + 6  # margin + title band (9 px font + 6)
    assert np.array_equal(fig[top : top + 32, 8 : 8 + 64], image)  # panels at the photo's size
    assert np.array_equal(fig[top : top + 32, 8 + 2 * 72 : 8 + 2 * 72 + 64], colorize_depth(depth))
    wide = rng.uniform(1, 50, (300, 2 * PANEL_WIDTH))
    big = side_by_side(np.zeros((300, 2 * PANEL_WIDTH, 3), np.uint8), wide > 9, wide)
    assert big.shape[1] < 3 * (PANEL_WIDTH + 8) + 120 and big.shape[0] < 300


def test_per_photo_pictures_do_not_import_matplotlib(tmp_path):
    code = (
        "import sys, numpy as np\n"
        "from reflectdepth import viz\n"
        "d = np.linspace(1, 9, 64 * 32).reshape(32, 64)\n"
        f"viz.save_depth_colorbar_png({str(tmp_path / 'd.png')!r}, d)\n"
        f"viz.save_side_by_side({str(tmp_path / 'f.png')!r}, np.zeros((32, 64, 3), np.uint8),"
        " d > 4, d)\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    assert (tmp_path / "d.png").is_file() and (tmp_path / "f.png").is_file()


def test_colorize_depth_marks_invalid_and_orders_near_bright():
    depth = np.array([[1.0, 10.0, 0.0], [np.nan, 5.0, np.inf]])
    rgb = colorize_depth(depth, vmin=1.0, vmax=10.0)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    for r, c in [(0, 2), (1, 0), (1, 2)]:
        assert (rgb[r, c] == 0).all()
    # magma_r: near (1 m) is bright, far (10 m) is dark.
    assert rgb[0, 0].astype(int).sum() > rgb[0, 1].astype(int).sum()


def test_depth_range_ignores_invalid():
    depth = np.zeros((4, 4))
    depth[0, :] = [1, 2, 3, 4]
    lo, hi = depth_range(depth, 0, 100)
    assert (lo, hi) == (1.0, 4.0)


def test_figures_are_written_as_png(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 50, (32, 64)).astype(np.float32)
    image = rng.integers(0, 255, (32, 64, 3), dtype=np.uint8)
    save_depth_figure(tmp_path / "d.png", depth, title="t")
    save_side_by_side(tmp_path / "s.png", image, depth > 25, depth, gt_depth=depth)
    for name in ["d.png", "s.png"]:
        with Image.open(tmp_path / name) as im:
            assert im.format == "PNG" and im.size[0] > 64
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.png", "s.png"]
