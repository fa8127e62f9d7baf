"""One request of the web page (``reflectdepth serve``), without Gradio: the server's state
(:class:`Session`: the predictor built once in the background, the torch predictor for
refinement built on first use, the temporary folder, the recent requests' folders) and
:func:`run_request`, which checks an uploaded photo (bytes, pixels, decodable), resolves its
intrinsics (the page's field of view or ``fx, fy, cx, cy``, else the photo's EXIF 35 mm focal
length, else the default), predicts it and writes what the page shows: the water mask tinted
over the photo, the colour depth with its colour bar and unit, the plane (normal, distance,
pitch and roll, where the normal came from, its checks), a subsampled point cloud for the 3D
view and the downloads (``NAME_depth.npy``, ``NAME.ply``, ``NAME.json`` of
:func:`~reflectdepth.outputs.save_prediction`), with the time of each stage.

Files: every request writes into its own folder of ``Session.requests``; the last
:data:`KEEP_REQUESTS` requests' folders are kept, uploads older than :data:`UPLOAD_MAX_AGE_S`
are removed.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import math
import re
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from reflectdepth import io, pointcloud
from reflectdepth.errors import UserError
from reflectdepth.intrinsics import parse_intrinsics, resolve_intrinsics
from reflectdepth.outputs import PNG_LEVEL, save_prediction, unit_label
from reflectdepth.predict_inputs import check_size
from reflectdepth.reflection_plane import plane_roll_deg

MAX_UPLOAD_BYTES = 20 * 1024 * 1024
MAX_PIXELS = 16_000_000
KEEP_REQUESTS = 8
UPLOAD_MAX_AGE_S = 900
MAX_REFINE = 200
VIEW_POINTS = 150_000
"""Most points in the 3D view (a subsample; the PLY download keeps up to :data:`PLY_POINTS`)."""
PLY_POINTS = 2_000_000
EXAMPLES = Path(__file__).with_name("examples")
WATER_TINT = np.array([30, 144, 255], np.float32)


def check_upload(path: Path, max_bytes: int, max_pixels: int) -> tuple[int, int]:
    """``(width, height)`` of an uploaded image from its header; :class:`UserError` when it is
    gone, too large in bytes or pixels, too small, or not an image."""
    from PIL import Image

    if not path.is_file():
        raise UserError("the photo is no longer on the server (it keeps recent uploads only)")
    if path.stat().st_size > max_bytes:
        mb = path.stat().st_size / 2**20
        raise UserError(f"the file is {mb:.1f} MB; the limit is {max_bytes / 2**20:g} MB")
    try:
        width, height = io.image_size(path)
    except Image.DecompressionBombError:
        raise UserError(f"the photo has over {2 * Image.MAX_IMAGE_PIXELS / 1e6:.0f} MP; the "
                        f"limit is {max_pixels / 1e6:g} MP: shrink it first") from None  # fmt: skip
    except UserError:
        raise UserError(f"{path.name} is not an image (or one Pillow cannot read)") from None
    if width * height > max_pixels:
        raise UserError(
            f"the photo has {width}x{height} = {width * height / 1e6:.1f} MP; the limit is "
            f"{max_pixels / 1e6:g} MP: shrink it first"
        )
    check_size(width, height, path.name)
    return width, height


def camera_K(
    path: Path, width: int, height: int, fov: float | None, intrinsics: str | None
) -> tuple[np.ndarray, str]:
    """``(K, source)`` from the page's field of view (degrees) or ``intrinsics`` text (``fx``,
    ``fx, fy`` or ``fx, fy, cx, cy`` in pixels; the principal point defaults to the centre),
    else the photo's EXIF focal length, else the default."""
    spec = None
    values = (intrinsics or "").replace(",", " ").split()
    if values:
        if fov is not None:
            raise UserError("give a field of view or intrinsics (fx, fy, cx, cy), not both")
        if len(values) not in (1, 2, 4):
            raise UserError(f"intrinsics: expected fx, fx fy or fx fy cx cy, got {intrinsics!r}")
        spec = parse_intrinsics(dict(zip("fx fy cx cy".split(), values, strict=False)))
        spec = dataclasses.replace(spec, source="given (fx, fy, cx, cy)")
    if fov is not None and not 0.0 < fov < 180.0:
        raise UserError(f"the field of view must be in (0, 180) degrees, got {fov:g}")
    return resolve_intrinsics(path, width, height, fov, spec, use_exif=True)


def water_overlay(image: np.ndarray, mask: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """``uint8 (H, W, 3)``: ``image`` with the water (``mask`` True) tinted blue."""
    out = image.astype(np.float32)
    out[mask] = (1.0 - alpha) * out[mask] + alpha * WATER_TINT
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def plane_summary(pred: Any) -> dict[str, Any]:
    """The plane of a :class:`~reflectdepth.prediction.Prediction` for people: normal,
    distance (in ``unit``), pitch (``asin(-n_z)``, negative = looking down) and roll
    (``atan2(n_x, n_y)``) in degrees, where the normal and the depth level came from, and what
    the plane's checks found."""
    n = np.asarray(pred.normal, np.float64)
    return {
        "normal": [round(float(v), 4) for v in n],
        "distance": float(pred.distance),
        "unit": unit_label(pred),
        "pitch_deg": float(np.degrees(np.arcsin(np.clip(-n[2], -1.0, 1.0)))),
        "roll_deg": plane_roll_deg(n),
        "normal_source": pred.plane_source,
        "level_source": pred.level_source,
        "checks": list(pred.plane_checks),
    }


def plane_markdown(plane: dict[str, Any], k_source: str, K: np.ndarray, water: float) -> str:
    """The plane panel's text (Markdown)."""
    normal = ", ".join(f"{v:+.3f}" for v in plane["normal"])
    return (
        "**Water plane** n·X = d (camera frame: x right, y down, z forward)\n\n"
        f"- normal ({normal}) from the {plane['normal_source']}; checks: "
        f"{'; '.join(plane['checks']) or 'passed'}\n"
        f"- distance d = {plane['distance']:.3f} {plane['unit']}\n"
        f"- pitch {plane['pitch_deg']:+.1f}° (negative: looking down), "
        f"roll {plane['roll_deg']:+.1f}°\n"
        f"- depth level from the {plane['level_source']}; water: {100 * water:.0f} % of the photo\n"
        f"- intrinsics: {k_source}; fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, cx {K[0, 2]:.1f}, "
        f"cy {K[1, 2]:.1f} px"
    )


def write_view_cloud(
    path: Path, pred: Any, image: np.ndarray, max_points: int
) -> tuple[int, tuple[float, float, float]]:
    """Write the 3D view's point cloud as PLY: at most ``max_points`` points, without the
    farthest 3 % (the water runs to the horizon and would shrink the rest), in the viewer's
    y-up frame (x right, y up, z backwards). Returns the number of points and the viewer's
    first camera ``(alpha, beta, radius)`` (degrees, degrees, the depth's unit): orbiting the
    cloud's centre from behind, above and right of the photo's camera, so the cloud is seen
    roughly as photographed, with its relief."""
    h, w = pred.depth.shape
    stride = max(1, math.ceil(math.sqrt(h * w / max_points)))
    points, colors, _ = pointcloud.depth_to_points(pred.depth, pred.K, image, stride)
    camera = (90.0, 75.0, 1.0)
    if len(points):
        keep = points[:, 2] <= np.percentile(points[:, 2], 97.0)
        points, colors = points[keep] * np.float32([1, -1, -1]), colors[keep]
        centre = (points.min(0) + points.max(0)) / 2.0
        eye = np.array([0.1, 0.3, 0.9]) * np.linalg.norm(centre) - centre
        radius = float(np.linalg.norm(eye))
        alpha, beta = np.degrees([np.arctan2(eye[2], eye[0]), np.arccos(eye[1] / radius)])
        camera = (round(float(alpha), 2), round(float(beta), 2), round(radius, 4))
    pointcloud.write_ply(path, points, colors)
    return len(points), camera


class Session:
    """What one server holds: the predictor (built once, in a background thread, then warmed
    up on an example), the torch predictor for refinement (built on first use), the temporary
    folder and the recent requests' folders."""

    def __init__(
        self,
        load_predictor: Callable[[], Any],
        load_refiner: Callable[[], Any],
        root: Path,
        keep: int = KEEP_REQUESTS,
        max_bytes: int = MAX_UPLOAD_BYTES,
        max_pixels: int = MAX_PIXELS,
    ) -> None:
        self.root, self.keep, self.max_bytes, self.max_pixels = root, keep, max_bytes, max_pixels
        self.cache = root / "gradio"  # GRADIO_TEMP_DIR: uploads, examples and requests
        self.requests = self.cache / "requests"
        self.requests.mkdir(parents=True)
        self._load_refiner, self._refiner = load_refiner, None
        self._lock = threading.Lock()
        self._recent: collections.deque[Path] = collections.deque()
        self._count = 0
        self._pool = concurrent.futures.ThreadPoolExecutor(1, "reflectdepth-load")
        self.loading = self._pool.submit(self._load, load_predictor)

    @staticmethod
    def _load(load_predictor: Callable[[], Any]) -> tuple[Any, float]:
        start = time.perf_counter()
        predictor = load_predictor()
        if (EXAMPLES / "lake.png").is_file():  # the first run is slower (onnxruntime's set-up)
            predictor.predict(io.read_image(EXAMPLES / "lake.png"))
        return predictor, time.perf_counter() - start

    def predictor(self) -> Any:
        """The server's predictor (waits while it loads; a failed load raises its error)."""
        return self.loading.result()[0]

    def refiner(self) -> Any:
        """The torch predictor for refinement: the server's own where that is a torch one."""
        with self._lock:
            if self._refiner is None:
                main = self.predictor()
                torch = getattr(main, "runtime", None) == "torch"
                self._refiner = main if torch else self._load_refiner()
            return self._refiner

    def new_request(self) -> Path:
        """A fresh folder for one request's files."""
        with self._lock:
            self._count += 1
            folder = self.requests / f"{self._count:06d}"
        folder.mkdir()
        return folder

    def finish_request(self, folder: Path) -> None:
        """Keep ``folder`` among the last :attr:`keep` requests' (removing older ones) and
        remove uploads older than :data:`UPLOAD_MAX_AGE_S`."""
        with self._lock:
            self._recent.append(folder)
            old = [self._recent.popleft() for _ in range(len(self._recent) - self.keep)]
        for path in old:
            shutil.rmtree(path, ignore_errors=True)
        for entry in self.cache.iterdir():  # uploads: Gradio's folders named by their hash
            if re.fullmatch(r"[0-9a-f]{32,}", entry.name) and entry.is_dir():
                if time.time() - entry.stat().st_mtime > UPLOAD_MAX_AGE_S:
                    shutil.rmtree(entry, ignore_errors=True)

    def close(self) -> None:
        """Wait for a load in progress, then remove the temporary folder."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        shutil.rmtree(self.root, ignore_errors=True)


def run_request(
    session: Session,
    photo: str | None,
    fov: float | None = None,
    intrinsics: str | None = None,
    camera_height: float | None = None,
    refine: int = 0,
    progress: Callable[..., Any] | None = None,
) -> dict[str, Any]:
    """Predict one uploaded photo (a file path) into a new request folder; returns the files,
    the texts and the seconds of each stage. :class:`UserError` for a bad photo or setting.
    A field of view or camera height of 0 means "not given" (an empty number field)."""
    step = progress or (lambda fraction, desc: None)
    if not photo:
        raise UserError("upload a photo (or pick an example) first")
    fov, camera_height = (None if not v else float(v) for v in (fov, camera_height))
    if camera_height is not None and not (math.isfinite(camera_height) and camera_height > 0):
        raise UserError(
            f"the camera height must be a positive number of metres, got {camera_height:g}"
        )
    if not 0 <= int(refine or 0) <= MAX_REFINE:
        raise UserError(f"refinement steps must be in 0..{MAX_REFINE}, got {refine}")
    refine = int(refine or 0)
    times: dict[str, float] = {}
    start = mark = time.perf_counter()
    path = Path(photo)
    width, height = check_upload(path, session.max_bytes, session.max_pixels)
    try:
        image = io.read_image(path)
    except UserError as exc:  # name the upload, not its place in the server's cache
        raise UserError(str(exc).replace(str(path), path.name)) from None
    K, k_source = camera_K(path, width, height, fov, intrinsics)
    times["load (checks, decode, intrinsics)"] = time.perf_counter() - mark
    mark = time.perf_counter()
    if not session.loading.done():
        step(0.1, desc="waiting for the model to load")
    predictor = session.predictor()
    if refine:
        step(0.1, desc="loading the torch model for refinement (once per server)")
        predictor = session.refiner()
    if time.perf_counter() - mark > 0.01:
        times["model (waiting for its load)"] = time.perf_counter() - mark
    step(0.2, desc="predicting")
    mark = time.perf_counter()
    pred = predictor.predict(
        image, K=K, camera_height=camera_height, refine_steps=refine, progress=bool(refine)
    )
    times["predict"] = time.perf_counter() - mark
    step(0.9, desc="writing the outputs")
    mark = time.perf_counter()
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", path.stem)[:40].strip("_") or "photo"
    plane = plane_summary(pred)
    meta = {
        "image": path.name, "intrinsics_source": k_source, "model": predictor.describe(),
        "weights": predictor.source or None, "plane_summary": plane, "times_s": dict(times),
    }  # fmt: skip
    folder = session.new_request()
    try:
        stride = max(1, math.ceil(math.sqrt(width * height / PLY_POINTS)))
        files = save_prediction(
            folder, name, image, pred, meta, stride, outputs=("depth", "png", "ply", "json")
        )
        overlay = folder / f"{name}_water.png"
        io.write_image_png(overlay, water_overlay(image, pred.mask), PNG_LEVEL)
        view = folder / f"{name}_view.ply"
        points, camera = write_view_cloud(view, pred, image, VIEW_POINTS)
    finally:
        session.finish_request(folder)
    times["outputs"] = time.perf_counter() - mark
    times["total"] = time.perf_counter() - start
    return {
        "overlay": str(overlay), "depth_png": str(files["depth_png"]), "view": str(view),
        "camera": camera, "downloads": [str(files[k]) for k in ("depth_npy", "ply", "json")],
        "plane": plane,
        "plane_text": plane_markdown(plane, k_source, K, float(pred.mask.mean())),
        "unit": unit_label(pred), "points": points, "times": times,
    }  # fmt: skip
