"""Does randomising the water's appearance in training make the segmentation transfer to
scenes it has not seen? A simulation on our own scenes (findings §22).

On photos we did not make the shipped segmentation misses water whose reflection is clear
(canals mirroring their facades, lakes mirroring trees: `dev/`'s recall 94.7 %, findings
§14 and §20). In our renderer a reflection is Fresnel-weighted over a dark body colour, so
a network can learn "dim and low-contrast = water". The augmentation here breaks that cue:
with probability ``p`` a training image's water pixels get their deviation from the
water's dark level (each channel's 5th percentile over the water) scaled by a log-uniform
gain in [0.7, 2.5] — duller or clearer water, the land untouched (after the usual
photometric augmentation, on the network's input only; the GT mask says where the water
is).

The simulation: the session-9 segmentation (trained on generator 1 only) is fine-tuned on
generator-1 training scenes with and without the augmentation (the same steps, seed, data
order and learning rates), then scored on generator-2 scenes, whose canals, taller towns and
bridges it has never seen, and on the generator-1 test split it was trained for:

    python research/water_appearance.py --weights /tmp/s18/v1/model.safetensors \\
        --train /tmp/synth0 --data /tmp/sel_v2 /tmp/pl_v2b /tmp/conf_v2 \\
        --in-domain /tmp/synth0 --steps 460 --variants 0 0.5

Prints pooled precision / recall / F1 (%) per set (``evaluate``'s pooling, threshold 0.5,
the net at 256x128 and its probability up-sampled as the Predictor does).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

GAIN_RANGE = (0.7, 2.5)
SIZE = (256, 128)


def vary_water(image: torch.Tensor, mask: torch.Tensor, gain: float) -> torch.Tensor:
    """``image`` (3, H, W) with its water (``mask`` (1, H, W) > 0.5) pulled ``gain`` times
    away from (or towards) the water's dark level, each channel's 5th percentile there."""
    water = mask[0] > 0.5
    if int(water.sum()) < 16:
        return image
    values = image[:, water]
    base = torch.quantile(values, 0.05, dim=1, keepdim=True)
    out = image.clone()
    out[:, water] = (base + gain * (values - base)).clamp(0.0, 1.0)
    return out


def fine_tune(net, train: str, steps: int, p: float, seed: int, lr: float = 3e-4):
    """A copy of ``net`` trained ``steps`` Dice steps (batch 8, the lr a tenth for the second
    half, as ``configs/seg_cpu_finetune.yaml``'s two epochs) with the augmentation at
    probability ``p``."""
    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.losses import dice_loss

    torch.manual_seed(seed)
    ds = WaterSceneDataset(train, split="train", size=SIZE, hflip=0.5, photometric=0.8)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=8, shuffle=True, num_workers=1, drop_last=True,
        generator=torch.Generator().manual_seed(seed), persistent_workers=True,
    )  # fmt: skip
    student = copy.deepcopy(net).train()
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    step = 0
    while step < steps:
        for batch in loader:
            if step == steps // 2:
                for group in opt.param_groups:
                    group["lr"] = lr * 0.1
            x, m = batch["image_aug"], batch["mask"].float()
            draws = rng.random(len(x))
            gains = np.exp(rng.uniform(*np.log(GAIN_RANGE), len(x)))
            if p > 0:
                x = torch.stack(
                    [vary_water(x[i], m[i], float(g)) if d < p else x[i]
                     for i, (d, g) in enumerate(zip(draws, gains, strict=True))]
                )  # fmt: skip
            loss = dice_loss(student(x).prob, m)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if step >= steps:
                break
    return student.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--train", required=True, help="labelled training set (its train split)")
    ap.add_argument("--data", nargs="+", required=True, help="labelled sets of unseen content")
    ap.add_argument("--in-domain", help="a set whose test split the model was trained for")
    ap.add_argument("--steps", type=int, default=460)
    ap.add_argument("--variants", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from adapt_batchnorm import probabilities
    from mask_hysteresis import pooled

    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.predictor import Predictor

    torch.set_num_threads(2)
    predictor = Predictor.from_weights(args.weights, runtime="torch")
    sets = {}
    named = [(d, None) for d in args.data] + ([(args.in_domain, "test")] if args.in_domain else [])
    for data, split in named:
        ds = WaterSceneDataset(data, split=split)
        images = torch.stack([ds[i]["image"] for i in range(len(ds))])
        gt = torch.stack([ds[i]["mask"][0] for i in range(len(ds))]).numpy() > 0.5
        sets[f"{Path(data).name}{':' + split if split else ''}"] = (images, gt)

    def score(net, label):
        rows = []
        for images, gt in sets.values():
            prob = probabilities(net, images, SIZE)[:, 0].numpy()
            rows.append(pooled(prob >= predictor.threshold, gt))
        unseen = rows[: len(args.data)]
        means = [float(np.mean([r[k] for r in unseen])) for k in (1, 2)]
        cells = " | ".join("{:.2f} / {:.2f} / {:.2f}".format(*r) for r in rows)
        print(f"| {label} | {cells} | {means[0]:.2f} / {means[1]:.2f} |", flush=True)

    print("| segmentation net | " + " | ".join(f"{k} P / R / F1 %" for k in sets)
          + " | unseen mean R / F1 |")  # fmt: skip
    print("|---|" + "---|" * (len(sets) + 1))
    net = predictor.seg_net.eval()
    score(net, "initial")
    for p in args.variants:
        t0 = time.time()
        tuned = fine_tune(net, args.train, args.steps, p, args.seed)
        score(tuned, f"fine-tuned {args.steps} steps, water appearance p = {p:g} "
                     f"({time.time() - t0:.0f} s)")  # fmt: skip


if __name__ == "__main__":
    main()
