"""A temporal filter of the water plane (and the depth level) across the frames of a video.

The water plane of a camera on a tripod or a boat changes slowly, while the per-frame
estimate (the reflection's epipole, :mod:`reflectdepth.reflection_plane`, or the pose net's
where that fails) now and then jumps by a few degrees where the matches of one frame happen to
be poor; the depth level (the stereo or photometric level of each frame) jumps with it.
:class:`PlaneFilter` smooths them causally (each output depends on the current and earlier
frames only), and :func:`apply_filter` gives a frame's water pixels the depth of the filtered
plane and its dry pixels the filtered level.

Conventions (DESIGN.md §2): the plane ``{X : n·X = d}`` in camera coordinates, ``n`` unit,
camera → water; depth is z-depth; angles in degrees; times in seconds.

The filter, per frame ``dt`` seconds after the previous processed one, ``θ = exp(−dt/τ)``
with the time constant ``τ`` (``time_constant``):

* **normal** — an alpha-beta filter on the sphere: the filtered normal is carried forward by
  its angular velocity ``ω`` (a rotation vector, rad/s; at most ``max_rate_deg`` per second,
  a rocking boat's is ~2.4°/s), the frame's normal pulls it a fraction ``w·α`` of the way
  (a rotation on their great circle) and ``ω`` by ``w·β/dt`` of that rotation, with the
  critically damped (fading-memory) pair ``α = 1 − θ²``, ``β = (1 − θ)²``: a camera turning
  at a steady rate is followed without lag, a steady one is smoothed. The first frames after
  a (re)start use the growing-memory gains instead (a least-squares line through them, while
  those are larger), so the start does not hang on one frame. ``velocity=False``: a plain
  exponential filter (``α = 1 − θ``, no ``ω``; lags behind a rocking camera);
* **outliers** — from the fourth frame after a (re)start on, a frame whose normal is more than
  ``outlier_deg`` from the prediction is an outlier and gets the robust weight
  ``w = (outlier_deg / angle)²`` (1 for inliers: a jump of twice the threshold moves the
  filter a quarter as much). After ``reset_after`` seconds of outliers in a row the filter
  restarts from the current frame (the camera really turned, or the filter lost it);
* **distance** and **level** (the latter with ``level=True``) — exponential filters of
  ``log d`` and of ``log`` of the frame's depth-level factor
  (:attr:`~reflectdepth.prediction.Prediction.level_factor`), ``α = 1 − θ`` (a running mean
  over the first frames), the same robust weight with ``outlier_log`` and their own restart
  after ``reset_after`` seconds of outliers. The shipped model's distance is fixed to 1 (the
  unit is the camera height), so that filter matters only for models that predict it. The
  level matters: a frame's level is measured through that frame's plane, so a filtered plane
  with an unfiltered level mixes two frames' worth of errors (BENCHMARKS.md, "Video").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from reflectdepth.errors import UserError
from reflectdepth.lean import plane_depth
from reflectdepth.prediction import Prediction

TEMPORAL_FILTERS = ("none", "plane", "plane+level")
"""``--temporal-filter`` choices: nothing, the plane (normal and distance), or the plane and
the dry depth's level."""
DEFAULT_TEMPORAL_FILTER = "plane+level"
"""``predict``'s default for videos (measured: BENCHMARKS.md, "Video")."""
DEFAULT_FILTER_TIME = 0.25
"""Seconds: the default time constant ``τ``."""


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between the unit vectors ``a`` and ``b`` (3,)."""
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(np.dot(a, b))))


def rotate(n: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Unit vector ``n`` (3,) rotated by the rotation vector ``rotvec`` (3,; axis · angle in
    radians, right-hand rule; Rodrigues' formula)."""
    theta = float(np.linalg.norm(rotvec))
    if theta < 1e-12:
        return n / np.linalg.norm(n)
    k = rotvec / theta
    out = (
        n * math.cos(theta) + np.cross(k, n) * math.sin(theta) + k * (k @ n) * (1 - math.cos(theta))
    )
    return out / np.linalg.norm(out)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation vector (3,) of the shortest rotation taking unit ``a`` to unit ``b``."""
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.zeros(3)
    return axis / s * math.atan2(s, float(np.dot(a, b)))


@dataclasses.dataclass
class FilterStep:
    """What :meth:`PlaneFilter.update` did with one frame (the JSON of its ``temporal_filter``).

    Attributes:
        normal: ``(3,)`` the filtered unit normal.
        distance: the filtered plane distance (the frame's unit).
        level_factor: the filtered level factor, or ``None`` when the level is not filtered.
        angle_deg: the frame's normal against the filter's prediction, degrees.
        weight: the robust weight of the frame's normal (1 = inlier).
        outlier: the normal was more than ``outlier_deg`` off.
        reset: the filter restarted at this frame (the first frame, or after a run of
            outliers).
        frame_normal, frame_distance, frame_level_factor: the frame's own values.
    """

    normal: np.ndarray
    distance: float
    level_factor: float | None
    angle_deg: float
    weight: float
    outlier: bool
    reset: bool
    frame_normal: np.ndarray
    frame_distance: float
    frame_level_factor: float

    def to_json(self) -> dict[str, Any]:
        """The frame's own plane and level (``frame_*``) and what the filter did with them
        (the filtered values are the prediction's)."""
        return {
            "frame_normal": [float(v) for v in self.frame_normal],
            "frame_distance": float(self.frame_distance),
            "frame_level_factor": float(self.frame_level_factor),
            "angle_deg": round(float(self.angle_deg), 4),
            "weight": round(float(self.weight), 4),
            "outlier": bool(self.outlier),
            "reset": bool(self.reset),
        }


GATE_FRAMES = 3
"""Frames after a (re)start that are averaged at full weight before outliers are judged."""


def _robust_weight(residual: float, threshold: float) -> float:
    """1 within ``threshold``, ``(threshold / residual)²`` beyond."""
    return 1.0 if abs(residual) <= threshold else (threshold / abs(residual)) ** 2


class _LogFilter:
    """An exponential filter of ``log x`` with the robust weight and its own restart."""

    def __init__(self, threshold: float, reset_after: float) -> None:
        self.threshold, self.reset_after = threshold, reset_after
        self.log, self.outlier_time = 0.0, 0.0

    def reset(self, x: float) -> None:
        self.log, self.outlier_time = math.log(x), 0.0

    def update(self, x: float, gain: float, dt: float, judge: bool) -> None:
        residual = math.log(x) - self.log
        weight = _robust_weight(residual, self.threshold) if judge else 1.0
        self.outlier_time = self.outlier_time + dt if weight < 1.0 else 0.0
        if self.outlier_time >= self.reset_after:
            self.reset(x)
        else:
            self.log += gain * weight * residual

    @property
    def value(self) -> float:
        return math.exp(self.log)


class PlaneFilter:
    """Causal filter of a video's water planes and levels (module docstring for the method).

    Args:
        time_constant: ``τ`` seconds (> 0).
        outlier_deg: normals further than this from the prediction are down-weighted.
        outlier_log: the same for ``log`` distance and ``log`` level (0.15 ≈ 16 %).
        reset_after: seconds of consecutive outliers after which a filter restarts.
        max_rate_deg: the largest angular velocity of the normal followed, degrees/second.
        level: filter the depth level too.
        velocity: the alpha-beta filter of the normal (``False``: a plain exponential one).
    """

    def __init__(
        self,
        time_constant: float = DEFAULT_FILTER_TIME,
        outlier_deg: float = 2.0,
        outlier_log: float = 0.15,
        reset_after: float = 1.0,
        max_rate_deg: float = 5.0,
        level: bool = False,
        velocity: bool = True,
    ) -> None:
        for name, value in (
            ("time constant", time_constant),
            ("outlier_deg", outlier_deg),
            ("outlier_log", outlier_log),
            ("reset_after", reset_after),
            ("max_rate_deg", max_rate_deg),
        ):
            if not (math.isfinite(value) and value > 0):
                raise UserError(f"temporal filter: {name} must be a positive number, got {value}")
        self.time_constant, self.outlier_deg = float(time_constant), float(outlier_deg)
        self.reset_after, self.max_rate = float(reset_after), math.radians(max_rate_deg)
        self.level, self.velocity = bool(level), bool(velocity)
        self._normal = np.array([0.0, 1.0, 0.0])
        self._omega = np.zeros(3)
        self._count = -1  # frames since the (re)start; -1: none yet
        self._outlier_time = 0.0
        self._distance = _LogFilter(float(outlier_log), self.reset_after)
        self._level = _LogFilter(float(outlier_log), self.reset_after)

    @property
    def mode(self) -> str:
        """The ``--temporal-filter`` name of this filter."""
        return "plane+level" if self.level else "plane"

    def describe(self) -> dict[str, Any]:
        """The filter's settings (JSON)."""
        return {
            "mode": self.mode,
            "time_constant_s": self.time_constant,
            "outlier_deg": self.outlier_deg,
            "velocity": self.velocity,
        }

    def update(
        self, normal: np.ndarray, distance: float, dt: float, level_factor: float = 1.0
    ) -> FilterStep:
        """Take one frame's plane (``normal`` (3,), ``distance`` > 0) and level factor (> 0),
        ``dt`` seconds (> 0) after the previous frame; returns the filtered values."""
        n = np.asarray(normal, np.float64).reshape(3)
        frame = (n / np.linalg.norm(n), float(distance), float(level_factor))
        if self._count < 0:
            return self._reset(frame, 0.0)
        self._count += 1
        k = self._count  # earlier frames since the (re)start
        theta = math.exp(-dt / self.time_constant)
        if self.velocity:  # growing memory: the least-squares line through the k + 1 frames
            alpha, beta = 1.0 - theta * theta, (1.0 - theta) ** 2
            growing = (2.0 * (2 * k + 1) / ((k + 1) * (k + 2)), 6.0 / ((k + 1) * (k + 2)))
        else:  # growing memory: the mean of the k + 1 frames
            alpha, beta, growing = 1.0 - theta, 0.0, (1.0 / (k + 1), 0.0)
        if growing[0] > alpha:
            alpha, beta = growing
        judge = k >= GATE_FRAMES
        predicted = rotate(self._normal, self._omega * dt)
        error = rotation_between(predicted, frame[0])
        angle = math.degrees(float(np.linalg.norm(error)))
        weight = _robust_weight(angle, self.outlier_deg) if judge else 1.0
        self._outlier_time = self._outlier_time + dt if weight < 1.0 else 0.0
        if self._outlier_time >= self.reset_after:
            return self._reset(frame, angle)
        self._normal = rotate(predicted, weight * alpha * error)
        self._omega = self._omega + weight * beta / dt * error
        rate = float(np.linalg.norm(self._omega))
        if rate > self.max_rate:
            self._omega *= self.max_rate / rate
        gain = max(1.0 - theta, 1.0 / (k + 1))
        self._distance.update(frame[1], gain, dt, judge)
        if self.level:
            self._level.update(frame[2], gain, dt, judge)
        return self._step(frame, angle, weight, False)

    def _reset(self, frame: tuple[np.ndarray, float, float], angle: float) -> FilterStep:
        self._normal, self._omega = frame[0], np.zeros(3)
        self._count, self._outlier_time = 0, 0.0
        self._distance.reset(frame[1])
        self._level.reset(frame[2])
        return self._step(frame, angle, 1.0, True)

    def _step(
        self, frame: tuple[np.ndarray, float, float], angle: float, weight: float, reset: bool
    ) -> FilterStep:
        return FilterStep(
            normal=self._normal.copy(),
            distance=self._distance.value,
            level_factor=self._level.value if self.level else None,
            angle_deg=angle,
            weight=weight,
            outlier=angle > self.outlier_deg,
            reset=reset,
            frame_normal=frame[0],
            frame_distance=frame[1],
            frame_level_factor=frame[2],
        )


def apply_filter(pred: Prediction, step: FilterStep, max_depth: float = math.inf) -> Prediction:
    """``pred`` with the filtered plane (and level) of ``step``: a new :class:`Prediction`.

    The dry depth is ``pred.network_depth`` (the depth net's output after the level step and
    the stereo fusion), rescaled by ``step.level_factor / pred.level_factor`` when the level
    is filtered (the fusion's correction, a smooth factor, is kept as it is); the water pixels
    (``pred.mask``) get the depth of the filtered plane as
    :func:`reflectdepth.geometry.complete_with_plane` gives it (in NumPy float32:
    :func:`reflectdepth.lean.plane_depth`, no torch), as the predictor calls it: in
    the model's units (depth and distance divided by ``pred.scale``), clipped at the depth
    net's ``max_depth``, then scaled back. ``normal``, ``distance``, ``level_factor``,
    ``depth`` and ``network_depth`` change; everything else is ``pred``'s.
    """
    scale = float(pred.scale)
    dry = pred.network_depth.astype(np.float32) / np.float32(scale)
    level = pred.level_factor
    if step.level_factor is not None:
        dry = dry * np.float32(step.level_factor / pred.level_factor)
        level = step.level_factor
    h, w = dry.shape
    plane = plane_depth(step.normal, step.distance / scale, pred.K.astype(np.float32), h, w)
    plane = np.minimum(plane, np.float32(max_depth))
    completed = np.where(pred.mask & (plane > 0), plane, dry)
    return dataclasses.replace(
        pred,
        depth=(completed * np.float32(scale)).astype(np.float32),
        network_depth=(dry * np.float32(scale)).astype(np.float32),
        normal=step.normal.copy(),
        distance=float(step.distance),
        level_factor=float(level),
    )
