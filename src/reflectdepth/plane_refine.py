"""The reflection's plane normal refined by geometric least squares, optionally with a prior.

:func:`~reflectdepth.reflection_plane.normal_from_correspondences` finds the epipole
``e ~ K·n`` as the common point of the lines ``p × q`` (RANSAC, then the algebraic least
squares of ``l·e``). The algebraic residual weighs each line by how far its points are from
the epipole, not by how well the pixels fit. The *geometric* error is the distance in pixels
of each reflection ``q`` from the line through its source ``p`` and ``e``, the quantity the
keypoints' noise actually perturbs (Hartley & Zisserman §4.2, the "gold standard" over the
algebraic fit). :func:`refine_normal` minimises it over the unit normal (two degrees of
freedom, Gauss-Newton on the sphere from the algebraic fit).

Where a ``prior`` normal is given (the pose network's), it becomes a Gaussian prior of
``prior_deg`` per axis, and the result is the maximum a posteriori normal

    n* = argmin_n  Σ_i (r_i(n) / σ)²  +  |n − n_prior|² / σ_prior²

with ``σ`` the keypoints' noise in pixels (estimated from the geometric fit's residuals).
For a near-level camera the lines are almost parallel and pin the pitch down only weakly
(findings §7): there the prior carries the pitch while the lines keep the roll.

No labels, no network: pixels, ``K`` and, optionally, another normal.
"""

from __future__ import annotations

import numpy as np

__all__ = ["epipolar_offsets", "geometric_residuals", "map_normal", "refine_normal"]


def epipolar_offsets(e: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed pixel distance ``(N,)`` of each ``q`` (N, 2) from the line through its ``p``
    (N, 2) and the epipole ``e`` (3,) (homogeneous; ``e_z = 0`` is a direction)."""
    toward = e[None, :2] - p * e[2]  # direction p -> e (scaled), also for e at infinity
    step = q - p
    cross = toward[:, 0] * step[:, 1] - toward[:, 1] * step[:, 0]
    return cross / np.maximum(np.linalg.norm(toward, axis=1), 1e-12)


def geometric_residuals(
    normal: np.ndarray, p: np.ndarray, q: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """:func:`epipolar_offsets` for the epipole ``K·normal`` (``normal`` (3,), any length;
    ``K`` (3, 3))."""
    return epipolar_offsets(K @ normal, p, q)


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the tangent plane of the unit sphere at ``n`` (3,)."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


def _gauss_newton(residuals, n: np.ndarray, iterations: int, step: float = 1e-6) -> np.ndarray:
    """Minimise ``|residuals(n)|²`` over unit ``n`` (3,) from ``n``: Gauss-Newton steps in
    the tangent plane (central-difference Jacobian, 2 columns), each kept only where it
    lowers the cost (else halved, up to 8 times)."""
    n = n / np.linalg.norm(n)
    r = residuals(n)
    cost = float(r @ r)
    for _ in range(iterations):
        t1, t2 = _tangents(n)
        J = np.stack(
            [(residuals(n + step * t) - residuals(n - step * t)) / (2 * step) for t in (t1, t2)],
            axis=1,
        )
        delta, *_ = np.linalg.lstsq(J, -r, rcond=None)
        for _ in range(8):
            trial = n + delta[0] * t1 + delta[1] * t2
            trial /= np.linalg.norm(trial)
            r_trial = residuals(trial)
            if float(r_trial @ r_trial) < cost:
                break
            delta = delta / 2
        else:
            break  # no step lowers the cost: converged
        converged = np.linalg.norm(trial - n) < 1e-12
        n, r, cost = trial, r_trial, float(r_trial @ r_trial)
        if converged:
            break
    return n


def refine_normal(
    normal: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    K: np.ndarray,
    *,
    prior: np.ndarray | None = None,
    prior_deg: float = 3.0,
    noise_px: float | None = None,
    min_noise_px: float = 0.25,
    iterations: int = 20,
) -> np.ndarray:
    """The plane normal that best explains the correspondences (module docstring).

    Args:
        normal: ``(3,)`` the starting normal (e.g. RANSAC's algebraic fit), camera → water.
        p, q: ``(N, 2)`` pixels of the scene points and of their reflections (the inliers).
        K: ``(3, 3)`` intrinsics, pixels.
        prior: ``(3,)`` a normal to fuse with (the pose net's); ``None`` = the geometric fit.
        prior_deg: the prior's standard deviation per axis, degrees.
        noise_px: the keypoints' noise, pixels; ``None`` = the geometric fit's residual RMS
            (``N − 2`` degrees of freedom), at least ``min_noise_px``.
        iterations: Gauss-Newton iterations per fit.

    Returns:
        ``(3,)`` unit normal with ``n_y > 0``. With fewer than 3 correspondences (nothing to
        refine: two lines meet in one point) ``normal`` itself, normalised.
    """
    p = np.asarray(p, np.float64).reshape(-1, 2)
    q = np.asarray(q, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    if len(p) >= 3:
        n = _gauss_newton(lambda m: geometric_residuals(m, p, q, K), n, iterations)
        if prior is not None:
            r = geometric_residuals(n, p, q, K)
            sigma = noise_px or max(min_noise_px, float(np.sqrt(r @ r / (len(r) - 2))))
            n = map_normal(n, p, q, K, prior, prior_deg=prior_deg, noise_px=sigma,
                           iterations=iterations)  # fmt: skip
    return n if n[1] > 0 else -n


def map_normal(
    normal: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    K: np.ndarray,
    prior: np.ndarray,
    *,
    prior_deg: float = 3.0,
    noise_px: float = 0.5,
    iterations: int = 20,
) -> np.ndarray:
    """The maximum a posteriori normal of the module docstring, from ``normal`` (3,) without
    a geometric fit first: any number of correspondences ``p``, ``q`` (N, 2), each line's
    pixel distance at ``noise_px``, and ``prior`` (3,) at ``prior_deg`` per axis -> ``(3,)``
    unit normal with ``n_y > 0``."""
    p = np.asarray(p, np.float64).reshape(-1, 2)
    q = np.asarray(q, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    n = np.asarray(normal, np.float64)  # _gauss_newton normalises it
    m = np.asarray(prior, np.float64)
    m = m / np.linalg.norm(m)
    m = m if m @ n > 0 else -m
    weight = 1.0 / np.radians(prior_deg)

    def posterior(c: np.ndarray) -> np.ndarray:
        c = c / np.linalg.norm(c)
        return np.concatenate([geometric_residuals(c, p, q, K) / noise_px, (c - m) * weight])

    n = _gauss_newton(posterior, n, iterations)
    return n if n[1] > 0 else -n
