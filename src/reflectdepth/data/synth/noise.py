"""Band-limited noise for textures, terrain and ripples, sampled through OpenCV.

Everything random-looking in a synthetic scene (terrain relief, grass, bark, clouds, ripples)
is a sum of octaves of one precomputed, tileable, band-limited noise tile: white noise
filtered in the Fourier domain (so it tiles seamlessly), ``TILE`` pixels square with features
``FEATURE`` pixels apart. One noise *unit* of input coordinate is one feature wavelength.
Sampling is a single ``cv2.remap`` (bilinear, wrap-around) per octave, which is an order of
magnitude faster than lattice noise written in NumPy. The tile is built once per process from
a fixed seed, so every process sees the same noise; scenes differ by the offsets, scales and
rotations they sample it with.

Octaves finer than the pixel footprint are faded out (``footprint`` = size of a pixel in
noise units at the shaded point), a cheap prefilter that keeps distant textures from aliasing.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from reflectdepth.data.synth import kernels

TILE = 256
"""Tile side in texels (a power of two keeps the FFT fast)."""

FEATURE = 16.0
"""Texels per noise unit: the tile holds ``TILE / FEATURE`` features across."""

_REMAP_MAX = 32000  # cv2.remap needs maps (and images) below 32767 on each side
_OCTAVE_ANGLE = 1.1  # radians between the axes of successive octaves (hides the lattice)


@functools.lru_cache(maxsize=1)
def _tiles() -> tuple[np.ndarray, np.ndarray]:
    """``(values (T, T, 4), grad (T, T, 2))``: four independent unit-variance noise fields and
    the gradient (per noise unit) of field 0."""
    rng = np.random.default_rng(20240611)
    k = np.fft.fftfreq(TILE) * TILE  # cycles per tile
    kx, ky = np.meshgrid(k, k)
    kr = np.hypot(kx, ky)
    k0 = TILE / FEATURE
    # Gaussian band around k0: features FEATURE texels apart, no DC, no texel-scale content.
    filt = np.exp(-(((kr - 0.7 * k0) / (0.45 * k0)) ** 2)) * (kr > 0)
    values = []
    grad = None
    for c in range(4):
        spec = np.fft.fft2(rng.standard_normal((TILE, TILE))) * filt
        field = np.fft.ifft2(spec).real
        std = field.std()
        values.append(field / std)
        if c == 0:
            gx = np.fft.ifft2(spec * (2j * np.pi * kx / TILE)).real / std * FEATURE
            gy = np.fft.ifft2(spec * (2j * np.pi * ky / TILE)).real / std * FEATURE
            grad = np.stack([gx, gy], -1)
    return np.stack(values, -1).astype(np.float32), grad.astype(np.float32)


def remap(image: np.ndarray, x: np.ndarray, y: np.ndarray, wrap: bool) -> np.ndarray:
    """Bilinear samples of ``image`` ``(h, w[, c])`` at texel coordinates ``(x, y)`` (any equal
    shapes, float). Returns ``(N, c)`` (or ``(N,)`` for a 2-D image), ``N = x.size``.

    ``wrap`` tiles the image (coordinates are reduced modulo its size first: OpenCV keeps the
    integer part in 16 bits); otherwise coordinates are clamped to the border. OpenCV
    quantises the fraction to 1/32 texel, which is far below anything visible here.
    """
    h, w = image.shape[:2]
    x = np.asarray(x, np.float32).ravel()
    y = np.asarray(y, np.float32).ravel()
    n = x.size
    if n == 0:
        return np.zeros((0,) + image.shape[2:], np.float32)
    if wrap:
        # x - floor(x / w)·w: ~20x faster than np.mod (no sign fix-ups)
        x = x - np.floor(x * np.float32(1.0 / w)) * np.float32(w)
        y = y - np.floor(y * np.float32(1.0 / h)) * np.float32(h)
        border = cv2.BORDER_WRAP
    else:
        x = np.clip(x, 0, w - 1)
        y = np.clip(y, 0, h - 1)
        border = cv2.BORDER_REPLICATE
    shape = image.shape[2:]
    if n <= _REMAP_MAX:
        out = cv2.remap(image, x[None, :], y[None, :], cv2.INTER_LINEAR, borderMode=border)
        return out.reshape((n,) + shape)
    out = np.empty((n,) + shape, np.float32)
    for s in range(0, n, _REMAP_MAX):
        e = min(s + _REMAP_MAX, n)
        part = cv2.remap(image, x[None, s:e], y[None, s:e], cv2.INTER_LINEAR, borderMode=border)
        out[s:e] = part.reshape((e - s,) + shape)
    return out


def noise4(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Four independent unit-variance noise fields at ``(x, y)`` noise units: ``(N, 4)``."""
    values, _ = _tiles()
    return remap(values, x * FEATURE, y * FEATURE, wrap=True)


def noise_grad(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Gradient ``(N, 2)`` of noise field 0 at ``(x, y)`` noise units (per noise unit)."""
    _, grad = _tiles()
    return remap(grad, x * FEATURE, y * FEATURE, wrap=True)


def _octave_coords(x, y, k: int, offset: float):
    angle = _OCTAVE_ANGLE * k + offset
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    f = np.float32(2.0**k)
    shift = np.float32(17.3 * k + 5.1 * offset)
    return (c * x - s * y) * f + shift, (s * x + c * y) * f - shift


def _fade(k: int, footprint) -> np.ndarray | float:
    """Weight of octave ``k`` (wavelength ``2**-k``): 1 when the wavelength spans >= 4
    footprints, 0 below 1.5 (detail near the pixel scale would alias, and would differ
    between two views of the same surface)."""
    if footprint is None:
        return 1.0
    wavelength = 2.0**-k
    return np.clip((wavelength / np.asarray(footprint, np.float32) - 1.5) * 0.4, 0.0, 1.0)


def fbm_reference(
    x: np.ndarray,
    y: np.ndarray,
    octaves: int = 4,
    gain: float = 0.5,
    footprint: np.ndarray | float | None = None,
    offset: float = 0.0,
    fields: int = 4,
) -> np.ndarray:
    """:func:`fbm` in NumPy, one ``cv2.remap`` of all four fields per octave: the reference
    that ``kernels.fbm_sum`` reproduces bit for bit (``(N, fields)``, the first ``fields``
    of the four)."""
    x = np.asarray(x, np.float32).ravel()
    y = np.asarray(y, np.float32).ravel()
    total = np.zeros((x.size, 4), np.float32)
    amp = 1.0
    norm = sum(gain ** (2 * k) for k in range(octaves)) ** 0.5
    for k in range(octaves):
        w = _fade(k, footprint)
        if np.isscalar(w) or np.ndim(w) == 0:
            if float(w) <= 0.0:
                break
            wk = np.float32(amp * float(w))
        else:
            if not np.any(w > 0):
                break
            wk = (amp * w).astype(np.float32)[:, None]
        xk, yk = _octave_coords(x, y, k, offset)
        total += wk * noise4(xk, yk)
        amp *= gain
    return total[:, :fields] / np.float32(norm)


@functools.lru_cache(maxsize=4096)
def _octave_constants(
    octaves: int, gain: float, offset: float, footprint: float | None, per_point: bool
):
    """The per-octave constants of :func:`fbm_reference` for ``kernels.fbm_sum``, each float32
    (K,): rotation cosine and sine, frequency, shift, amplitude, wavelength and the weight
    (for a scalar or no ``footprint``, octaves cut where it fades to 0; with ``per_point``
    the kernel weighs each point and this column is unused)."""
    consts: list[list[np.float32]] = [[] for _ in range(7)]
    amp = 1.0
    for k in range(octaves):
        weight = np.float32(amp)
        if not per_point:
            w = _fade(k, footprint)
            if float(w) <= 0.0:
                break
            weight = np.float32(amp * float(w))
        angle = _OCTAVE_ANGLE * k + offset
        row = (np.cos(angle), np.sin(angle), 2.0**k, 17.3 * k + 5.1 * offset, amp, 2.0**-k, weight)
        for column, value in zip(consts, row, strict=True):
            column.append(np.float32(value))
        amp *= gain
    arrays = tuple(np.array(c, np.float32) for c in consts)
    for a in arrays:
        a.flags.writeable = False
    return arrays


_NO_FOOTPRINT = np.zeros(1, np.float32)


def _kernel_args(x, y, octaves: int, gain: float, footprint, offset: float) -> tuple:
    """Arguments of ``kernels.fbm_sum`` / ``fbm_grad_sum`` after the tile: the coordinates
    (N,) float32, the feature size, the octave constants, the footprint (N,) float32 and
    whether weights are per point."""
    x = np.ascontiguousarray(x, np.float32).ravel()
    y = np.ascontiguousarray(y, np.float32).ravel()
    per_point = footprint is not None and np.ndim(footprint) > 0
    if per_point:
        fp = np.asarray(footprint, np.float32).ravel()
        if fp.size != x.size:
            fp = np.ascontiguousarray(np.broadcast_to(fp, (x.size,)))
        key = None
    else:
        fp = _NO_FOOTPRINT
        key = None if footprint is None else float(np.float32(footprint))
    consts = _octave_constants(int(octaves), float(gain), float(offset), key, per_point)
    return (x, y, np.float32(FEATURE), *consts, fp, per_point)


def fbm(
    x: np.ndarray,
    y: np.ndarray,
    octaves: int = 4,
    gain: float = 0.5,
    footprint: np.ndarray | float | None = None,
    offset: float = 0.0,
    fields: int = 4,
) -> np.ndarray:
    """Fractal sum of ``octaves`` noise octaves at ``(x, y)`` noise units, up to four
    independent fields at once: ``(N, fields)``, roughly zero-mean with standard deviation ~1.

    The compiled form of :func:`fbm_reference` (bit-identical to its first ``fields``
    columns, ``kernels.fbm_sum``); fewer fields cost less.

    Args:
        x, y: coordinates (same shape), one unit = the wavelength of the first octave.
        octaves: number of octaves (each doubles the frequency).
        gain: amplitude ratio between successive octaves.
        footprint: pixel size in noise units at each point (``(N,)`` or scalar); octaves
            finer than it fade out. ``None`` keeps every octave.
        offset: decorrelates fields sampled at the same coordinates (e.g. per material).
        fields: how many of the four fields to return (the first ones).
    """
    if not 1 <= fields <= 4:
        raise ValueError(f"fields must be 1..4, got {fields}")
    if not kernels.enabled():
        return fbm_reference(x, y, octaves, gain, footprint, offset, fields)
    norm = sum(gain ** (2 * k) for k in range(octaves)) ** 0.5
    values, _ = _tiles()
    args = _kernel_args(x, y, octaves, gain, footprint, offset)
    return kernels.fbm_sum(values, *args, int(fields)) / np.float32(norm)


def fbm_grad_reference(
    x: np.ndarray,
    y: np.ndarray,
    octaves: int = 3,
    gain: float = 0.5,
    footprint: np.ndarray | float | None = None,
    offset: float = 0.0,
) -> np.ndarray:
    """:func:`fbm_grad` in NumPy, one ``cv2.remap`` per octave: the reference that
    ``kernels.fbm_grad_sum`` reproduces bit for bit."""
    x = np.asarray(x, np.float32).ravel()
    y = np.asarray(y, np.float32).ravel()
    total = np.zeros((x.size, 2), np.float32)
    amp = 1.0
    for k in range(octaves):
        w = _fade(k, footprint)
        if np.ndim(w) == 0:
            if float(w) <= 0.0:
                break
            wk = np.float32(amp * float(w))
        else:
            if not np.any(w > 0):
                break
            wk = (amp * w).astype(np.float32)[:, None]
        xk, yk = _octave_coords(x, y, k, offset)
        g = noise_grad(xk, yk) * np.float32(2.0**k)
        angle = _OCTAVE_ANGLE * k + offset
        c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
        # chain rule through the rotation (x', y') = R (x, y): grad_xy = Rᵀ grad_x'y'
        gx = c * g[:, 0] + s * g[:, 1]
        gy = -s * g[:, 0] + c * g[:, 1]
        total += wk * np.stack([gx, gy], 1)
        amp *= gain
    return total


def fbm_grad(
    x: np.ndarray,
    y: np.ndarray,
    octaves: int = 3,
    gain: float = 0.5,
    footprint: np.ndarray | float | None = None,
    offset: float = 0.0,
) -> np.ndarray:
    """Gradient ``(N, 2)`` (per noise unit, in the ``(x, y)`` axes) of a fractal sum of field 0,
    for bump mapping. Each octave's gradient is rotated back into the caller's axes; an
    octave's amplitude ``gain**k`` times its frequency ``2**k`` gives rougher bumps at
    ``gain > 0.5``. Compiled (``kernels.fbm_grad_sum``), bit-identical to
    :func:`fbm_grad_reference`."""
    if not kernels.enabled():
        return fbm_grad_reference(x, y, octaves, gain, footprint, offset)
    _, grad = _tiles()
    return kernels.fbm_grad_sum(grad, *_kernel_args(x, y, octaves, gain, footprint, offset))


def solid(
    X: np.ndarray,
    octaves: int = 3,
    gain: float = 0.5,
    footprint: np.ndarray | float | None = None,
    offset: float = 0.0,
    fields: int = 4,
) -> np.ndarray:
    """Pseudo-3-D noise at points ``X`` (3, N) in noise units: the normalised sum of fractal
    noise on the three coordinate planes (no streaks along any single direction), up to four
    independent unit-variance fields ``(N, fields)``."""
    a = fbm(X[0], X[1], octaves, gain, footprint, offset, fields)
    a += fbm(X[1] + 31.7, X[2], octaves, gain, footprint, offset + 2.3, fields)
    a += fbm(X[2] - 12.9, X[0], octaves, gain, footprint, offset + 4.1, fields)
    return a * np.float32(3**-0.5)


def hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random numbers in ``[0, 1)`` from integer lattice coordinates
    (e.g. the row and column of a brick), vectorised; float32."""
    h = np.full(np.shape(ints[0]), 2166136261, np.uint32)
    for i, a in enumerate(ints):
        v = np.asarray(a).astype(np.int64).astype(np.uint32)
        h = (h ^ (v * np.uint32(0x9E3779B1 + 2 * i))) * np.uint32(16777619)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x85EBCA77)
        h ^= h >> np.uint32(13)
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)
