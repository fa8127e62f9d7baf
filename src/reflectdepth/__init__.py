"""reflectdepth: self-supervised monocular depth on water scenes via the specular reflection.

The reflection in a water surface is an image taken by a *virtual* camera, the mirror image
of the real one across the water plane. Warping the (vertically flipped) reflection through
a predicted depth map and the mirror pose must reproduce the real pixels; that photometric
error trains a depth network without any depth labels, and the plane between the two camera
centres gives the depth of the water itself.

Modules (lower layers never import higher ones):
``geometry`` → ``losses`` / ``metrics`` → ``networks`` → ``data`` → ``training`` →
``predictor`` / ``outputs`` (inference; ``pipeline`` re-exports them) → ``cli``.
"""

__version__ = "0.1.0"

#: Scene seed of ``reflectdepth demo``. The shipped model is trained on seed 0 (``make weights``)
#: and datasets of different seeds share no scenes, so the demo scores it on unseen scenes.
DEMO_SEED = 2026
