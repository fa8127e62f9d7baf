"""Video files for ``predict``: :class:`VideoReader` decodes frames, :class:`VideoWriter`
encodes them, both with OpenCV's FFmpeg backend.

Frames are ``uint8 (H, W, 3)`` RGB (OpenCV's BGR converted on the way in and out). The
reader checks the file before anything is written (missing, empty, not a video, a codec
FFmpeg cannot decode: :class:`~reflectdepth.errors.UserError`), takes every ``every``-th
frame and guards the frame size: a frame of another size than the first is resized to the
first size (OpenCV's FFmpeg backend already rescales such frames; the guard is for other
backends and builds) and says so in :attr:`Frame.resized_from`. The writer writes MPEG-4
Part 2 (fourcc :data:`FOURCC` = ``mp4v``, which OpenCV's pip wheels can encode; H.264 they
cannot), whose frame sides must be even: an odd width or height is padded by one replicated
column or row.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from reflectdepth.errors import UserError
from reflectdepth.predict_inputs import check_size

# FFmpeg's own messages ("moov atom not found"...) would print on stderr beside our one-line
# error; OpenCV reads this once, when its FFmpeg backend is first used.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

PathLike = str | os.PathLike
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v")
FOURCC = "mp4v"
FALLBACK_FPS = 25.0
"""Frames per second assumed when the stream gives none (FFmpeg's own default)."""


def is_video(path: PathLike) -> bool:
    """Whether ``path`` names a video by its suffix (:data:`VIDEO_SUFFIXES`)."""
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


@dataclasses.dataclass
class Frame:
    """One decoded frame: ``index`` in the input (0-based), ``time`` in seconds
    (``index / fps``), ``rgb`` ``uint8 (H, W, 3)``, and ``resized_from`` ``(W, H)`` when the
    stream delivered it at another size than the first frame's."""

    index: int
    time: float
    rgb: np.ndarray
    resized_from: tuple[int, int] | None = None


def _open_capture(path: str) -> Any:
    """``cv2.VideoCapture`` on OpenCV's FFmpeg backend, its warnings silenced."""
    import cv2

    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        return cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    finally:
        cv2.utils.logging.setLogLevel(level)


class VideoReader:
    """The frames of a video file, every ``every``-th from the first, at most ``max_frames``.

    Opening reads the first frame, so a missing, empty or unreadable file (corrupt, or a
    codec FFmpeg cannot decode) raises :class:`UserError` before anything is written.
    Attributes: ``size`` ``(W, H)`` of the first frame, ``fps`` (of the input), ``frame_count``
    (the container's estimate, ``None`` when it has none). :meth:`read` is not thread-safe:
    call it from one thread at a time.
    """

    def __init__(self, path: PathLike, every: int = 1, max_frames: int | None = None) -> None:
        import cv2

        self.path = Path(path)
        if every < 1:
            raise UserError(f"--every must be >= 1, got {every}")
        if max_frames is not None and max_frames < 1:
            raise UserError(f"--max-frames must be >= 1, got {max_frames}")
        if not self.path.is_file():
            raise UserError(
                f"{self.path}: {'not a file' if self.path.exists() else 'file not found'}"
            )
        if self.path.stat().st_size == 0:
            raise UserError(f"{self.path}: empty file (0 bytes), not a video")
        self.every, self.max_frames = int(every), max_frames
        self._cap = _open_capture(str(self.path))
        if not self._cap.isOpened():
            raise UserError(
                f"{self.path}: cannot open this video (corrupt, not a video, or a "
                "container or codec OpenCV's FFmpeg cannot read)"
            )
        ok, bgr = self._cap.read()
        if not ok or bgr is None or bgr.ndim != 3:
            self.close()
            raise UserError(
                f"{self.path}: no frame could be decoded (an unknown codec or a corrupt stream)"
            )
        self.size = (int(bgr.shape[1]), int(bgr.shape[0]))
        check_size(*self.size, str(self.path))
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if math.isfinite(fps) and 0.0 < fps < 1000.0 else FALLBACK_FPS
        count = float(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0.0)
        self.frame_count = int(count) if math.isfinite(count) and 0 < count < 1e9 else None
        self._first: np.ndarray | None = bgr
        self._index, self._done = 0, 0

    def expected_frames(self) -> int | None:
        """Frames :meth:`read` will give, when the container says how many it holds."""
        found = None if self.frame_count is None else -(-self.frame_count // self.every)
        if self.max_frames is None or found is None:
            return found if self.max_frames is None else self.max_frames
        return min(found, self.max_frames)

    def read(self) -> Frame | None:
        """The next processed frame, or ``None`` at the end (or after ``max_frames``)."""
        import cv2

        if self.max_frames is not None and self._done >= self.max_frames:
            return None
        if self._first is not None:
            bgr, self._first = self._first, None
        else:
            for _ in range(self.every - 1):
                if not self._cap.grab():
                    return None
                self._index += 1
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                return None
            self._index += 1
        resized_from = None
        if (bgr.shape[1], bgr.shape[0]) != self.size:
            resized_from = (int(bgr.shape[1]), int(bgr.shape[0]))
            bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
        self._done += 1
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return Frame(self._index, self._index / self.fps, rgb, resized_from)

    def close(self) -> None:
        self._cap.release()


class VideoWriter:
    """An mp4v video being written frame by frame (opened on the first frame)."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps, self._writer, self._size = path, fps, None, None

    def write(self, rgb: np.ndarray) -> None:
        import cv2

        h, w = rgb.shape[:2]
        if self._writer is None:
            self._size = (w + w % 2, h + h % 2)
            fourcc = cv2.VideoWriter_fourcc(*FOURCC)
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, self._size)
            if not self._writer.isOpened():
                raise UserError(f"{self.path.name}: OpenCV cannot write {FOURCC} video here")
        pad = ((0, self._size[1] - h), (0, self._size[0] - w), (0, 0))
        frame = np.pad(rgb, pad, mode="edge") if any(p[1] for p in pad) else rgb
        self._writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
