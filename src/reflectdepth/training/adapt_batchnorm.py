"""The segmentation network's BatchNorm statistics re-estimated on a folder of photos.

A network trained on our generator's scenes normalises each layer with the feature
statistics of those scenes. On photos from elsewhere the statistics differ and the water
probability drifts (on another renderer's canals the shipped model is unsure of dark water:
it lies at 0.2-0.5, under the 0.5 threshold). Re-estimating the running mean and variance of
every BatchNorm layer on the user's own photos — no labels, no gradient, the weights
unchanged — is the classic remedy ("AdaBN": Li et al., *Revisiting Batch Normalization For
Practical Domain Adaptation*, 2016). ``adapt`` runs it before it prepares the photos, so
that the water masks it learns from, and the bundle it writes, use the recalibrated
network (``AdaptConfig.seg_batchnorm``).

The statistics are the plain average over the photos (``momentum=None``, PyTorch's
:func:`torch.optim.swa_utils.update_bn`), in the order of the file names and in fixed
batches: the result does not depend on the run (``--resume`` recomputes it bit for bit).
A few photos' statistics are worse than none in their own domain, so ``adapt`` takes them
from ``AdaptConfig.seg_batchnorm_min_photos`` (16) usable photos on
(``benchmarks/adapt_batchnorm.py --subsets``, findings §17).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np
import torch

from reflectdepth import io
from reflectdepth.errors import UserError

#: Photos per forward pass while the statistics are gathered.
BATCH_SIZE = 16


def folder_batches(
    paths: Sequence[str],
    network_size: tuple[int, int],
    batch_size: int = BATCH_SIZE,
    progress: bool = False,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Iterator[torch.Tensor]:
    """The photos at ``paths`` as float batches ``(B, 3, H, W)`` in [0, 1] at
    ``network_size`` = (W, H), resized as the Predictor resizes its input (after
    ``transform`` of the uint8 ``(H, W, 3)`` photo, if given). Unreadable photos and photos
    smaller than the network are left out (``prepare_photos`` reports them)."""
    from reflectdepth.training.adapt_data import _image_to_network

    net_w, net_h = network_size
    iterator: Sequence[str] | Iterator[str] = paths
    if progress:
        from tqdm import tqdm

        iterator = tqdm(paths, desc="segmentation statistics", unit="photo")
    batch: list[np.ndarray] = []
    for path in iterator:
        try:
            image = io.read_image(path)
        except UserError:
            continue
        if image.shape[1] < net_w or image.shape[0] < net_h:
            continue
        if transform is not None:
            image = transform(image)
        batch.append(_image_to_network(image, network_size))
        if len(batch) == batch_size:
            yield torch.from_numpy(np.stack(batch)).float() / 255.0
            batch = []
    if batch:
        yield torch.from_numpy(np.stack(batch)).float() / 255.0


def recalibrate_batchnorm(
    net: torch.nn.Module, batches: Iterable[torch.Tensor], min_images: int = 2
) -> int:
    """Replace the running statistics of every BatchNorm layer of ``net`` by their average
    over ``batches`` (float ``(B, 3, H, W)`` network inputs, e.g. :func:`folder_batches`);
    the weights are unchanged and ``net`` is left in eval mode. Returns the images used
    (0: fewer than ``min_images`` (at least 2), ``net`` unchanged).

    A batch of one image is merged into the previous batch: BatchNorm in training mode needs
    more than one value per channel at a U-Net's bottleneck."""
    used = 0

    def merged() -> Iterator[torch.Tensor]:
        nonlocal used
        held = None
        for batch in batches:
            if held is not None and batch.shape[0] == 1:
                batch = torch.cat([held, batch])
            elif held is not None:
                used += int(held.shape[0])
                yield held
            held = batch
        if held is not None and held.shape[0] > 1:
            used += int(held.shape[0])
            yield held

    before = {k: v.clone() for k, v in net.state_dict().items()}
    device = next(net.parameters()).device
    with torch.no_grad():
        torch.optim.swa_utils.update_bn(merged(), net, device=device)
    if used < max(min_images, 2):  # too few to trust (update_bn reset them): put them back
        net.load_state_dict(before)
        used = 0
    net.eval()
    return used


__all__ = ["BATCH_SIZE", "folder_batches", "recalibrate_batchnorm"]
