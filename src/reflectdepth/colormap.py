"""Colour maps as lookup tables: depth → colour without Matplotlib on the predict path.

A Matplotlib colormap with ``N = 256`` entries maps a normalised value ``x ∈ [0, 1]`` to
entry ``min(int(x · 256), 255)``; :func:`apply` does the same with a ``(256, 3)`` uint8
table, so its colours equal ``(cmap(x)[..., :3] · 255 + 0.5).astype(uint8)`` bit for bit
(tests/test_viz.py checks it against Matplotlib). ``magma_r`` (our depth colours: near is
bright) is stored here; any other Matplotlib name is built once from Matplotlib on first use.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["apply", "table"]

_MAGMA_R = (
    "fcfdbffcfbbdfcf9bbfcf7b9fcf6b8fcf4b6fcf2b4fcf0b2fceeb0fcecaefdebacfde9aafde7a9fde5a7fde3"
    "a5fde2a3fde0a1fddea0fddc9efdda9cfed89afed799fed597fed395fed194fecf92fecd90fecc8ffeca8dfe"
    "c88cfec68afec488fec287fec185febf84febd82febb81feb97ffeb77efeb67cfeb47bfeb27afeb078feae77"
    "feac76feaa74fea973fea772fea571fea36ffea16efe9f6dfe9d6cfd9b6bfd9a6afd9869fd9668fd9467fd92"
    "66fc9065fc8e64fc8c63fc8a62fc8961fb8761fb8560fb835ffa815ffa7f5efa7d5ef97b5df9795df9785df8"
    "765cf8745cf7725cf7705cf66e5cf66c5cf56b5cf4695cf4675cf3655cf2645cf2625df1605df05f5eef5d5e"
    "ee5b5eed5a5fec5860eb5760ea5661e95462e85362e75263e55064e44f64e34e65e24d66e04c67df4a68de49"
    "68dc4869db476ad9466bd8456cd6456cd5446dd3436ed2426fd0416fcf4070cd4071cc3f71ca3e72c83e73c7"
    "3d73c53c74c43c75c23b75c03a76bf3a77bd3977bc3978ba3878b83779b73779b5367ab3367ab2357bb0357b"
    "ae347bad347cab337caa337da8327da6317da5317ea3307ea1307ea02f7f9e2f7f9c2e7f9b2e7f992d80982d"
    "80962c80942c80932b80912b81902a818e2a818c29818b298189288188278186278184268183268181258180"
    "25827e24827c23827b2382792282782281762181752181732081721f81701f816e1e816d1d816b1d816a1c81"
    "681c81671b80651a80641a806219806018805f187f5d177f5c167f5a167e59157e57157e56147d54137d5213"
    "7c51127c4f127b4e117b4c117a4a1079491078471078451077440f76420f75400f743f0f723d0f713b0f7039"
    "0f6e38106c36106b3410693310673111652f11632d11612c115f2a115c29115a271258251255241253221150"
    "21114e20114b1e11491d11471c10441a104219103f180f3d160f3b150e38140e36130d34120d31110c2f100b"
    "2d0e0b2b0d0a290c09260b09240a082209072008071e07061c06051a06051805041604041403031203030f02"
    "020d02020b020109010108010106010005000004"
)


@functools.lru_cache(maxsize=8)
def table(name: str = "magma_r") -> np.ndarray:
    """``uint8 (256, 3)`` RGB entries of the colormap ``name`` (read-only)."""
    if name == "magma_r":
        lut = np.frombuffer(bytes.fromhex("".join(_MAGMA_R)), np.uint8).reshape(256, 3)
    else:
        import matplotlib

        cmap = matplotlib.colormaps[name].resampled(256)
        lut = (cmap(np.arange(256))[:, :3] * 255.0 + 0.5).astype(np.uint8)
    lut = lut.copy()
    lut.setflags(write=False)
    return lut


def apply(norm: np.ndarray, name: str = "magma_r") -> np.ndarray:
    """Colours ``uint8 (..., 3)`` of ``norm`` (any shape, values in ``[0, 1]``; outside is
    clipped to the end colours, as Matplotlib's under/over defaults; NaN takes the first)."""
    scaled = np.nan_to_num(np.asarray(norm, np.float64) * 256.0, nan=0.0)
    index = np.clip(scaled, 0.0, 255.0).astype(np.intp)
    return table(name)[index]
