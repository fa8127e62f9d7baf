"""Photometric augmentation of training images (the network's input only, never the loss's).

The shipped model learns from one renderer; photos and other renderers differ in exposure,
white balance, tone curve, colourfulness, sharpness, sensor noise and compression. Each
augmented sample draws, from torch's generator (so DataLoader workers and seeds behave as
for the crops):

* brightness × U[0.7, 1.3], contrast × U[0.7, 1.3], saturation × U[0.6, 1.4], hue
  ± 0.05 turns (Monodepth2-style colour jitter, a little stronger);
* a tone curve ``x^γ`` with ``γ = e^{U[ln 0.7, ln 1.4]}`` and per-channel white-balance gains
  U[0.9, 1.1];
* with probability 0.3 each: a Gaussian blur (σ U[0.3, 1.2] px), Gaussian noise
  (σ U[0.005, 0.02]), JPEG re-compression (quality 40–95).

The transform is global in the image, so the real view and its reflection change alike.
The datasets put the result beside the clean image as ``"image_aug"``; the training systems
feed ``image_aug`` to the networks and keep ``image`` for the photometric loss and the
warp (as Monodepth2 does), since the loss compares the photo with itself.
"""

from __future__ import annotations

import math

import torch
import torchvision.transforms.v2.functional as TF
from torchvision.io import decode_jpeg, encode_jpeg

#: Probability of each of the optional degradations (blur, noise, JPEG).
DEGRADATION_P = 0.3


def _uniform(lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand(()))


def photometric_augment(image: torch.Tensor) -> torch.Tensor:
    """One random photometric variant of ``image`` ``(3, H, W)`` float in [0, 1] (module doc).

    Returns a new ``(3, H, W)`` float32 tensor in [0, 1]; geometry is untouched.
    """
    x = image.float().clamp(0.0, 1.0)
    x = TF.adjust_brightness(x, _uniform(0.7, 1.3))
    x = TF.adjust_contrast(x, _uniform(0.7, 1.3))
    x = TF.adjust_saturation(x, _uniform(0.6, 1.4))
    x = TF.adjust_hue(x, _uniform(-0.05, 0.05))
    gamma = math.exp(_uniform(math.log(0.7), math.log(1.4)))
    gains = 0.9 + 0.2 * torch.rand(3, 1, 1)
    x = (x.clamp(0.0, 1.0) ** gamma * gains).clamp(0.0, 1.0)
    if float(torch.rand(())) < DEGRADATION_P:
        sigma = _uniform(0.3, 1.2)
        x = TF.gaussian_blur(x, kernel_size=2 * math.ceil(3 * sigma) + 1, sigma=sigma)
    if float(torch.rand(())) < DEGRADATION_P:
        x = (x + _uniform(0.005, 0.02) * torch.randn_like(x)).clamp(0.0, 1.0)
    if float(torch.rand(())) < DEGRADATION_P:
        quality = int(torch.randint(40, 96, ()))
        data = encode_jpeg((x * 255.0).round().to(torch.uint8), quality=quality)
        x = decode_jpeg(data).float() / 255.0
    return x.contiguous()
