"""Does self-training the segmentation net on unlabeled photos help, after its BatchNorm
statistics are taken from them? A simulation on our own scenes (findings section 20 (d)).

``adapt`` re-estimates the segmentation net's BatchNorm statistics on the user's photos
(AdaBN, findings section 17). Self-training goes one step further: the recalibrated net (the
*teacher*) labels the photos where it is confident (its left-right flip-averaged
probability ``>= --hi`` water, ``<= --lo`` dry, the rest ignored), and a copy (the
*student*, BatchNorm frozen) is trained on those labels with masked binary cross-entropy,
its input photometrically augmented and flipped (``reflectdepth.data.augment``).

The shift is simulated with a model that has not seen the folder's kind of scene (e.g. the
session-9 prior, trained on generator 1 only, adapted to generator-2 photos with canals):

    python research/seg_self_training.py --weights /tmp/s18/v1/model.safetensors \
        --folder /tmp/pl_v2b --data /tmp/sel_v2 /tmp/conf_v2

Prints the pooled precision / recall / F1 (%) of each labelled set, as ``evaluate`` pools
them at the photo's resolution, for the shipped statistics, AdaBN, and AdaBN + self-training.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from reflectdepth.training.adapt_segmentation import pseudo_labels, self_train  # noqa: E402


def load_source(root: str, size, limit: int = 400):
    """Up to ``limit`` photos of a labelled set's train split (evenly spaced) at the network
    ``size`` (W, H) and their GT water ``(M, 1, h, w)`` float, for :func:`self_train`."""
    from reflectdepth.data.dataset import WaterSceneDataset

    ds = WaterSceneDataset(root, split="train")
    pick = np.linspace(0, len(ds) - 1, min(limit, len(ds))).round().astype(int)
    w, h = size
    images, masks = [], []
    for i in pick:
        sample = ds[int(i)]
        x = F.interpolate(
            sample["image"][None], size=(h, w), mode="bilinear", align_corners=False, antialias=True
        )
        images.append(x[0].clamp(0, 1))
        masks.append(F.interpolate(sample["mask"][None].float(), size=(h, w), mode="nearest")[0])
    return torch.stack(images), torch.stack(masks)


def load_inputs(weights, folder: str, data: list[str]):
    """``(predictor, network size (W, H), the folder's photo paths, {set: (images (N, 3, H, W),
    GT water masks bool (N, H, W))})``: the torch predictor of ``weights`` (on two threads),
    the unlabeled folder and the labelled sets a segmentation study scores."""
    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.predictor import Predictor
    from reflectdepth.training.adapt_data import find_photos

    torch.set_num_threads(2)
    predictor = Predictor.from_weights(weights, runtime="torch")
    size = predictor.network_size or (256, 128)
    paths = [str(p.path) for p in find_photos(folder)]
    sets = {}
    for name in data:
        ds = WaterSceneDataset(name, split=None)
        images = torch.stack([ds[i]["image"] for i in range(len(ds))])
        gt = torch.stack([ds[i]["mask"][0] for i in range(len(ds))]).numpy() > 0.5
        sets[name] = (images, gt)
    return predictor, size, paths, sets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--folder", required=True, help="unlabeled photos (a folder or a set)")
    ap.add_argument("--data", nargs="+", required=True, help="labelled sets to score")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--lo", type=float, default=0.2)
    ap.add_argument("--hi", type=float, default=0.8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--source", default=None, help="a labelled set (its train split): half of every batch"
    )
    ap.add_argument("--anchor", type=float, default=0.0, help="weight of the pull to the teacher")
    args = ap.parse_args()
    from adapt_batchnorm import probabilities
    from mask_hysteresis import pooled

    from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm

    predictor, size, paths, sets = load_inputs(args.weights, args.folder, args.data)

    def score(net, label):
        row = []
        for images, gt in sets.values():
            prob = probabilities(net, images, size)[:, 0].numpy()
            row.append(pooled(prob >= predictor.threshold, gt))
        mean_f1 = float(np.mean([r[2] for r in row]))
        cells = " | ".join("{:.2f} / {:.2f} / {:.2f}".format(*r) for r in row)
        print(f"| {label} | {cells} | **{mean_f1:.2f}** |", flush=True)

    print(f"weights {args.weights or 'shipped'}, folder {args.folder} ({len(paths)} photos)")
    print("| segmentation net | " + " | ".join(f"{Path(d).name} P / R / F1 %" for d in sets)
          + " | mean F1 |")  # fmt: skip
    print("|---|" + "---|" * (len(sets) + 1))
    net = predictor.seg_net.eval()
    score(net, "shipped statistics")
    batches = list(folder_batches(paths, size))  # read once: the statistics and the labels
    recalibrate_batchnorm(net, batches)
    score(net, "AdaBN (adapt's)")
    folder = torch.cat(batches)
    target, weight, prob = pseudo_labels(net, folder, args.lo, args.hi)
    t0 = time.time()
    source = load_source(args.source, size) if args.source else None
    student = self_train(net, folder, target, weight, args.steps, args.batch, args.lr, args.seed,
                         source, args.anchor, prob)  # fmt: skip
    print(f"(self-training: {args.steps} steps in {time.time() - t0:.0f} s; "
          f"{100 * float(weight.mean()):.1f} % of the folder's pixels confident)")  # fmt: skip
    mixed = f", half of each batch from {args.source}" if args.source else ""
    mixed += f", anchor {args.anchor:g}" if args.anchor else ""
    score(student, f"AdaBN + self-training ({args.steps} steps{mixed})")


if __name__ == "__main__":
    main()
