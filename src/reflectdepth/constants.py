"""Numbers shared by the torch code and its torch-free (NumPy) ports.

They live here, in a module that imports nothing, so that the torch-free runtime
(:mod:`reflectdepth.lean`, :mod:`reflectdepth.level_numpy`) uses the very values of
:mod:`reflectdepth.geometry`, :mod:`reflectdepth.losses` and
:mod:`reflectdepth.reflection_level` without importing torch; those modules re-export them
under their old names.
"""

Z_EPS = 1e-3
"""Smallest z-depth (depth units) treated as in front of a camera; also the clamp on ``z``
before dividing, so projections stay finite and gradients bounded near ``z = 0``."""

PHOTOMETRIC_VARIANTS = ("passim+l1", "ssim+l1", "l1")
"""The photometric errors of :func:`reflectdepth.losses.photometric_error`."""

DEFAULT_SIGMA = 1.5
"""Gaussian window σ in pixels (Wang et al. 2004; kornia), used for every kernel size."""

PASSIM_EPS = 1e-5
"""PASSIM's stabiliser ε, in the units of ``μ²σ²`` for images in [0, 1] (see
:func:`reflectdepth.losses.passim`)."""

SQRT_EPS = 1e-6
"""Floor of ``1 − PASSIM`` under the square root of the photometric error (finite gradients)."""

LEVEL_RANGE: tuple[float, float] = (0.7, 100.0)
"""Default photometric sweep: depths (camera heights) from under one camera height to the
networks' ``max_depth`` …"""
LEVEL_HYPOTHESES = 24
"""… in 24 log-spaced levels (a 24 % step) …"""
LEVEL_DOWNSCALE = 2
"""… at half resolution — chosen on the training split (docs/self_supervision_findings.md §11)."""

AUTO_PE_CAP_FALLBACK = 0.33
"""``pe_cap: auto`` when no pixel has a far-depth reflection sample (the plateau level
measured in docs/self_supervision_findings.md)."""
