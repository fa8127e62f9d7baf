"""The water mask from the segmentation's probability: a threshold, or hysteresis.

A plain threshold keeps the pixels whose water probability is at least ``high``. Where the
segmentation is unsure (on photos unlike its training scenes the missed water of a dark
canal or a shaded quay sits at 0.2-0.5, findings section 17), *hysteresis* (as in Canny's
edge detector) also keeps the pixels at or above ``low`` that are connected (8-neighbours)
to a pixel at or above ``high``: it only grows the thresholded mask, and only into regions
that touch confident water. Pure NumPy/OpenCV. Not adopted by the predictors (findings section
20 (a)): ``benchmarks/mask_hysteresis.py`` scores it.
"""

from __future__ import annotations

import cv2
import numpy as np


def water_mask(prob: np.ndarray, high: float, low: float | None = None) -> np.ndarray:
    """Water mask ``bool (H, W)`` from the water probability ``prob`` ``(H, W)`` in ``[0, 1]``.

    ``prob >= high``; with ``low`` (``<= high``) also every pixel ``>= low`` in an
    8-connected region of ``prob >= low`` that holds a pixel ``>= high``.
    """
    prob = np.asarray(prob)
    if prob.ndim != 2:
        raise ValueError(f"prob must be (H, W), got shape {prob.shape}")
    seeds = prob >= high
    if low is None or low >= high or not seeds.any():
        return seeds
    count, labels = cv2.connectedComponents((prob >= low).astype(np.uint8), connectivity=8)
    keep = np.zeros(count, dtype=bool)
    keep[labels[seeds]] = True
    keep[0] = False
    return keep[labels]
