"""Colour maps and figures: valid PNGs, invalid pixels marked, near is bright."""

import numpy as np
from PIL import Image

from reflectdepth.viz import colorize_depth, depth_range, save_depth_figure, save_side_by_side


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
