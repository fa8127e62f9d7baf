"""Compiled (numba) kernels for the generator's hot loops, bit-identical to the NumPy code.

The renderer is written in vectorised NumPy, one pass over all rays per operation. For the
noise octaves (behind every texture, canopy hole and terrain ridge) and the terrain march,
these kernels run the same chain of operations per point in one loop, which skips work the
array code cannot: octaves already faded out at a point, noise fields the caller does not
use, march samples past a ray's first crossing. Per lookup they are no faster than OpenCV's
SIMD ``remap``; the generator gains ~10 % (BENCHMARKS.md, "Synthetic generator").

Each kernel reproduces its NumPy reference exactly — the same float32 operations in the same
order, with no fast-math — so a dataset rendered with them is byte-identical to one rendered
without (``tests/test_synth_kernels.py`` checks functions and whole scenes against the
references in :mod:`~reflectdepth.data.synth.noise` and :mod:`~reflectdepth.data.synth.terrain`).
The one operation NumPy does not have is OpenCV's bilinear interpolation, reproduced as
OpenCV 5.1 computes it: for 1, 3 and 4 channels exact fractions blended by fused
multiply-adds, ``v0 + a·(v1 - v0)`` (:func:`_fma32` issues LLVM's ``fma``); for 2 channels
its older path, fractions rounded to 1/32 and four table weights (:func:`_lookup2`). The
references' own last bits depend on the CPU (OpenCV's and BLAS's kernels are chosen per
instruction set); the match holds where the CPU has FMA (x86-64 since 2013, 64-bit Arm).

Compiled on first use and cached on disk beside this file (numba's ``cache=True``; the
first call in a fresh install takes a few seconds). ``REFLECTDEPTH_SYNTH_KERNELS=0`` in the
environment, or the :func:`disabled` context, runs the NumPy references instead (for
benchmarks and parity checks).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

_JIT = dict(nogil=True, cache=True, error_model="numpy")
_enabled = os.environ.get("REFLECTDEPTH_SYNTH_KERNELS", "1") != "0"


def enabled() -> bool:
    """Whether the generator uses these kernels (else its NumPy references)."""
    return _enabled


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the generator's NumPy references inside the ``with`` block (this process only)."""
    global _enabled
    before, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = before


@intrinsic
def _fma32(typingctx, a, b, c):
    """``a·b + c`` in float32 with one rounding (``llvm.fma``: one instruction where the CPU
    has FMA), as OpenCV's SIMD bilinear interpolation computes it."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        f32 = ir.FloatType()
        fma = builder.module.declare_intrinsic("llvm.fma", [f32], ir.FunctionType(f32, [f32] * 3))
        return builder.call(fma, args)

    return sig, codegen


@numba.njit(**_JIT)
def _floor_wrap(v, size):
    """``v - floor(v / size)·size`` in float32, as ``noise.remap`` reduces tiled coordinates."""
    return v - np.floor(v * np.float32(1.0 / size)) * np.float32(size)


@numba.njit(**_JIT)
def _blend(flat, b00, b01, b10, b11, au, av):
    """One channel of :func:`_lookup4`: ``v0 + av·(v1 - v0)`` of the two rows' blends."""
    v0 = _fma32(au, flat[b01] - flat[b00], flat[b00])
    v1 = _fma32(au, flat[b11] - flat[b10], flat[b10])
    return _fma32(av, v1 - v0, v0)


@numba.njit(**_JIT)
def _lookup4(flat, u, v, size, fields):
    """The bilinear, wrapped lookup at texel ``(u, v)`` in ``[0, size]`` of a flattened
    (size, size, 4) tile, as ``cv2.remap`` computes it for 1, 3 and 4 channels (exact
    fractions, blended by fused multiply-adds): a tuple of 4 float32, of which only the
    first ``fields`` are computed (the others are 0)."""
    mask = size - 1
    fu = np.floor(u)
    fv = np.floor(v)
    au = u - fu
    av = v - fv
    iu = np.int64(fu) & mask
    iv = np.int64(fv) & mask
    ju = (iu + 1) & mask
    jv = (iv + 1) & mask
    b00 = (iv * size + iu) * 4
    b01 = (iv * size + ju) * 4
    b10 = (jv * size + iu) * 4
    b11 = (jv * size + ju) * 4
    zero = np.float32(0.0)
    return (
        _blend(flat, b00, b01, b10, b11, au, av),
        _blend(flat, b00 + 1, b01 + 1, b10 + 1, b11 + 1, au, av) if fields > 1 else zero,
        _blend(flat, b00 + 2, b01 + 2, b10 + 2, b11 + 2, au, av) if fields > 2 else zero,
        _blend(flat, b00 + 3, b01 + 3, b10 + 3, b11 + 3, au, av) if fields > 3 else zero,
    )


@numba.njit(**_JIT)
def _lookup2(flat, u, v, size):
    """The bilinear, wrapped lookup of a flattened (size, size, 2) tile as ``cv2.remap``
    computes it for 2 channels (its older path): the fraction rounded to 1/32 texel, four
    table weights, summed in order. A tuple of 2 float32."""
    mask = size - 1
    qu = np.int64(np.rint(u * np.float32(32.0)))
    qv = np.int64(np.rint(v * np.float32(32.0)))
    iu = (qu >> 5) & mask
    iv = (qv >> 5) & mask
    ju = (iu + 1) & mask
    jv = (iv + 1) & mask
    au = np.float32(qu & 31) * np.float32(1.0 / 32.0)
    av = np.float32(qv & 31) * np.float32(1.0 / 32.0)
    one = np.float32(1.0)
    w00 = (one - av) * (one - au)
    w01 = (one - av) * au
    w10 = av * (one - au)
    w11 = av * au
    b00 = (iv * size + iu) * 2
    b01 = (iv * size + ju) * 2
    b10 = (jv * size + iu) * 2
    b11 = (jv * size + ju) * 2
    g0 = flat[b00] * w00 + flat[b01] * w01 + flat[b10] * w10 + flat[b11] * w11
    g1 = flat[b00 + 1] * w00 + flat[b01 + 1] * w01 + flat[b10 + 1] * w10 + flat[b11 + 1] * w11
    return g0, g1


@numba.njit(**_JIT)
def _weight(k, i, amp_k, wavelength_k, weights_k, footprint, per_point):
    """Octave ``k``'s weight at point ``i``: ``weights_k[k]``, or with ``per_point``
    ``amp_k[k] · clip((wavelength_k[k] / footprint[i] - 1.5)·0.4, 0, 1)``."""
    if not per_point:
        return weights_k[k]
    w = (wavelength_k[k] / footprint[i] - np.float32(1.5)) * np.float32(0.4)
    return amp_k[k] * min(max(w, np.float32(0.0)), np.float32(1.0))


@numba.njit(**_JIT)
def _octave_texels(x, y, c, s, freq, shift, feature, size):
    """Wrapped tile coordinates ``(u, v)`` of point ``(x, y)`` in one octave: rotated by
    ``(c, s)``, scaled by ``freq``, shifted by ``±shift``, times ``feature`` texels per unit."""
    u = _floor_wrap(((c * x - s * y) * freq + shift) * feature, size)
    v = _floor_wrap(((s * x + c * y) * freq - shift) * feature, size)
    return u, v


@numba.njit(**_JIT)
def fbm_sum(tile, x, y, feature, cos_k, sin_k, freq_k, shift_k, amp_k, wavelength_k,
            weights_k, footprint, per_point, fields):  # fmt: skip
    """Weighted sum over octaves of lookups into the noise tile ``tile`` (T, T, 4) float32.

    For point ``i`` and octave ``k`` the lookup is at ``((c·x - s·y)·f + shift,
    (s·x + c·y)·f - shift)`` noise units (times ``feature`` texels per unit) with the
    octave's rotation ``cos_k, sin_k``, frequency ``freq_k`` and shift ``shift_k`` (float32,
    (K,)), weighted by :func:`_weight`; from the first octave whose weight is not positive
    on, the octaves are skipped (the weight falls with ``k``). Points with a non-finite
    coordinate get NaN (unless every octave is faded out there). Returns the first
    ``fields`` (1..4) of the tile's channels, ``(N, fields)`` float32, N = ``x.size``.
    """
    n = x.size
    size = tile.shape[0]
    flat = tile.ravel()
    out = np.empty((n, fields), np.float32)
    for i in range(n):
        a0 = a1 = a2 = a3 = np.float32(0.0)
        for k in range(cos_k.size):
            wk = _weight(k, i, amp_k, wavelength_k, weights_k, footprint, per_point)
            if not wk > 0:
                break
            c, s = cos_k[k], sin_k[k]
            u, v = _octave_texels(x[i], y[i], c, s, freq_k[k], shift_k[k], feature, size)
            if not (np.isfinite(u) and np.isfinite(v)):
                a0 = a1 = a2 = a3 = np.float32(np.nan)
                break
            v0, v1, v2, v3 = _lookup4(flat, u, v, size, fields)
            a0 += wk * v0
            a1 += wk * v1
            a2 += wk * v2
            a3 += wk * v3
        out[i, 0] = a0
        if fields > 1:
            out[i, 1] = a1
        if fields > 2:
            out[i, 2] = a2
        if fields > 3:
            out[i, 3] = a3
    return out


@numba.njit(**_JIT)
def fbm_grad_sum(tile, x, y, feature, cos_k, sin_k, freq_k, shift_k, amp_k, wavelength_k,
                 weights_k, footprint, per_point):  # fmt: skip
    """As :func:`fbm_sum` for the gradient tile ``tile`` (T, T, 2): each lookup is scaled by
    the octave's frequency and rotated back into the caller's axes. Returns ``(N, 2)``."""
    n = x.size
    size = tile.shape[0]
    flat = tile.ravel()
    out = np.empty((n, 2), np.float32)
    for i in range(n):
        a0 = a1 = np.float32(0.0)
        for k in range(cos_k.size):
            wk = _weight(k, i, amp_k, wavelength_k, weights_k, footprint, per_point)
            if not wk > 0:
                break
            c, s = cos_k[k], sin_k[k]
            u, v = _octave_texels(x[i], y[i], c, s, freq_k[k], shift_k[k], feature, size)
            if not (np.isfinite(u) and np.isfinite(v)):
                a0 = a1 = np.float32(np.nan)
                break
            g0, g1 = _lookup2(flat, u, v, size)
            g0 = g0 * freq_k[k]
            g1 = g1 * freq_k[k]
            a0 += wk * (c * g0 + s * g1)
            a1 += wk * (-s * g0 + c * g1)
        out[i, 0] = a0
        out[i, 1] = a1
    return out


@numba.njit(**_JIT)
def _height(heights, x, z, x0, z0, res):
    """``Terrain.height(x, z)``: the grid ``heights`` (nz, nx) float32 at grid coordinates
    ``((x - x0)/res, (z - z0)/res)`` clamped to the grid, bilinear as ``cv2.remap`` computes
    it for one channel (float32; NaN for a non-finite position)."""
    nz, nx = heights.shape
    gx = (x - x0) / res
    gz = (z - z0) / res
    if not (np.isfinite(gx) and np.isfinite(gz)):
        return np.float32(np.nan)
    gx = min(max(gx, np.float32(0.0)), np.float32(nx - 1))
    gz = min(max(gz, np.float32(0.0)), np.float32(nz - 1))
    fx = np.floor(gx)
    fz = np.floor(gz)
    ax = gx - fx
    az = gz - fz
    ix = np.int64(fx)
    iz = np.int64(fz)
    jx = min(ix + 1, nx - 1)
    jz = min(iz + 1, nz - 1)
    v0 = _fma32(ax, heights[iz, jx] - heights[iz, ix], heights[iz, ix])
    v1 = _fma32(ax, heights[jz, jx] - heights[jz, ix], heights[jz, ix])
    return _fma32(az, v1 - v0, v0)


@numba.njit(**_JIT)
def _height_exact(heights, x, z, x0, z0, res):
    """``Terrain.height(x, z, exact=True)``: bilinear in float64 from float32 grid
    coordinates clamped to ``[0, n - 1.001]`` (NaN for a non-finite position)."""
    nz, nx = heights.shape
    gx = (x - x0) / res
    gz = (z - z0) / res
    if not (np.isfinite(gx) and np.isfinite(gz)):
        return np.nan
    gx = min(max(gx, np.float32(0.0)), np.float32(nx - 1.001))
    gz = min(max(gz, np.float32(0.0)), np.float32(nz - 1.001))
    ix = np.int64(gx)
    iz = np.int64(gz)
    fx = np.float64(gx) - np.float64(ix)
    fz = np.float64(gz) - np.float64(iz)
    top = np.float64(heights[iz, ix]) * (1.0 - fx) + np.float64(heights[iz, ix + 1]) * fx
    bottom = np.float64(heights[iz + 1, ix]) * (1.0 - fx) + np.float64(heights[iz + 1, ix + 1]) * fx
    return top * (1.0 - fz) + bottom * fz


@numba.njit(**_JIT)
def terrain_march(heights, x0, z0, res, cam_height, orig, D, lo, hi, todo, steps, t_out):
    """``Terrain._march``: for each ray ``r`` in ``todo``, samples ``steps + 1`` uniform
    parameters over ``[lo[r], hi[r]]``, takes the first whose point lies below the terrain
    and bisects the crossing 7 times on the exact surface; writes the hit into ``t_out[r]``.

    ``orig`` (3, 1) or (3, N) and ``D`` (3, N) float32 in the heading frame (y down, the
    camera ``cam_height`` above the water); ``heights`` (nz, nx) float32 over
    ``x0 + i·res, z0 + j·res``. Rays without a crossing keep ``t_out``.
    """
    shared = orig.shape[1] == 1
    fs = np.float32(steps)
    for j in range(todo.size):
        r = todo[j]
        o = 0 if shared else r
        ox, oy, oz = orig[0, o], orig[1, o], orig[2, o]
        dx, dy, dz = D[0, r], D[1, r], D[2, r]
        a = lo[r]
        span = hi[r] - a
        t_lo = a
        t_hi = a
        found = False
        for q in range(steps + 1):
            t = a + span * (np.float32(q) / fs)
            y = oy + t * dy
            gap = (cam_height - y) - _height(heights, ox + t * dx, oz + t * dz, x0, z0, res)
            if gap < 0:
                t_hi = t
                found = True
                break
            t_lo = t
        if not found:
            continue
        for _ in range(7):
            mid = np.float32(0.5) * (t_lo + t_hi)
            y = oy + mid * dy
            h = _height_exact(heights, ox + mid * dx, oz + mid * dz, x0, z0, res)
            if np.float64(cam_height - y) - h < 0:
                t_hi = mid
            else:
                t_lo = mid
        t_out[r] = t_hi
