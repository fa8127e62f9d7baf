"""The hysteresis water mask (:mod:`reflectdepth.water_mask`)."""

import numpy as np
import pytest

from reflectdepth.water_mask import water_mask


def test_hysteresis_grows_only_into_uncertain_pixels_that_touch_confident_water():
    prob = np.zeros((6, 8), np.float32)
    prob[4:, :] = 0.9  # confident water
    prob[3, :4] = 0.3  # uncertain, touching it
    prob[2, 4] = 0.3  # uncertain, touching that row only at a corner (8-neighbours)
    prob[0, 6:] = 0.4  # uncertain, isolated
    plain = water_mask(prob, 0.5)
    np.testing.assert_array_equal(plain, prob >= 0.5)
    grown = water_mask(prob, 0.5, 0.25)
    assert grown[4:].all() and grown[3, :4].all() and grown[2, 4]
    assert not grown[0].any() and not grown[3, 4:].any()
    assert (grown >= plain).all()
    np.testing.assert_array_equal(water_mask(prob, 0.5, 0.35), prob >= 0.5)  # 0.3 < low
    assert not water_mask(np.full((4, 4), 0.4), 0.5, 0.1).any()  # no seed, nothing grows


def test_the_probability_must_be_one_map():
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        water_mask(np.zeros((2, 2, 2)), 0.5, 0.2)
