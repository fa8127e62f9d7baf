"""Test-time flip averaging of the depth net (``tta="flip"``, findings section 20)."""

import numpy as np
import pytest
from helpers import bundle_with_predict

from reflectdepth.data.synth import render_scene
from reflectdepth.errors import UserError
from reflectdepth.predictor import Predictor

PAPER = {"plane": "network", "level": "network", "fuse": "none"}


def _network_depth(predictor, rgb, K, mask):
    return predictor.predict(rgb, K=K, mask=mask).network_depth


def test_flip_averaging_is_the_mean_of_the_two_views_and_left_right_equivariant(tiny_model):
    scene = render_scene(4, 64, 32)  # the network's own size: no resizing between the steps
    flipped_rgb = np.ascontiguousarray(scene.rgb[:, ::-1])
    flipped_mask = np.ascontiguousarray(scene.mask[:, ::-1])
    plain = Predictor.from_weights(tiny_model, tta="none", **PAPER)
    flip = Predictor.from_weights(tiny_model, tta="flip", **PAPER)
    assert (plain.describe()["tta"], flip.describe()["tta"]) == ("none", "flip")
    once = _network_depth(plain, scene.rgb, scene.K, scene.mask)
    mirrored = _network_depth(plain, flipped_rgb, scene.K, flipped_mask)[:, ::-1]
    assert np.abs(once - mirrored).max() > 1e-3 * once.mean()  # a net that is not symmetric
    averaged = _network_depth(flip, scene.rgb, scene.K, scene.mask)
    np.testing.assert_allclose(averaged, 0.5 * (once + mirrored), rtol=1e-5)
    of_flipped = _network_depth(flip, flipped_rgb, scene.K, flipped_mask)
    np.testing.assert_allclose(of_flipped[:, ::-1], averaged, rtol=1e-6)


def test_bundles_default_to_flip_unless_they_say_otherwise(tiny_model, tmp_path):
    assert Predictor.from_weights(tiny_model).tta == "flip"
    bundle = bundle_with_predict(tiny_model, tmp_path / "none.safetensors", {"tta": "none"})
    assert Predictor.from_weights(bundle).tta == "none"
    assert Predictor.from_weights(bundle, tta="flip").tta == "flip"
    with pytest.raises(UserError, match="tta must be one of none, flip"):
        Predictor.from_weights(tiny_model, tta="rotate")
