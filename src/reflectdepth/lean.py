"""``predict`` without PyTorch: the shipped pipeline on onnxruntime, NumPy and OpenCV.

Importing torch takes 1.5–3 s on a two-core machine (its operator registrations, before any
work), which alone breaks a two-second start. :class:`LeanPredictor` runs the three networks
as ONNX graphs in onnxruntime and every other step of
:meth:`Predictor.predict <reflectdepth.predictor.Predictor.predict>` in NumPy/OpenCV, for one
image at a time, in the same order:

1. resize to the network size (bilinear, antialiased: Pillow's filter, the one torch's
   ``antialias=True`` reproduces) and ``K`` with it (:func:`~reflectdepth.intrinsics.scale_K`);
2. segmentation (water at ``prob >= threshold``), depth of the real image, pose of
   ``(real, flipped)``, the plane ``n·X = d``;
3. the normal from the reflection where the options say so, with the same plausibility
   checks (:mod:`reflectdepth.reflection_plane`); the stereo depth, level and fusion of
   :mod:`reflectdepth.mirror_stereo` (already NumPy), with the shoreline's depth
   (:mod:`reflectdepth.shoreline`);
4. up-sampling (bilinear, half-pixel centres: OpenCV's ``INTER_LINEAR`` equals torch's
   ``align_corners=False``) and the plane completion ``z = d / (n·K⁻¹[u, v, 1])`` on water
   pixels whose ray meets the plane, clipped to the depth net's ``max_depth``.

The results equal the torch path's to float rounding (tests/test_lean.py compares them), not
bit for bit. Photos whose level falls back to the photometric sweep (fewer than 50 stereo
and shoreline pixels) take it from :mod:`reflectdepth.level_numpy`, the sweep in NumPy; refinement
(``--refine``) needs the torch :class:`~reflectdepth.predictor.Predictor`.

The ONNX graphs come from a cache (:func:`onnx_folder`): the first use of a weights file
exports its networks with torch (:func:`reflectdepth.export.export_onnx`, a few seconds) into
``$REFLECTDEPTH_CACHE/onnx/KEY/`` (default ``~/.cache/reflectdepth``), keyed by the weights
files' paths, sizes and modification times and the package version; later runs load the
graphs with no torch at all.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import math
import os
import shutil
import threading
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from reflectdepth import __version__, predict_options
from reflectdepth.errors import UserError
from reflectdepth.intrinsics import default_intrinsics, pixel_rays, scale_K
from reflectdepth.predict_inputs import check_heights, check_K, check_size, load_image
from reflectdepth.predict_options import (
    DEFAULT_THRESHOLD,
    FUSE_SOURCES,
    LEVEL_SOURCES,
    MASK_FILLS,
    NO_DEFAULT_MODEL,
    PLANE_SOURCES,
    SHORELINE_MODES,
    TTA_MODES,
    bundle_defaults,
)
from reflectdepth.prediction import Prediction

PathLike = str | os.PathLike
CACHE_ENV = "REFLECTDEPTH_CACHE"
RAY_EPS = 1e-6
""":data:`reflectdepth.geometry.RAY_EPS`: rays with ``n·r`` at or below it miss the plane."""


# --------------------------------------------------------------------------------------------
# the ONNX cache


def cache_root() -> Path:
    """``$REFLECTDEPTH_CACHE``, else ``$XDG_CACHE_HOME/reflectdepth``, else
    ``~/.cache/reflectdepth``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "reflectdepth"


def weights_paths(path: PathLike | Sequence[PathLike] | None) -> list[Path]:
    """The weights files ``predict --weights`` names (``None`` = the shipped model)."""
    if path is None:
        default = predict_options.default_weights_path()
        if not default.is_file():
            raise UserError(NO_DEFAULT_MODEL)
        return [default]
    if isinstance(path, str | os.PathLike):
        return [Path(path)]
    return [Path(p) for p in path]


def cache_key(paths: Sequence[Path]) -> str:
    """Key of the ONNX export of ``paths``: their resolved paths, sizes and modification
    times (and those of their ``.json``), and the package version."""
    digest = hashlib.sha256(__version__.encode())
    for path in paths:
        if not path.is_file():
            raise UserError(f"{path}: file not found")
        for file in (path, path.with_suffix(".json")):
            if file.is_file():  # a missing .json is the export's error, which names the file
                st = file.resolve().stat()
                digest.update(f"{file.resolve()}|{st.st_size}|{st.st_mtime_ns};".encode())
    return digest.hexdigest()[:20]


def onnx_folder(paths: Sequence[Path], log: Any = None) -> Path:
    """The folder with ``segmentation.onnx``, ``depth.onnx``, ``pose.onnx`` and ``onnx.json``
    (with the bundle's config) of the weights ``paths``; exported with torch on first use.
    ``log`` (a callable taking a line) hears about an export."""
    folder = cache_root() / "onnx" / cache_key(paths)
    if (folder / "onnx.json").is_file():
        return folder
    from reflectdepth.export import export_onnx
    from reflectdepth.training.export import load_merged

    networks, config = load_merged(list(paths))
    if "depth" not in networks or "pose" not in networks:
        raise UserError(f"{', '.join(map(str, paths))}: no depth or pose network in the weights")
    if log is not None:
        log(f"exporting the networks to ONNX once (cached in {folder})")
    tmp = folder.with_name(f".{folder.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        export_onnx(tmp, networks, meta={"bundle": config, "weights": [str(p) for p in paths]})
        try:
            os.replace(tmp, folder)
        except OSError:  # another process exported the same weights first
            if not (folder / "onnx.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def _machine_tag() -> str:
    """onnxruntime's version and this CPU's flags, hashed: what an optimised graph is for."""
    import onnxruntime

    from reflectdepth.runtime import cpu_flags

    text = onnxruntime.__version__ + " " + " ".join(sorted(cpu_flags()))
    return f"ort{onnxruntime.__version__}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"


# --------------------------------------------------------------------------------------------
# NumPy counterparts of the torch steps


def resize_antialiased(x: np.ndarray, width: int, height: int) -> np.ndarray:
    """``float32 (C, H, W)`` → ``(C, height, width)``, bilinear with Pillow's antialiasing
    (the filter torch's ``interpolate(..., antialias=True)`` follows)."""
    from PIL import Image

    out = [
        np.asarray(Image.fromarray(c, mode="F").resize((width, height), Image.Resampling.BILINEAR))
        for c in np.asarray(x, np.float32)
    ]
    return np.stack(out).astype(np.float32)


def resize_bilinear(x: np.ndarray, width: int, height: int) -> np.ndarray:
    """``float32 (H, W)`` → ``(height, width)``, bilinear with half-pixel centres (torch's
    ``align_corners=False``, no antialiasing)."""
    if x.shape == (height, width):
        return x.astype(np.float32, copy=True)
    return cv2.resize(x.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)


def flip_vertical(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The virtual camera's image ``I(u, 2·cy − v)`` of ``x`` ``(C, H, W)``: a row flip when
    ``cy`` is the centre row, else bilinear rows with zeros outside
    (:func:`reflectdepth.geometry.flip_vertical`)."""
    h, w = x.shape[-2:]
    cy = float(K[1, 2])
    if abs(cy - (h - 1) / 2.0) <= 1e-4:
        return np.ascontiguousarray(x[:, ::-1])
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    rows = (2.0 * cy - v).astype(np.float32)
    return np.stack(
        [cv2.remap(c, u, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) for c in x]
    )


def plane_depth(normal: np.ndarray, distance: float, K: np.ndarray, h: int, w: int) -> np.ndarray:
    """``float32 (H, W)`` z-depth of the plane ``n·X = d`` (0 where the ray misses it):
    :func:`reflectdepth.geometry.plane_depth` in float32, as the predictor computes it."""
    rays = pixel_rays(np.asarray(K, np.float32), h, w, np.float32)
    n = np.asarray(normal, np.float32)
    denom = n[0] * rays[0] + n[1] * rays[1] + n[2] * rays[2]
    hits = denom > RAY_EPS
    return np.where(hits, np.float32(distance) / np.maximum(denom, RAY_EPS), 0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# the predictor


class LeanPredictor:
    """Image → :class:`Prediction` on onnxruntime (module docstring); one image at a time.

    Build it with :meth:`from_weights`. ``plane``, ``level``, ``fuse``, ``depth_slope``,
    ``tta``, ``shoreline`` and ``mask_fill`` as in :class:`~reflectdepth.predictor.Predictor`
    (``None`` = the bundle's defaults).
    """

    runtime = "onnx"
    precision = "fp32"
    parallel_calls = 2
    """:meth:`predict` is thread-safe; the loops keep two calls in flight
    (:mod:`reflectdepth.inflight`)."""

    def __init__(
        self,
        folder: PathLike,
        source: Sequence[str] = (),
        network_size: tuple[int, int] | None = None,
        threshold: float | None = None,
        *,
        plane: str | None = None,
        level: str | None = None,
        fuse: str | None = None,
        depth_slope: float | None = None,
        tta: str | None = None,
        shoreline: str | None = None,
        mask_fill: str | None = None,
        threads: int = 0,
    ) -> None:
        from reflectdepth.runtime import onnx_session

        folder = Path(folder)
        manifest = json.loads((folder / "onnx.json").read_text())
        self.config: dict[str, Any] = dict(manifest.get("bundle") or {})
        self.networks_config = {k: v["config"] for k, v in manifest["networks"].items()}
        self.max_depth = float(manifest["networks"]["depth"].get("max_depth", math.inf))
        tag = _machine_tag()
        self.sessions = {
            name: onnx_session(
                folder / entry["file"], "cpu", threads, folder / f"{name}.{tag}.optimized.onnx"
            )
            for name, entry in manifest["networks"].items()
        }
        options: dict[str, Any] = {
            "plane": plane, "level": level, "fuse": fuse, "depth_slope": depth_slope, "tta": tta,
            "shoreline": shoreline, "mask_fill": mask_fill,
        }  # fmt: skip
        trained = bundle_defaults(self.config, options)
        self.plane = predict_options.one_of("plane", options["plane"], PLANE_SOURCES)
        self.level = predict_options.one_of("level", options["level"], LEVEL_SOURCES)
        self.fuse = predict_options.one_of("fuse", options["fuse"], FUSE_SOURCES)
        self.depth_slope = predict_options.check_depth_slope(options["depth_slope"])
        self.tta = predict_options.one_of("tta", options["tta"], TTA_MODES)
        self.shoreline = predict_options.one_of("shoreline", options["shoreline"], SHORELINE_MODES)
        self.mask_fill = predict_options.one_of("mask_fill", options["mask_fill"], MASK_FILLS)
        if threshold is None:
            threshold = DEFAULT_THRESHOLD if trained is None else trained
        self.threshold = predict_options.check_threshold(threshold)
        if network_size is None and self.config.get("input_size"):
            network_size = tuple(int(v) for v in self.config["input_size"])
        if network_size is not None:
            network_size = (int(network_size[0]), int(network_size[1]))
            check_size(*network_size, "network size")
        self.network_size = network_size
        self.source = [str(s) for s in source]
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    @classmethod
    def from_weights(
        cls,
        path: PathLike | Sequence[PathLike] | None = None,
        network_size: tuple[int, int] | None = None,
        threshold: float | None = None,
        log: Any = None,
        **options: Any,
    ) -> LeanPredictor:
        """The predictor of exported weights (as ``Predictor.from_weights``), through the
        ONNX cache (:func:`onnx_folder`; ``log`` hears about a first export)."""
        paths = weights_paths(path)
        folder = onnx_folder(paths, log)
        return cls(folder, [str(p) for p in paths], network_size, threshold, **options)

    # ------------------------------------------------------------------ description

    @property
    def unit_description(self) -> str:
        """What a relative depth of this model measures (as the torch predictor says)."""
        return predict_options.unit_description(self.networks_config.get("pose", {}))

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable description of the model (recorded next to outputs)."""
        return predict_options.model_description(self, self.networks_config, "cpu")

    # ------------------------------------------------------------------ prediction

    def _worker(self) -> concurrent.futures.ThreadPoolExecutor:
        """One thread for the reflection's SIFT matching (created on first use, once even
        when two calls ask at the same moment)."""
        with self._pool_lock:
            if self._pool is None:
                self._pool = concurrent.futures.ThreadPoolExecutor(1, "reflectdepth-sift")
        return self._pool

    def _run(self, name: str, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        session = self.sessions[name]
        feed = {k: np.ascontiguousarray(v, np.float32) for k, v in inputs.items()}
        names = [o.name for o in session.get_outputs()]
        return dict(zip(names, session.run(names, feed), strict=True))

    def predict(
        self,
        image: np.ndarray | PathLike,
        K: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        camera_height: float | None = None,
        refine_steps: int = 0,
        *,
        plane_normal: Sequence[float] | None = None,
        refine_lr: float | None = None,
        progress: bool = False,
    ) -> Prediction:
        """Depth, mask and plane of one image (arguments as ``Predictor.predict``; no
        refinement: that needs the torch runtime)."""
        del refine_lr, progress
        if refine_steps:
            raise UserError("--refine needs the torch runtime (--runtime torch)")
        check_heights([camera_height])
        rgb, where = load_image(image)
        h, w = rgb.shape[:2]
        check_size(w, h, where)
        K = default_intrinsics(w, h) if K is None else check_K(K, where)
        user = None
        if mask is not None:
            user = np.asarray(mask)
            if user.shape != (h, w):
                size = f"{user.shape[1]}x{user.shape[0]}" if user.ndim == 2 else str(user.shape)
                raise UserError(f"mask of size {size} does not match the image ({where}, {w}x{h})")
            user = user != 0
        elif "segmentation" not in self.sessions:
            raise UserError(
                f"{', '.join(self.source) or 'weights'}: no segmentation network; "
                "pass a water mask (--mask PATH)"
            )
        net_w, net_h = self.network_size or (w, h)
        x = rgb.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0)
        K32 = K.astype(np.float32)
        if (net_w, net_h) == (w, h):
            x_n, K_n = x, K32
        else:
            x_n = np.clip(resize_antialiased(x, net_w, net_h), 0.0, 1.0)
            K_n = scale_K(K32.astype(np.float64), net_w / w, net_h / h).astype(np.float32)
        if user is not None:
            small = cv2.resize(user.astype(np.uint8), (net_w, net_h),
                               interpolation=cv2.INTER_NEAREST_EXACT)  # fmt: skip
            prob_n = small.astype(np.float32)
        else:
            prob_n = self._run("segmentation", image=x_n[None])["prob"][0, 0]
        mask_n = (prob_n >= self.threshold).astype(np.float32)
        if user is not None:
            prob, water = user.astype(np.float32), user
        else:
            prob = resize_bilinear(prob_n, w, h)
            water = prob >= self.threshold
        given = None
        if plane_normal is not None:
            given = np.asarray(plane_normal, np.float64).reshape(-1)
            if given.shape != (3,) or not np.isfinite(given).all() or np.linalg.norm(given) < 1e-9:
                raise UserError(
                    f"plane normal must be 3 finite numbers, not all zero, got {plane_normal!r}"
                )
        estimate = None
        if self.plane == "reflection" and given is None:
            # SIFT is nearly single-threaded: it runs beside the depth and pose networks
            from reflectdepth.reflection_plane import estimate_plane_normal

            candidates = None
            if self.mask_fill == "reflection" and user is None:
                from reflectdepth.reflection_mask import fill_candidates

                candidates = fill_candidates(water, prob)
            estimate = self._worker().submit(
                estimate_plane_normal, rgb, water, K, candidates=candidates
            )
        depth_n = self._run("depth", image=x_n[None], mask=mask_n[None, None])["depth"][0, 0]
        if self.tta == "flip":
            flipped = self._run(
                "depth", image=np.ascontiguousarray(x_n[None, :, :, ::-1]),
                mask=np.ascontiguousarray(mask_n[None, None, :, ::-1]),
            )["depth"][0, 0]  # fmt: skip
            depth_n = 0.5 * (depth_n + flipped[:, ::-1])
        if self.depth_slope != 1.0:
            from reflectdepth.depth_range import with_log_slope

            depth_n = with_log_slope(depth_n, self.depth_slope, where=mask_n < 0.5)
        pose = self._run(
            "pose", real=(x_n * (1.0 - mask_n))[None], virtual=flip_vertical(x_n, K_n)[None]
        )
        normal = pose["normal"][0].astype(np.float32)
        distance = float(pose["distance"][0])
        source, checks, rejected, filled = "network", [], None, 0
        if given is not None:
            normal, source = (given / np.linalg.norm(given)).astype(np.float32), "given"
        if estimate is not None:
            from reflectdepth.reflection_plane import choose_normal

            found = estimate.result()
            chosen, checks, rejected = choose_normal(found, water, K, normal)
            if chosen is not None:
                source, normal = "reflection", chosen.astype(np.float32)
                if found.keypoints is not None:  # mask_fill="reflection"
                    from reflectdepth.reflection_mask import fill_missed_water

                    water, filled = fill_missed_water(
                        found, water, prob, K, chosen, candidates=candidates
                    )
        if source == "network":
            checks = checks + _network_checks(normal, water, K)
        stereo = shore = None
        if self.level == "stereo" or self.fuse == "stereo":
            from reflectdepth.shoreline import shoreline_depth, with_shoreline

            if self.shoreline == "on":
                shore = shoreline_depth(water, K, normal, distance)
            if source in ("reflection", "given"):
                from reflectdepth.mirror_stereo import mirror_stereo_depth

                stereo = mirror_stereo_depth(
                    rgb, water, K, normal.astype(np.float64), distance=distance
                ).depth
                if shore is not None:
                    stereo = with_shoreline(stereo, shore)
        level, level_factor = self.level, 1.0
        if level in ("photometric", "stereo"):
            factor = None
            if level == "stereo" and (stereo is not None or shore is not None):
                from reflectdepth.mirror_stereo import stereo_level_factor

                depth_up = resize_bilinear(depth_n, w, h)
                if shore is not None:  # the waterline first, then the stereo depth
                    factor = stereo_level_factor(depth_up, shore)
                    if factor is not None:
                        level = "shoreline"
                if factor is None and stereo is not None:
                    factor = stereo_level_factor(depth_up, stereo)
            if factor is None:
                level = "photometric"
                factor = self._photometric_factor(x_n, water, K_n, normal, distance, depth_n)
            depth_n = (depth_n * np.float32(factor)).astype(np.float32)
            level_factor = float(np.float32(factor))
        depth = resize_bilinear(depth_n, w, h)
        fused = 0
        sparse = self._fusion_depth(stereo, shore)
        if self.fuse == "stereo" and sparse is not None and (sparse > 0).any():
            from reflectdepth.mirror_stereo import stereo_correction

            depth = stereo_correction(depth, sparse)
            fused = int((sparse > 0).sum())
        plane = np.minimum(plane_depth(normal, distance, K32, h, w), np.float32(self.max_depth))
        completed = np.where(water & (plane > 0), plane, depth)
        unit = predict_options.output_unit(camera_height, distance, self.unit_description)
        scale = unit["scale"]
        return Prediction(
            depth=(completed * scale).astype(np.float32),
            mask=water.astype(bool),
            water_prob=prob.astype(np.float32),
            network_depth=(depth * scale).astype(np.float32),
            normal=normal.astype(np.float64),
            distance=distance * scale,
            K=K.astype(np.float64),
            **unit,
            mask_source="predicted" if user is None else "user",
            network_size=(net_w, net_h),
            plane_source=source,
            level_source=level,
            plane_checks=checks,
            rejected_normal=rejected,
            fused_pixels=fused,
            level_factor=level_factor,
            mask_filled=filled,
        )

    @staticmethod
    def _fusion_depth(stereo: np.ndarray | None, shore: np.ndarray | None) -> np.ndarray | None:
        """The sparse depth (H, W; 0 = none) that ``fuse="stereo"`` corrects towards: the
        stereo depth (with the shoreline's pixels), ``None`` for a photo whose plane is the
        pose net's (no stereo; its ``shore`` is not fused)."""
        del shore
        return stereo

    def _photometric_factor(
        self,
        x_n: np.ndarray,
        water: np.ndarray,
        K_n: np.ndarray,
        normal: np.ndarray,
        distance: float,
        depth_n: np.ndarray,
    ) -> float:
        """The photometric level's factor for ``depth_n`` (h, w) at network size: the sweep
        the model was trained with (:mod:`reflectdepth.level_numpy`, no torch), through the
        plane ``normal`` at ``distance``, on the input-size ``water`` area-resized to it."""
        from reflectdepth import level_numpy

        h_n, w_n = depth_n.shape
        small = cv2.resize(water.astype(np.float32), (w_n, h_n), interpolation=cv2.INTER_AREA)
        small = small > 0.5
        options = level_numpy.sweep_options(self.config.get("train_config") or {})
        found = level_numpy.photometric_level(x_n, small, K_n, normal, **options)
        support = None if found.fallback else found.support
        return level_numpy.level_factor(depth_n, small, found.level * distance, support)


def _network_checks(normal: np.ndarray, water: np.ndarray, K: np.ndarray) -> list[str]:
    from reflectdepth.reflection_plane import check_plane_normal

    check = check_plane_normal(normal.astype(np.float64), water, K)
    return [f"network implausible: {r}" for r in check.reasons]
