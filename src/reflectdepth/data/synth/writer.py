"""Write a synthetic dataset in the DESIGN.md §4 layout, in parallel and deterministically.

::

    OUT/rgb/scene_000000.png        8-bit RGB
    OUT/depth/scene_000000.png      16-bit, metres·256, 0 = invalid (sky)
    OUT/mask/scene_000000.png       0 / 255 (water)
    OUT/cameras.json                {"scene_000000": {"K", "plane", "camera_height", ...}}
    OUT/splits/train.txt, test.txt  one name per line
    OUT/synth.json                  what generated it (marks the folder as a synth output)

Scene ``i`` is rendered from ``scene_seed(seed, i)``, so the files do not depend on the
number of worker processes. Every file is written atomically (temporary name + rename), and
``cameras.json``, the splits and the final ``synth.json`` only after all images exist, so an
interrupted run never looks finished. A non-empty folder is only overwritten when it is a
previous synth output (its ``synth.json`` says so); its old scene files are removed first.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path
from typing import Any

import numpy as np

from reflectdepth import io
from reflectdepth.data.synth import kernels
from reflectdepth.data.synth.generate import GENERATOR_VERSIONS, render_scene, scene_seed
from reflectdepth.errors import UserError

MIN_SIZE = 32
"""Smallest image side (pixels) the generator accepts."""
MAX_SIZE = 8192
MARKER = "synth.json"
GENERATOR = "reflectdepth.synth/1"
_SUBDIRS = ("rgb", "depth", "mask")


def scene_name(index: int) -> str:
    """File stem of scene ``index``: ``scene_000123``."""
    return f"scene_{index:06d}"


def _check_args(num: Any, size: Any, test_fraction: Any, workers: Any) -> tuple[int, int]:
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num <= 0:
        raise UserError(f"num must be a positive number of scenes, got {num!r}")
    try:
        width, height = (int(v) for v in size)
    except (TypeError, ValueError):
        raise UserError(f"size must be (width, height) in pixels, got {size!r}") from None
    if min(width, height) < MIN_SIZE:
        raise UserError(f"size {width}x{height} is too small: each side must be >= {MIN_SIZE} px")
    if max(width, height) > MAX_SIZE:
        raise UserError(f"size {width}x{height} is too large: each side must be <= {MAX_SIZE} px")
    if not isinstance(test_fraction, (int, float)) or not 0.0 <= test_fraction < 1.0:
        raise UserError(f"test_fraction must be in [0, 1), got {test_fraction!r}")
    if workers is not None and (not isinstance(workers, (int, np.integer)) or workers < 1):
        raise UserError(f"workers must be a positive integer or None, got {workers!r}")
    return width, height


def _prepare(out: Path) -> None:
    """Create ``out`` or check it may be overwritten; remove an old synth dataset's scenes."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        marker = out / MARKER
        try:
            ours = json.loads(marker.read_text(encoding="utf-8")).get("generator") == GENERATOR
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise UserError(
                f"{out}: folder is not empty and is not a previous 'reflectdepth synth' output "
                f"(no {MARKER}); choose an empty or new folder"
            )
        for sub in _SUBDIRS:
            for f in (out / sub).glob("scene_*.png"):
                f.unlink()
        for f in ("cameras.json", "splits/train.txt", "splits/test.txt"):
            (out / f).unlink(missing_ok=True)
    for sub in (*_SUBDIRS, "splits"):
        (out / sub).mkdir(parents=True, exist_ok=True)


PNG_COMPRESS_LEVEL = 1
"""zlib level of the dataset's PNGs. Lossless at any level (the same pixels); at Pillow's
default 6, encoding took ~60 ms of a 512x256 scene's ~450 ms, at 1 ~15 ms for ~10 % more
bytes."""


def _write_scene(job: tuple[str, int, int, int, int, int]) -> tuple[int, dict]:
    """Render and write one scene; returns (index, cameras.json record)."""
    out, index, seed, width, height, generator = job
    root = Path(out)
    name = scene_name(index)
    scene = render_scene(scene_seed(seed, index), width, height, generator=generator)
    level = PNG_COMPRESS_LEVEL
    io.write_image_png(root / "rgb" / f"{name}.png", scene.rgb, compress_level=level)
    io.write_depth_png16(
        root / "depth" / f"{name}.png", scene.depth, scale=256.0, compress_level=level
    )
    io.write_mask_png(root / "mask" / f"{name}.png", scene.mask, compress_level=level)
    return index, scene.camera_entry()


def _warm_kernels() -> None:
    """Compile (or load) the generator's numba kernels here before the workers start, so
    that they read numba's on-disk cache instead of all compiling and writing it at once (a
    small scene exercises every kernel with the argument types of a real one)."""
    if kernels.enabled():
        render_scene(0, 64, 32)


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core already


def split_names(names: list[str], test_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic train/test split: ``round(test_fraction·N)`` names (at least one when
    ``test_fraction > 0`` and N > 1) drawn by a generator seeded with ``seed``; both lists keep
    the original order."""
    n = len(names)
    n_test = int(round(test_fraction * n))
    if test_fraction > 0 and n > 1:
        n_test = min(max(n_test, 1), n - 1)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5EED]))
    test = set(rng.permutation(n)[:n_test].tolist())
    return [v for i, v in enumerate(names) if i not in test], [
        v for i, v in enumerate(names) if i in test
    ]


def write_dataset(
    out_dir: str | os.PathLike,
    num: int,
    size: tuple[int, int] = (512, 256),
    seed: int = 0,
    workers: int | None = None,
    progress: bool = True,
    test_fraction: float = 0.2,
    generator: int = 1,
) -> Path:
    """Generate ``num`` synthetic water scenes into ``out_dir`` (DESIGN.md §4 layout).

    Args:
        out_dir: output folder; created if missing. A non-empty folder must be a previous
            synth output (it is then replaced), else :class:`UserError`.
        num: number of scenes (> 0).
        size: ``(width, height)`` in pixels, each >= ``MIN_SIZE``.
        seed: dataset seed; scene ``i`` uses ``scene_seed(seed, i)``.
        workers: processes (default ``os.cpu_count()``); the output does not depend on it.
            They are started with ``spawn``, so a script calling this with ``workers > 1``
            needs the usual ``if __name__ == "__main__":`` guard.
        progress: show a tqdm progress bar.
        test_fraction: share of scenes listed in ``splits/test.txt``.
        generator: generator version (``GENERATOR_VERSIONS``; 1 = the scenes of every
            figure up to December 2026, 2 = more varied content); written to the marker.

    Returns:
        The output folder as a :class:`Path`.
    """
    width, height = _check_args(num, size, test_fraction, workers)
    if generator not in GENERATOR_VERSIONS:
        raise UserError(f"generator version must be one of {GENERATOR_VERSIONS}, got {generator!r}")
    out = Path(out_dir)
    _prepare(out)
    io.write_json(
        out / MARKER,
        {
            "generator": GENERATOR,
            "generator_version": int(generator),
            "complete": False,
            "num": int(num),
            "size": [width, height],
            "seed": int(seed),
        },
    )
    workers = min(int(workers or os.cpu_count() or 1), int(num))
    jobs = [(str(out), i, int(seed), width, height, int(generator)) for i in range(int(num))]
    cameras: dict[str, dict] = {}
    bar = None
    pool = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(num), desc="synth", unit="img")
    try:
        if workers == 1:
            results = map(_write_scene, jobs)
        else:
            _warm_kernels()
            pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker)
            results = pool.imap_unordered(_write_scene, jobs, chunksize=1)
        for index, entry in results:
            cameras[scene_name(index)] = entry
            if bar is not None:
                bar.update(1)
        if pool is not None:
            pool.close()
            pool.join()
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    finally:
        if bar is not None:
            bar.close()
    names = [scene_name(i) for i in range(int(num))]
    train, test = split_names(names, test_fraction, seed)
    io.write_json(out / "cameras.json", {k: cameras[k] for k in names})
    for split, items in (("train", train), ("test", test)):
        with io.atomic_path(out / "splits" / f"{split}.txt") as tmp:
            tmp.write_text("".join(f"{v}\n" for v in items), encoding="utf-8")
    io.write_json(
        out / MARKER,
        {
            "generator": GENERATOR,
            "generator_version": int(generator),
            "complete": True,
            "num": int(num),
            "size": [width, height],
            "seed": int(seed),
            "test_fraction": float(test_fraction),
        },
    )
    return out
