"""Files in, files out for ``predict``: image discovery in folders, user masks, and
:func:`save_prediction`, which writes the chosen outputs of one image or none of them;
:func:`predict_files` runs a :class:`~reflectdepth.predictor.Predictor` over many files,
reading the next photo and writing the last one's files in worker threads while the
predictor runs (two photos at a time where it can, :mod:`reflectdepth.inflight`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import shutil
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from reflectdepth import io
from reflectdepth.errors import UserError
from reflectdepth.inflight import in_order, parallel_calls
from reflectdepth.intrinsics import IntrinsicsSpec, resolve_intrinsics
from reflectdepth.predict_inputs import check_size
from reflectdepth.prediction import Prediction

if TYPE_CHECKING:
    from reflectdepth.predictor import Predictor

PathLike = str | os.PathLike


def find_images(inputs: Sequence[PathLike]) -> list[Path]:
    """Image files named by ``inputs`` (files, or folders whose image files are taken, sorted).

    Raises :class:`UserError` for a missing path, a folder without images, or two inputs
    whose outputs would collide (same file name stem).
    """
    files: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            found = sorted(
                p
                for p in path.iterdir()
                if p.is_file()
                and not p.name.startswith(".")
                and p.suffix.lower() in io.IMAGE_SUFFIXES
            )
            if not found:
                raise UserError(
                    f"{path}: no images in this folder ({', '.join(io.IMAGE_SUFFIXES)})"
                )
            files.extend(found)
        elif path.is_file():
            files.append(path)
        elif path.exists():
            raise UserError(f"{path}: not a file or folder")
        else:
            raise UserError(f"{path}: file not found")
    if not files:
        raise UserError("no input images")
    seen: dict[str, Path] = {}
    for f in files:
        if f.stem in seen and seen[f.stem] != f:
            raise UserError(f"{f} and {seen[f.stem]} would write the same outputs ({f.stem}_*)")
        seen[f.stem] = f
    return list(dict.fromkeys(files))


OUTPUT_SUFFIXES = {
    "depth_npy": "_depth.npy",
    "depth_png": "_depth.png",
    "mask_png": "_mask.png",
    "ply": ".ply",
    "json": ".json",
    "figure": "_figure.png",
}


OUTPUT_NAMES = {
    "depth": "depth_npy",
    "png": "depth_png",
    "mask": "mask_png",
    "ply": "ply",
    "json": "json",
    "figure": "figure",
}
"""``--outputs`` names → keys of :data:`OUTPUT_SUFFIXES`."""
DEFAULT_OUTPUTS = tuple(OUTPUT_NAMES)
"""What ``predict`` writes unless ``--outputs`` says otherwise: everything."""
PNG_LEVEL = 1
"""zlib level of ``predict``'s PNGs (lossless at any level): level 1 encodes the figure of a
512x256 photo about 3x faster than Pillow's default 6 (58 against 173 ms here) for somewhat
larger files."""


def parse_outputs(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """``--outputs`` (``"depth,png"``, a list of names, ``"all"`` or ``None`` = all) → the
    :data:`OUTPUT_NAMES` keys in their canonical order; :class:`UserError` for an unknown or
    empty choice."""
    if text is None:
        return DEFAULT_OUTPUTS
    items = text.split(",") if isinstance(text, str) else list(text)
    names = {item.strip().lower() for item in items if item.strip()}
    if names == {"all"}:
        return DEFAULT_OUTPUTS
    unknown = sorted(names - set(OUTPUT_NAMES))
    if unknown or not names:
        raise UserError(
            f"--outputs: {'unknown ' + ', '.join(unknown) if unknown else 'nothing chosen'}; "
            f"choose from {','.join(OUTPUT_NAMES)} (or all)"
        )
    return tuple(name for name in OUTPUT_NAMES if name in names)


def output_paths(
    out_dir: PathLike, name: str, outputs: Sequence[str] | None = None
) -> dict[str, Path]:
    """The files :func:`save_prediction` writes for image ``name`` in ``out_dir`` (keys of
    :data:`OUTPUT_SUFFIXES`; ``outputs``: :data:`OUTPUT_NAMES` keys, ``None`` = all)."""
    keys = [OUTPUT_NAMES[o] for o in parse_outputs(outputs)]
    return {key: Path(out_dir) / f"{name}{OUTPUT_SUFFIXES[key]}" for key in keys}


def save_prediction(
    out_dir: PathLike,
    name: str,
    image: np.ndarray,
    pred: Prediction,
    meta: Mapping[str, Any] | None = None,
    ply_stride: int = 1,
    gt_depth: np.ndarray | None = None,
    outputs: Sequence[str] | None = None,
) -> dict[str, Path]:
    """Write the outputs of one image, all of them or none.

    ``outputs`` picks which (:data:`OUTPUT_NAMES` keys: ``depth``, ``png``, ``mask``,
    ``ply``, ``json``, ``figure``; ``None`` = all). Files (see :func:`output_paths`):
    ``NAME_depth.npy`` (float32 ``H×W``, ``pred.unit``), ``NAME_depth.png`` (colourised
    depth at the input resolution with a colour bar), ``NAME_mask.png`` (0/255),
    ``NAME.ply`` (binary coloured point cloud), ``NAME.json`` (:meth:`Prediction.to_json`
    + ``meta`` + the names of the files written), ``NAME_figure.png`` (image | mask |
    depth, + GT depth when given). All are written into a hidden staging folder inside
    ``out_dir`` and moved into place only when every file is complete; on any
    error the staging folder is removed and nothing is left behind.
    """
    from reflectdepth import pointcloud, viz

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise UserError(f"{out_dir}: output folder does not exist")
    final = output_paths(out_dir, name, outputs)
    stage = out_dir / f".{name}.partial-{uuid.uuid4().hex[:8]}"
    stage.mkdir()
    try:
        staged = output_paths(stage, name, outputs)
        if "depth_npy" in staged:
            io.write_npy(staged["depth_npy"], pred.depth.astype(np.float32))
        if "depth_png" in staged:
            viz.save_depth_colorbar_png(
                staged["depth_png"], pred.depth, unit_label(pred), compress_level=PNG_LEVEL
            )
        if "mask_png" in staged:
            io.write_mask_png(staged["mask_png"], pred.mask, PNG_LEVEL)
        if "ply" in staged:
            pointcloud.save_point_cloud(
                staged["ply"], pred.depth, pred.K, image, stride=ply_stride, mask=pred.mask
            )
        if "json" in staged:
            record = {**pred.to_json(), **dict(meta or {})}
            record["outputs"] = {key: path.name for key, path in final.items()}
            io.write_json(staged["json"], record)
        if "figure" in staged:
            viz.save_side_by_side(
                staged["figure"], image, pred.mask, pred.depth, unit=unit_label(pred),
                gt_depth=gt_depth, compress_level=PNG_LEVEL,
            )  # fmt: skip
        for key, path in staged.items():
            os.replace(path, final[key])
    except BaseException:
        for path in final.values():  # a failure half-way through the renames
            if path.exists() and not (stage / path.name).exists():
                with contextlib.suppress(OSError):
                    path.unlink()
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return final


def unit_label(pred: Prediction) -> str:
    """The colour bar's label for ``pred``'s unit: ``"m"``, ``"camera heights"`` or
    ``"relative"``."""
    if pred.unit == "m":
        return "m"
    return "camera heights" if pred.unit_description.startswith("camera heights") else "relative"


def load_mask_for(
    mask: PathLike | None, image_path: PathLike, width: int, height: int
) -> np.ndarray | None:
    """The user's mask for one image: ``mask`` a file (used for every image) or a folder
    (``mask/NAME.*``); :class:`UserError` when it is missing or not ``width × height``."""
    if mask is None:
        return None
    mask = Path(mask)
    if mask.is_dir():
        stem = Path(image_path).stem
        candidates = [mask / f"{stem}{s}" for s in io.MASK_SUFFIXES]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise UserError(f"{mask}: no mask {stem}.png (or {', '.join(io.MASK_SUFFIXES)})")
        mask = found
    arr = io.read_mask(mask)
    if arr.shape != (height, width):
        raise UserError(
            f"{mask}: mask is {arr.shape[1]}x{arr.shape[0]} but the image {image_path} is "
            f"{width}x{height}"
        )
    return arr


def predict_files(
    predictor: Predictor,
    files: Sequence[PathLike],
    out_dir: PathLike,
    *,
    mask: PathLike | None = None,
    camera_height: float | None = None,
    fov: float | None = None,
    intrinsics: IntrinsicsSpec | None = None,
    use_exif: bool = True,
    refine_steps: int = 0,
    refine_lr: float | None = None,
    ply_stride: int = 1,
    progress: bool = False,
    refine_progress: bool = False,
    skip_bad: bool = False,
    on_skip: Callable[[Path, str], None] | None = None,
    meta: Mapping[str, Any] | None = None,
    outputs: Sequence[str] | None = None,
) -> tuple[list[dict[str, Path]], list[tuple[Path, str]]]:
    """Predict every file and write its outputs (:func:`save_prediction`, ``outputs`` picks
    them) into ``out_dir``.

    One worker thread decodes the next photo and another writes the previous photo's files
    while the predictor runs on the current one — on two photos at once where the
    predictor allows it (:mod:`reflectdepth.inflight`: the torch-free one, without
    refinement); results and errors come back in file order, so the outcome equals a
    sequential loop's.

    ``progress`` shows a bar over the files, ``refine_progress`` one over each image's
    refinement steps. ``out_dir`` is created when missing (and removed again when nothing
    could be written into it).

    A bad image (unreadable, too small, mask of the wrong size) raises :class:`UserError`
    — or, with ``skip_bad``, is skipped (``on_skip(path, message)`` is called) and reported
    in the returned failures. Returns ``(outputs per written image, failures)``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: exists and is not a folder")
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[dict[str, Path]] = []
    failures: list[tuple[Path, str]] = []
    try:
        _predict_into(
            predictor, [Path(f) for f in files], out_dir, written, failures, mask=mask,
            camera_height=camera_height, fov=fov, intrinsics=intrinsics, use_exif=use_exif,
            refine_steps=refine_steps, refine_lr=refine_lr, ply_stride=ply_stride,
            progress=progress, refine_progress=refine_progress, skip_bad=skip_bad,
            on_skip=on_skip, meta=meta, outputs=parse_outputs(outputs),
        )  # fmt: skip
    finally:
        if created and not written:  # leave no empty output folder behind
            with contextlib.suppress(OSError):
                out_dir.rmdir()
    return written, failures


def _load_input(
    path: Path,
    mask: PathLike | None,
    fov: float | None,
    intrinsics: IntrinsicsSpec | None,
    use_exif: bool,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, str]:
    """One photo's inputs: ``(image, user mask or None, K, K's source)``."""
    image = io.read_image(path)
    height, width = image.shape[:2]
    check_size(width, height, str(path))
    user_mask = load_mask_for(mask, path, width, height)
    K, k_source = resolve_intrinsics(path, width, height, fov, intrinsics, use_exif)
    return image, user_mask, K, k_source


def _read_ahead(
    reader: concurrent.futures.Executor, paths: Sequence[Path], load: Callable[[Path], Any]
) -> Iterator[tuple[Path, concurrent.futures.Future]]:
    """``(path, future of load(path))`` in order, the next photo's load always submitted
    before the current one is handed out (decoding overlaps the predictions)."""
    ahead = reader.submit(load, paths[0]) if paths else None
    for i, path in enumerate(paths):
        current = ahead
        ahead = reader.submit(load, paths[i + 1]) if i + 1 < len(paths) else None
        yield path, current


def _predict_into(
    predictor: Predictor,
    paths: list[Path],
    out_dir: Path,
    written: list[dict[str, Path]],
    failures: list[tuple[Path, str]],
    *,
    mask: PathLike | None,
    camera_height: float | None,
    fov: float | None,
    intrinsics: IntrinsicsSpec | None,
    use_exif: bool,
    refine_steps: int,
    refine_lr: float | None,
    ply_stride: int,
    progress: bool,
    refine_progress: bool,
    skip_bad: bool,
    on_skip: Callable[[Path, str], None] | None,
    meta: Mapping[str, Any] | None,
    outputs: Sequence[str],
) -> None:
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), desc="predict", unit="image")
    calls = parallel_calls(predictor, refine_steps)

    def run(item: tuple[Path, concurrent.futures.Future]) -> tuple[np.ndarray, str, Prediction]:
        image, user_mask, K, k_source = item[1].result()
        pred = predictor.predict(
            image, K=K, mask=user_mask, camera_height=camera_height,
            refine_steps=refine_steps, refine_lr=refine_lr, progress=refine_progress,
        )  # fmt: skip
        return image, k_source, pred

    pool = concurrent.futures.ThreadPoolExecutor
    with (
        pool(1, "reflectdepth-read") as reader,
        pool(calls, "reflectdepth-predict") as predicting,
        pool(1, "reflectdepth-write") as writer,
    ):
        loads = _read_ahead(
            reader, paths, lambda path: _load_input(path, mask, fov, intrinsics, use_exif)
        )
        pending: concurrent.futures.Future | None = None
        for (path, _), result in in_order(predicting, run, loads, calls):
            try:
                image, k_source, pred = result.result()
            except UserError as exc:
                if not skip_bad:
                    raise
                failures.append((path, str(exc)))
                if on_skip is not None:
                    on_skip(path, str(exc))
                continue
            finally:
                if bar is not None:
                    bar.update(1)
            record = {
                "image": str(path),
                "intrinsics_source": k_source,
                "model": predictor.describe(),
                **dict(meta or {}),
            }
            if pending is not None:
                written.append(pending.result())
            pending = writer.submit(
                save_prediction, out_dir, path.stem, image, pred, record, ply_stride,
                outputs=outputs,
            )  # fmt: skip
        if pending is not None:
            written.append(pending.result())
    if bar is not None:
        bar.close()
