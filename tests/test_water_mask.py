"""The hysteresis water mask (:mod:`reflectdepth.water_mask`)."""

import numpy as np
import pytest

from reflectdepth.water_mask import check_low, water_mask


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


def test_low_must_lie_between_zero_and_the_threshold():
    assert check_low(None, 0.5) is None and check_low(0.3, 0.5) == 0.3
    for bad in (-0.1, 0.6):
        with pytest.raises(ValueError, match="mask_low"):
            check_low(bad, 0.5)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        water_mask(np.zeros((2, 2, 2)), 0.5, 0.2)
