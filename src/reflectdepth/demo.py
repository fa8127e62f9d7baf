"""The demo: synthetic scenes → shipped model → figures, depth, point clouds, metric table.

:func:`run_demo` generates ``num`` synthetic water scenes with ground truth
(:func:`reflectdepth.data.synth.write_dataset`) into ``OUT/data``, predicts each one with the
model (the shipped default unless ``weights`` is given) using the scene's intrinsics and known
camera height — so depth is in metres and the figures show prediction and GT on one colour
scale — writes every ``predict`` output into ``OUT/predictions`` and evaluates the model on the
scenes (DESIGN.md §8), writing ``OUT/metrics.json``. It runs on CPU in a few minutes.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from reflectdepth import DEMO_SEED, evaluation, io
from reflectdepth import predictor as predictor_module
from reflectdepth.errors import UserError
from reflectdepth.outputs import save_prediction
from reflectdepth.predictor import Predictor

PathLike = str | os.PathLike
MARKER = "demo.json"


def _prepare_out(out: Path) -> None:
    """Create ``out``; a folder left by an earlier demo (it holds ``demo.json``) is reused,
    any other non-empty folder is refused so the demo never deletes a user's files."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise UserError(f"--out {out}: folder is not empty (and not an earlier demo output)")
        for sub in ("data", "predictions"):
            shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)


def run_demo(
    out: PathLike = "demo_out",
    num: int = 6,
    size: tuple[int, int] = (256, 128),
    weights: PathLike | None = None,
    device: str = "cpu",
    seed: int = DEMO_SEED,
    network_size: tuple[int, int] | None = None,
    progress: bool = False,
    generate: Callable[..., Any] | None = None,
) -> dict[str, Any]:
    """Run the demo into ``out`` (module docstring); returns paths and the evaluation result.

    The model is loaded first, so a missing default model fails before anything is written.
    ``generate`` replaces the scene generator (``write_dataset(out, num, size=, seed=,
    progress=, test_fraction=)``), for tests.
    """
    if num < 1:
        raise UserError(f"--num must be >= 1, got {num}")
    if weights is None and not predictor_module.default_weights_path().is_file():
        return _scenes_only(Path(out), num, size, seed, progress, generate)
    predictor = Predictor.from_weights(weights, device=device, network_size=network_size)
    if generate is None:
        from reflectdepth.data.synth import write_dataset as generate
    from reflectdepth.data.dataset import WaterSceneDataset

    out = Path(out)
    _prepare_out(out)
    data, predictions = out / "data", out / "predictions"
    generate(data, num, size=size, seed=seed, progress=progress, test_fraction=0.0)
    predictions.mkdir(exist_ok=True)
    dataset = WaterSceneDataset(data)
    iterator: Any = range(len(dataset))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="predict", unit="scene")
    written = []
    for index in iterator:
        sample = dataset[index]
        image = evaluation.image_to_uint8(sample["image"])
        height = float(sample["camera_height"])
        known = math.isfinite(height) and height > 0
        pred = predictor.predict(
            image, K=sample["K"].double().numpy(), camera_height=height if known else None
        )
        gt = sample["depth"][0].numpy() if known else None
        record = {"image": str(dataset.records[index].rgb), "model": predictor.describe()}
        written.append(save_prediction(predictions, sample["name"], image, pred, record, 1, gt))
    result = evaluation.evaluate(
        predictor, data, split=None, progress=progress, meta={"command": "reflectdepth demo"}
    )
    metrics = evaluation.write_results(out / "metrics.json", result)
    io.write_json(
        out / MARKER,
        {"num": num, "size": list(size), "seed": seed, "model": predictor.describe()},
    )
    return {
        "data": data,
        "predictions": predictions,
        "metrics": metrics,
        "outputs": written,
        "result": result,
    }


def _scenes_only(
    out: Path,
    num: int,
    size: tuple[int, int],
    seed: int,
    progress: bool,
    generate: Callable[..., Any] | None,
) -> dict[str, Any]:
    """The demo while no default model ships: the scenes and their GT figures only.

    Returns ``{"data", "figures", "model": None}``; the CLI says plainly that no model ran.
    """
    if generate is None:
        from reflectdepth.data.synth import write_dataset as generate
    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.viz import save_side_by_side

    _prepare_out(out)
    data, figures = out / "data", out / "figures"
    generate(data, num, size=size, seed=seed, progress=progress, test_fraction=0.0)
    figures.mkdir(exist_ok=True)
    dataset = WaterSceneDataset(data)
    written = []
    for index in range(len(dataset)):
        sample = dataset[index]
        path = figures / f"{sample['name']}_gt_figure.png"
        save_side_by_side(
            path,
            evaluation.image_to_uint8(sample["image"]),
            sample["mask"][0].numpy() > 0.5,
            sample["depth"][0].numpy(),
            titles=("image", "GT water mask", "GT depth"),
        )
        written.append(path)
    io.write_json(out / MARKER, {"num": num, "size": list(size), "seed": seed, "model": None})
    return {"data": data, "figures": figures, "outputs": written, "model": None}
