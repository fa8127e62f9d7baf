"""Video in, video out for ``predict``: :func:`predict_video` runs one
:class:`~reflectdepth.predictor.Predictor` over the frames of a video file.

Frames are decoded by OpenCV's FFmpeg backend (:class:`VideoReader`, BGR → RGB, ``uint8
(H, W, 3)``) in a worker thread, and each frame's outputs are encoded in another while the
predictor runs on the next (on the next two where it can, :mod:`reflectdepth.inflight`;
the temporal filter still takes the frames in order). ``--outputs`` names map to files in
``OUT`` (``NAME`` = the video's file name without suffix) as for photos, one file per video:

============  =======================================================================
``png``       ``NAME_depth.mp4``: the colour depth (:func:`~reflectdepth.viz.colorize_depth`)
              at the input frame size, in a steady colour range (below)
``json``      ``NAME.jsonl``: one JSON line per processed frame (:func:`frame_record`)
``mask``      ``NAME_mask.mp4``: the water mask, white = water
``figure``    ``NAME_figure.mp4``: image | mask | depth (:func:`~reflectdepth.viz.side_by_side`)
``depth``     ``NAME_frames/FFFFFF_depth.npy``: float32 ``H×W`` depth of input frame FFFFFF
``ply``       ``NAME_frames/FFFFFF.ply``: that frame's point cloud
============  =======================================================================

A video's default is ``png,json``. The videos (:class:`~reflectdepth.video_io.VideoWriter`:
mp4v, odd sides padded by one pixel) have the input's fps divided by ``every`` and one
frame per processed input frame. **Colour range**: the 2–98 % percentiles of each frame's
depth, smoothed by an exponential filter of time constant :data:`COLOUR_TIME_CONSTANT`
seconds so the colours do not flicker; recorded per frame.

The water plane and the depth level are filtered across frames (:mod:`reflectdepth.temporal`;
``temporal_filter``, default ``plane+level``: a third less normal error and 60 % less
frame-to-frame change on synthetic clips, BENCHMARKS.md "Video"). ``K`` is resolved once,
for the first frame's size, as for photos (``--intrinsics``, ``--fov`` or the default; a
video has no EXIF). A frame of another size than the first (OpenCV's FFmpeg backend already
rescales such frames, so this is a guard) is resized to the first size — ``K`` is that
size's — and its line says ``resized_from``.
Everything is written into a hidden staging folder in ``OUT`` and moved into place when the
last frame is done; on an error nothing is left behind.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import math
import os
import shutil
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from reflectdepth import io
from reflectdepth.errors import UserError
from reflectdepth.inflight import in_order, parallel_calls
from reflectdepth.intrinsics import IntrinsicsSpec, resolve_intrinsics
from reflectdepth.temporal import (
    DEFAULT_FILTER_TIME,
    DEFAULT_TEMPORAL_FILTER,
    TEMPORAL_FILTERS,
    PlaneFilter,
    apply_filter,
)
from reflectdepth.video_io import Frame, VideoReader, VideoWriter

if TYPE_CHECKING:
    from reflectdepth.prediction import Prediction
    from reflectdepth.predictor import Predictor

PathLike = str | os.PathLike
DEFAULT_VIDEO_OUTPUTS = ("png", "json")
"""What ``predict`` writes for a video unless ``--outputs`` says otherwise."""
VIDEO_FILES = {"png": "_depth.mp4", "json": ".jsonl", "mask": "_mask.mp4", "figure": "_figure.mp4"}
"""``--outputs`` names → suffixes of the per-video files (``depth``, ``ply``: per frame)."""
FRAME_FILES = {"depth": "_depth.npy", "ply": ".ply"}
COLOUR_TIME_CONSTANT = 1.0
"""Seconds: the time constant of the colour range's exponential filter."""


def _fit(canvas: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``canvas`` cropped or padded with white to ``shape`` = (H, W): one video, one size."""
    out = np.full((*shape, 3), 255, np.uint8)
    h, w = min(shape[0], canvas.shape[0]), min(shape[1], canvas.shape[1])
    out[:h, :w] = canvas[:h, :w]
    return out


class _ColourRange:
    """The colour range of the depth video: each frame's 2–98 % percentiles, exponentially
    filtered with time constant :data:`COLOUR_TIME_CONSTANT`."""

    def __init__(self) -> None:
        self.range: tuple[float, float] | None = None

    def update(self, depth: np.ndarray, dt: float) -> tuple[float, float]:
        from reflectdepth.viz import depth_range

        lo, hi = depth_range(depth)
        if self.range is not None:
            a = 1.0 - math.exp(-dt / COLOUR_TIME_CONSTANT)
            lo, hi = (
                self.range[0] + a * (lo - self.range[0]),
                self.range[1] + a * (hi - self.range[1]),
            )
        self.range = (lo, max(hi, lo + 1e-6))
        return self.range


def frame_record(
    frame: Frame, pred: Prediction, colour_range: tuple[float, float], extra: Mapping[str, Any]
) -> dict[str, Any]:
    """One line of ``NAME.jsonl``: ``frame`` (input index), ``time_s``, then
    :meth:`Prediction.to_json` (plane normal and distance, its source and checks, K, scale,
    unit, depth level and its factor...; the plane's convention line left out),
    ``colour_range`` (the depth video's ``[vmin, vmax]``), ``extra`` (the filter state,
    intrinsics source, weights) and ``resized_from`` when the frame was resized."""
    record: dict[str, Any] = {"frame": frame.index, "time_s": round(frame.time, 6)}
    summary = pred.to_json()
    summary["plane"].pop("convention", None)
    record.update(summary)
    record["colour_range"] = [float(v) for v in colour_range]
    record.update(extra)
    if frame.resized_from is not None:
        record["resized_from"] = list(frame.resized_from)
    return record


class _Outputs:
    """The staged files of one video (:func:`predict_video`), written from one thread."""

    def __init__(
        self, stage: Path, name: str, outputs: Sequence[str], fps: float, ply_stride: int
    ) -> None:
        self.stage, self.name, self.outputs, self.ply_stride = stage, name, outputs, ply_stride
        self.videos = {
            k: VideoWriter(stage / f"{name}{VIDEO_FILES[k]}", fps)
            for k in ("png", "mask", "figure")
            if k in outputs
        }
        self.frames_dir = stage / f"{name}_frames"
        if any(k in outputs for k in FRAME_FILES):
            self.frames_dir.mkdir()
        self.jsonl = (
            open(stage / f"{name}.jsonl", "w", encoding="utf-8") if "json" in outputs else None
        )
        self.figure_shape: tuple[int, int] | None = None

    def write(
        self,
        frame: Frame,
        pred: Prediction,
        record: Mapping[str, Any],
        colour_range: tuple[float, float],
    ) -> None:
        from reflectdepth import pointcloud, viz
        from reflectdepth.outputs import unit_label

        if "png" in self.videos:
            self.videos["png"].write(viz.colorize_depth(pred.depth, *colour_range))
        if "mask" in self.videos:
            self.videos["mask"].write(
                np.repeat(pred.mask[..., None], 3, axis=2).astype(np.uint8) * 255
            )
        if "figure" in self.videos:
            canvas = viz.side_by_side(
                frame.rgb, pred.mask, pred.depth, unit=unit_label(pred), value_range=colour_range
            )
            self.figure_shape = self.figure_shape or canvas.shape[:2]
            self.videos["figure"].write(_fit(canvas, self.figure_shape))
        stem = self.frames_dir / f"{frame.index:06d}"
        if "depth" in self.outputs:
            io.write_npy(f"{stem}{FRAME_FILES['depth']}", pred.depth.astype(np.float32))
        if "ply" in self.outputs:
            pointcloud.save_point_cloud(
                f"{stem}{FRAME_FILES['ply']}",
                pred.depth,
                pred.K,
                frame.rgb,
                stride=self.ply_stride,
                mask=pred.mask,
            )
        if self.jsonl is not None:
            self.jsonl.write(io.json_text(record) + "\n")

    def close(self) -> None:
        for video in self.videos.values():
            video.close()
        if self.jsonl is not None:
            self.jsonl.close()

    def finals(self, out_dir: Path) -> dict[str, tuple[Path, Path]]:
        """``--outputs`` name → (staged path, final path)."""
        names = {k: f"{self.name}{VIDEO_FILES[k]}" for k in VIDEO_FILES if k in self.outputs}
        if any(k in self.outputs for k in FRAME_FILES):
            names["frames"] = self.frames_dir.name
        return {k: (self.stage / n, out_dir / n) for k, n in names.items()}


@dataclasses.dataclass
class VideoResult:
    """What :func:`predict_video` wrote: ``files`` (``--outputs`` name, or ``"frames"`` for
    the per-frame folder → path), ``frames`` processed, output ``fps``, frame ``size``
    ``(W, H)``, ``resized`` frames."""

    files: dict[str, Path]
    frames: int
    fps: float
    size: tuple[int, int]
    resized: int


def predict_video(
    predictor: Predictor,
    path: PathLike,
    out_dir: PathLike,
    *,
    outputs: Sequence[str] | None = None,
    every: int = 1,
    max_frames: int | None = None,
    fov: float | None = None,
    intrinsics: IntrinsicsSpec | None = None,
    mask: PathLike | None = None,
    camera_height: float | None = None,
    refine_steps: int = 0,
    refine_lr: float | None = None,
    temporal_filter: str = DEFAULT_TEMPORAL_FILTER,
    filter_time: float = DEFAULT_FILTER_TIME,
    ply_stride: int = 1,
    progress: bool = False,
    meta: Mapping[str, Any] | None = None,
) -> VideoResult:
    """Predict every ``every``-th frame of the video ``path`` (at most ``max_frames``) and
    write the chosen ``outputs`` (``--outputs`` names; default :data:`DEFAULT_VIDEO_OUTPUTS`;
    the module docstring lists the files) into ``out_dir`` (created when missing, removed
    again when the video fails).

    ``temporal_filter``: ``"none"``, ``"plane"`` or ``"plane+level"``
    (:class:`~reflectdepth.temporal.PlaneFilter`, time constant ``filter_time`` seconds);
    the depth and the JSON lines then hold the filtered plane (and level), the lines also the
    frame's own (``temporal_filter``). ``mask``: one water-mask file for every frame.
    ``progress``: a tqdm bar over the frames. Raises :class:`UserError` for a bad video or
    option.
    """
    from reflectdepth.outputs import load_mask_for, parse_outputs

    chosen = parse_outputs(DEFAULT_VIDEO_OUTPUTS if outputs is None else outputs)
    if temporal_filter not in TEMPORAL_FILTERS:
        raise UserError(
            f"--temporal-filter must be one of {', '.join(TEMPORAL_FILTERS)}, "
            f"got {temporal_filter!r}"
        )
    filt = None
    if temporal_filter != "none":
        filt = PlaneFilter(filter_time, level=temporal_filter == "plane+level")
    if mask is not None and Path(mask).is_dir():
        raise UserError(f"--mask {mask}: for a video, give one mask file (used for every frame)")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: exists and is not a folder")
    reader = VideoReader(path, every, max_frames)
    try:
        w, h = reader.size
        K, k_source = resolve_intrinsics(None, w, h, fov, intrinsics, use_exif=False)
        options = {
            "K": K,
            "mask": load_mask_for(mask, reader.path, w, h),
            "camera_height": camera_height,
            "refine_steps": refine_steps,
            "refine_lr": refine_lr,
        }
        created = not out_dir.exists()
        out_dir.mkdir(parents=True, exist_ok=True)
        try:
            meta = {"intrinsics_source": k_source, **dict(meta or {})}
            return _run(
                predictor, reader, out_dir, chosen, options, filt, ply_stride, progress, meta
            )
        except BaseException:
            if created:
                with contextlib.suppress(OSError):
                    out_dir.rmdir()
            raise
    finally:
        reader.close()


def _decoded(decode: concurrent.futures.Executor, reader: VideoReader) -> Iterator[Frame]:
    """The frames in order, the next one always being decoded in ``decode`` while the
    current one is handed out."""
    ahead = decode.submit(reader.read)
    while (frame := ahead.result()) is not None:
        ahead = decode.submit(reader.read)
        yield frame


def _run(
    predictor: Predictor,
    reader: VideoReader,
    out_dir: Path,
    outputs: Sequence[str],
    options: Mapping[str, Any],
    filt: PlaneFilter | None,
    ply_stride: int,
    progress: bool,
    meta: Mapping[str, Any],
) -> VideoResult:
    """:func:`predict_video`'s loop: decode ahead, predict, filter, encode behind; stage,
    then move into place."""
    name = reader.path.stem
    fps, dt = reader.fps / reader.every, reader.every / reader.fps
    max_depth = float(predictor.max_depth)
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=reader.expected_frames(), desc=name, unit="frame")
    stage = out_dir / f".{name}.partial-{uuid.uuid4().hex[:8]}"
    stage.mkdir()
    staged = _Outputs(stage, name, outputs, fps, ply_stride)
    colours, count, resized = _ColourRange(), 0, 0
    finals = staged.finals(out_dir)
    moved: list[Path] = []
    pool = concurrent.futures.ThreadPoolExecutor
    try:
        calls = parallel_calls(predictor, options.get("refine_steps") or 0)
        with (
            pool(1, "reflectdepth-decode") as decode,
            pool(calls, "reflectdepth-predict") as predicting,
            pool(1, "reflectdepth-encode") as encode,
        ):
            pending: concurrent.futures.Future | None = None

            def run(frame: Frame) -> Prediction:
                return predictor.predict(frame.rgb, **options)

            for frame, result in in_order(predicting, run, _decoded(decode, reader), calls):
                pred = result.result()
                extra = dict(meta)
                if filt is not None:
                    step = filt.update(pred.normal, pred.distance, dt, pred.level_factor)
                    pred = apply_filter(pred, step, max_depth)
                    extra["temporal_filter"] = {**filt.describe(), **step.to_json()}
                crange = colours.update(pred.depth, dt)
                record = frame_record(frame, pred, crange, extra)
                if pending is not None:
                    pending.result()
                pending = encode.submit(staged.write, frame, pred, record, crange)
                count += 1
                resized += frame.resized_from is not None
                if bar is not None:
                    bar.update(1)
            if pending is not None:
                pending.result()
        staged.close()
        for src, dst in finals.values():
            if dst.is_dir():  # an earlier run's frames: replaced as a whole
                shutil.rmtree(dst)
            os.replace(src, dst)
            moved.append(dst)
    except BaseException:
        staged.close()
        for dst in moved:  # a failure half-way through the renames
            with contextlib.suppress(OSError):
                shutil.rmtree(dst) if dst.is_dir() else dst.unlink()
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        if bar is not None:
            bar.close()
    return VideoResult({k: dst for k, (_, dst) in finals.items()}, count, fps, reader.size, resized)
