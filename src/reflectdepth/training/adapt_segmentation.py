"""Self-training the segmentation network on the user's photos (findings §27-§28).

After its BatchNorm statistics are taken from the photos (AdaBN,
:mod:`reflectdepth.training.adapt_batchnorm`), the segmentation network (the *teacher*)
labels each photo where it is confident: its left-right flip-averaged water probability
``>= hi`` is water, ``<= lo`` dry, the rest is left out. A copy (the *student*, its
BatchNorm statistics frozen at the photos') is trained on those labels with masked binary
cross-entropy, its input photometrically augmented (:func:`~reflectdepth.data.augment.
photometric_augment`) and flipped. Half of every batch is labelled scenes of our own
generator (:func:`synthetic_source`, all pixels weighted), so that the student keeps what
it knew while it learns the user's reflections from its confident pixels.

On another renderer's photos the student calls water most of the missed water that the
reflection's own SIFT matches find (the held-out photos' filled pixels: 2.4 % -> 88 %); in
its own domain, with ``lr`` 3e-5, it costs 0.03 points of F1 (findings §28, the rule that
chose the recipe). ``adapt`` runs it after AdaBN and before it prepares the photos
(``AdaptConfig.seg_self_train_steps``), so that the masks the depth learns from and the
bundle's segmentation are the student's.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth.data.augment import photometric_augment

#: Seed of the generator's scenes that :func:`synthetic_source` renders: one that none of
#: our labelled sets uses (the synthetic test split is seed 0's), so that they stay unseen.
SOURCE_SEED = 1000


def pseudo_labels(
    net: torch.nn.Module, images: torch.Tensor, lo: float, hi: float, chunk: int = 16
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(target, weight, prob)``, each ``(N, 1, H, W)`` float, from ``net``'s flip-averaged
    water probability ``prob`` on ``images`` ``(N, 3, H, W)`` in [0, 1]: target 1 where
    ``prob >= hi``, weight 1 where ``prob >= hi`` or ``prob <= lo`` (confident), else 0."""
    with torch.no_grad():
        probs = []
        for i in range(0, len(images), chunk):
            x = images[i : i + chunk]
            probs.append(0.5 * (net(x).prob + net(x.flip(-1)).prob.flip(-1)))
        prob = torch.cat(probs)
    confident = (prob >= hi) | (prob <= lo)
    return (prob >= hi).float(), confident.float(), prob


def synthetic_source(
    num: int,
    network_size: tuple[int, int],
    seed: int = SOURCE_SEED,
    generator: int = 1,
    progress: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``num`` labelled scenes of our generator rendered at ``network_size`` = (W, H): images
    ``(num, 3, H, W)`` float in [0, 1] (8-bit, as ``synth`` writes them) and their water
    masks ``(num, 1, H, W)`` float. The same arguments give the same scenes."""
    from reflectdepth.data.synth.generate import render_scene, scene_seed

    w, h = network_size
    images, masks = [], []
    indices = range(num)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="labelled scenes (our generator)", unit="scene")
    for i in indices:
        scene = render_scene(scene_seed(seed, i), w, h, generator=generator)  # rgb: uint8
        images.append(torch.from_numpy(scene.rgb).permute(2, 0, 1).float() / 255.0)
        masks.append(torch.from_numpy(np.asarray(scene.mask, dtype=np.float32))[None])
    return torch.stack(images), torch.stack(masks)


def self_train(
    net: torch.nn.Module,
    images: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    steps: int,
    batch: int = 8,
    lr: float = 3e-5,
    seed: int = 0,
    source: tuple[torch.Tensor, torch.Tensor] | None = None,
    anchor: float = 0.0,
    teacher: torch.Tensor | None = None,
    on_step: Callable[[int], None] | None = None,
) -> torch.nn.Module:
    """The student: a copy of ``net`` (BatchNorm frozen) trained ``steps`` steps of ``batch``
    on ``images`` ``(N, 3, H, W)`` with ``target`` / ``weight`` ``(N, 1, H, W)``
    (:func:`pseudo_labels`), Adam at ``lr``. With ``source`` = (images ``(M, 3, H, W)``, GT
    water ``(M, 1, H, W)`` float) at the same size, half of each batch is source photos, all
    pixels weighted 1. With ``anchor`` > 0 and ``teacher`` = the teacher's probability on
    ``images`` ``(N, 1, H, W)``, every pixel of ``images`` also pulls the student towards it
    (soft binary cross-entropy, ``anchor`` times its mean). ``on_step(i)`` after each step.
    Returns the student in eval mode; ``net`` is unchanged."""
    student = copy.deepcopy(net).eval()  # BatchNorm frozen: its statistics are the folder's
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    own = batch if source is None else batch - batch // 2
    for step in range(steps):
        idx = torch.randint(len(images), (own,), generator=gen)
        x = torch.stack([photometric_augment(images[i]) for i in idx])
        t, w = target[idx], weight[idx]
        soft = teacher[idx] if anchor > 0 and teacher is not None else None
        if source is not None:
            src = torch.randint(len(source[0]), (batch - own,), generator=gen)
            x = torch.cat([x, torch.stack([photometric_augment(source[0][i]) for i in src])])
            t = torch.cat([t, source[1][src]])
            w = torch.cat([w, torch.ones_like(source[1][src])])
        flip = torch.rand(batch, generator=gen) < 0.5
        x[flip], t[flip], w[flip] = x[flip].flip(-1), t[flip].flip(-1), w[flip].flip(-1)
        logits = student(x).logits
        loss = (F.binary_cross_entropy_with_logits(logits, t, reduction="none") * w).sum()
        loss = loss / w.sum().clamp_min(1.0)
        if soft is not None:
            soft = torch.where(flip[:own, None, None, None], soft.flip(-1), soft)
            loss = loss + anchor * F.binary_cross_entropy_with_logits(logits[:own], soft)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if on_step is not None:
            on_step(step)
    return student.eval()


def adapt_segmentation(
    net: torch.nn.Module,
    batches: list[torch.Tensor],
    network_size: tuple[int, int],
    steps: int,
    lr: float,
    source_scenes: int,
    cache: Path,
    progress: bool = False,
    lo: float = 0.2,
    hi: float = 0.8,
) -> int:
    """Self-train ``net`` in place on the photos of ``batches`` (float ``(B, 3, H, W)`` network
    inputs at ``network_size`` = (W, H), e.g. :func:`~reflectdepth.training.adapt_batchnorm.
    folder_batches`'; :func:`pseudo_labels` from ``net`` itself, :func:`self_train` with
    ``source_scenes`` of :func:`synthetic_source`). The student's state is written to
    ``cache`` (safetensors); where ``cache`` exists it is loaded instead (``adapt
    --resume``). Returns the photos learned from (0: none, ``net`` unchanged)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    if cache.is_file():
        with safe_open(str(cache), framework="pt") as f:  # one read: metadata and state
            photos = int((f.metadata() or {}).get("photos", 0))
            net.load_state_dict({k: f.get_tensor(k) for k in f.keys()})
        net.eval()
        return photos
    if not batches:
        return 0
    images = torch.cat(batches)
    net.eval()
    target, weight, _ = pseudo_labels(net, images, lo, hi)
    source = synthetic_source(source_scenes, network_size, progress=progress)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc="segmentation self-training", unit="step")
    on_step = (lambda _: bar.update(1)) if bar is not None else None
    student = self_train(net, images, target, weight, steps, lr=lr, source=source, on_step=on_step)
    if bar is not None:
        bar.close()
    net.load_state_dict(student.state_dict())
    net.eval()
    state = {k: v.detach().contiguous() for k, v in net.state_dict().items()}
    cache.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(cache), metadata={"photos": str(len(images)), "steps": str(steps)})
    return int(len(images))


__all__ = ["SOURCE_SEED", "adapt_segmentation", "pseudo_labels", "self_train", "synthetic_source"]
