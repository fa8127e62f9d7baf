"""Does re-estimating the segmentation net's BatchNorm statistics on a photo folder help?

``adapt``'s ``seg_batchnorm`` (:mod:`reflectdepth.training.adapt_batchnorm`) recalibrates the
segmentation network on the user's unlabeled photos. This checks it on our own scenes, whose
labels we may use: a domain shift is simulated by each of ``benchmarks/robustness.py``'s fixed
photometric perturbations (and none), applied both to an unlabeled *folder* (the statistics
are taken there) and to a labelled *test set* of other scenes (scored with ``evaluate``'s
protocol, the folder's statistics in the net):

    python benchmarks/adapt_batchnorm.py --folder /tmp/pl_v2b --data /tmp/sel_v2 --split all

Prints per perturbation the segmentation precision / recall / F1 and the entire, dry and
water AbsRel with the shipped statistics and with the folder's; ``--json`` writes them.

``--subsets 2 4 8 16 32`` asks instead how many photos the statistics need: taken from 3
random subsets of each size of the folder (seed 0; the whole folder once), the segmentation
net alone scored on the unperturbed ``--data`` (precision / recall / F1 of its water at the
photo's resolution, as ``evaluate`` scores them):

    python benchmarks/adapt_batchnorm.py --folder /tmp/pl_v2b --data /tmp/sel_v2 --split all \
        --subsets 2 4 8 16 32
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _seg(segmentation: dict) -> dict[str, float]:
    """Precision, recall and their F1 (fractions) of a ``SegmentationAccumulator`` result."""
    p, r = segmentation["precision"], segmentation["recall"]
    return {"precision": p, "recall": r, "f1": 2 * p * r / max(p + r, 1e-12)}


def _scores(result: dict) -> dict[str, float]:
    return {
        **_seg(result["segmentation"]),
        "entire": result["entire"]["abs_rel"],
        "non_reflective": result["non_reflective"]["abs_rel"],
        "water": result["water"]["abs_rel"],
    }


def probabilities(net, images, size):
    """Water probability ``(N, 1, H, W)`` of ``net`` on ``images`` ``(N, 3, H, W)`` in [0, 1],
    the net run at ``size`` (W, H) and up-sampled bilinearly, as the Predictor does."""
    import torch
    import torch.nn.functional as F

    x = F.interpolate(images, size=size[::-1], mode="bilinear", align_corners=False,
                      antialias=True).clamp(0, 1)  # fmt: skip
    with torch.no_grad():
        prob = torch.cat([net(x[i : i + 16]).prob for i in range(0, len(x), 16)])
    return F.interpolate(prob, size=images.shape[-2:], mode="bilinear", align_corners=False)


def seg_scores(net, images, gt, size) -> tuple[float, float, float]:
    """Precision, recall and F1 (%) of ``net``'s water probability (:func:`probabilities`) on
    ``images`` (N, 3, H, W) against ``gt`` (N, 1, H, W), the network run at ``size`` (W, H);
    pooled over all pixels by ``evaluate``'s ``SegmentationAccumulator``."""
    from reflectdepth.metrics import SegmentationAccumulator

    seg = SegmentationAccumulator()
    seg.update(probabilities(net, images, size), gt)
    found = _seg(seg.compute())
    return 100 * found["precision"], 100 * found["recall"], 100 * found["f1"]


def subsets(args, paths: list[str]) -> None:
    """The ``--subsets`` mode of the module docstring."""
    import copy

    import torch

    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.predictor import Predictor
    from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm

    predictor = Predictor.from_weights(args.weights, runtime="torch")
    net, size = predictor.seg_net, predictor.network_size or (256, 128)
    initial = copy.deepcopy(net.state_dict())
    data = WaterSceneDataset(args.data, split=None if args.split == "all" else args.split)
    images = torch.stack([data[i]["image"] for i in range(len(data))])
    gt = torch.stack([data[i]["mask"] for i in range(len(data))]) > 0.5
    p, r, f = seg_scores(net, images, gt, size)
    print(f"| photos | seg P % | seg R % | seg F1 %, mean (min) |\n|---|---|---|---|\n"
          f"| none (the shipped statistics) | {p:.2f} | {r:.2f} | {f:.2f} |")  # fmt: skip
    rng = np.random.default_rng(0)
    for n in [*args.subsets, len(paths)]:
        scores = []
        for _ in range(3 if n < len(paths) else 1):
            net.load_state_dict(initial)
            chosen = [paths[i] for i in sorted(rng.choice(len(paths), n, replace=False))]
            recalibrate_batchnorm(net, folder_batches(chosen, size))
            scores.append(seg_scores(net, images, gt, size))
        s = np.array(scores)
        print(f"| {n} | {s[:, 0].mean():.2f} | {s[:, 1].mean():.2f} | "
              f"{s[:, 2].mean():.2f} ({s[:, 2].min():.2f}) |", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folder", required=True, help="unlabeled photos (a folder or rgb/ of a set)")
    ap.add_argument("--data", required=True, help="labelled scenes to score (our layout)")
    ap.add_argument("--split", default="test", help="split of --data ('all' = every scene)")
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--perturbations", nargs="*", help="names from robustness.py (default all)")
    ap.add_argument("--subsets", type=int, nargs="*", help="photos per subset (module doc)")
    ap.add_argument("--json")
    args = ap.parse_args()
    from robustness import PERTURBATIONS, PerturbedPredictor, _tensor, _uint8

    from reflectdepth.evaluation import evaluate
    from reflectdepth.predictor import Predictor
    from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm
    from reflectdepth.training.adapt_data import find_photos

    split = None if args.split == "all" else args.split
    paths = [str(p.path) for p in find_photos(args.folder)]
    if args.subsets:
        subsets(args, paths)
        return
    names = args.perturbations or list(PERTURBATIONS)
    print(f"statistics from {args.folder} ({len(paths)} photos), scored on {args.data}:"
          f"{args.split}, weights {args.weights or 'shipped'}")  # fmt: skip
    print("| input | statistics | seg P % | seg R % | seg F1 % | entire | non-refl. | water |")
    print("|---|---|---|---|---|---|---|---|")
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for name in names:
        perturb = PERTURBATIONS[name]
        rows[name] = {}
        for stats in ("shipped", "folder"):
            t0 = time.time()
            predictor = Predictor.from_weights(args.weights, runtime="torch")
            used = None
            if stats == "folder":
                size = predictor.network_size or (256, 128)
                batches = folder_batches(
                    paths, size, transform=lambda im, f=perturb: _uint8(f(_tensor(im)))
                )
                used = recalibrate_batchnorm(predictor.seg_net, batches)
            res = evaluate(PerturbedPredictor(predictor, perturb), args.data, split)
            r = rows[name][stats] = {**_scores(res), "photos": used, "seconds": time.time() - t0}
            print(f"| {name} | {stats} | {100 * r['precision']:.2f} | {100 * r['recall']:.2f} | "
                  f"{100 * r['f1']:.2f} | {r['entire']:.4f} | {r['non_reflective']:.4f} | "
                  f"{r['water']:.4f} |", flush=True)  # fmt: skip
    mean = {
        stats: {k: float(np.mean([rows[n][stats][k] for n in names])) for k in rows[names[0]][stats]
                if k not in ("photos", "seconds")}
        for stats in ("shipped", "folder")
    }  # fmt: skip
    for stats, m in mean.items():
        print(f"| mean of {len(names)} | {stats} | {100 * m['precision']:.2f} | "
              f"{100 * m['recall']:.2f} | {100 * m['f1']:.2f} | {m['entire']:.4f} | "
              f"{m['non_reflective']:.4f} | {m['water']:.4f} |")  # fmt: skip
    if args.json:
        out = {"args": vars(args), "rows": rows, "mean": mean}
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
