"""The shipped default model (``make weights``): present, small, and better than a constant.

The scenes come from the demo's seed, which the model never saw (it was trained on seed 0).
"""

import pytest
import torch

from reflectdepth import DEMO_SEED, pipeline
from reflectdepth.data.synth import write_dataset
from reflectdepth.evaluation import ConstantDepthPredictor, evaluate


@pytest.fixture(scope="module")
def unseen_scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("unseen")
    write_dataset(out, 6, size=(256, 128), seed=DEMO_SEED, workers=1, progress=False)
    return out


def test_shipped_model_is_in_the_package_and_small():
    path = pipeline.default_weights_path()
    assert path.is_file(), f"{path} missing: run `make weights`"
    total = path.stat().st_size + path.with_suffix(".json").stat().st_size
    assert total < 30 * 2**20  # 30 MiB


def test_shipped_model_beats_a_constant_depth_on_unseen_scenes(unseen_scenes):
    torch.set_num_threads(1)
    predictor = pipeline.Predictor.from_weights()
    assert {"segmentation", "depth", "pose"} <= set(predictor.describe()["networks"])
    model = evaluate(predictor, unseen_scenes, split=None)
    constant = evaluate(ConstantDepthPredictor(), unseen_scenes, split=None)
    assert model["entire"]["abs_rel"] < 0.6 * constant["entire"]["abs_rel"]
    assert model["non_reflective"]["abs_rel"] < constant["non_reflective"]["abs_rel"]
    assert model["segmentation"]["precision"] > 0.9 and model["segmentation"]["recall"] > 0.9
