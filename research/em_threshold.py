"""Does the water prior of the user's folder, re-estimated from the segmentation's own
probabilities, give a better mask threshold? A simulation on our own scenes (findings §26 (d)).

Saerens, Latinne & Decaestecker (2002): when only the class prior moves between training and
a new set, EM on the classifier's posteriors ``p`` finds the new prior ``π'``
(``p' = p·a / (p·a + (1 − p)·b)``, ``a = π'/π``, ``b = (1 − π')/(1 − π)``, ``π' = mean p'``),
and the corrected posterior crosses 0.5 where ``p = b / (a + b)``: a threshold per folder.
``π`` is the training scenes' mean water fraction (``--train-prior``: 0.385, the mean of
400 generator-1 and 100 generator-2 scenes, measured with their GT masks). The foreign
photos' segmentation under-calls (recall 95 %, precision 99 %); if the pool's prior comes
out above the training one, the threshold falls below 0.5.

Rule, written before the run (§20 (d)'s clauses): ``adapt`` would write the folder's
threshold into the bundle if, for the session-9 prior (generator 1 only) with ``--folder``
(its AdaBN statistics, then its EM threshold), the mean pooled F1 over the ``--data`` sets
rises by >= 0.3 points over AdaBN at 0.5, and if, for the shipped model (its own domain,
the same folder), it falls by <= 0.1 point.

    python research/em_threshold.py --weights /tmp/s18/v1/model.safetensors \\
        --folder /tmp/pl_v2b --data /tmp/sel_v2 /tmp/conf_v2
    python research/em_threshold.py --folder /tmp/pl_v2b --data /tmp/sel_v2 /tmp/conf_v2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def em_prior(probs: np.ndarray, prior: float, iters: int = 200) -> tuple[float, float]:
    """(the folder's water prior, the threshold it implies) from water probabilities
    ``probs`` (any shape) of a classifier trained with water prior ``prior``."""
    p = np.asarray(probs, np.float64).ravel()
    new = prior
    for _ in range(iters):
        a, b = new / prior, (1 - new) / (1 - prior)
        new = float(np.mean(p * a / (p * a + (1 - p) * b)))
    a, b = new / prior, (1 - new) / (1 - prior)
    return new, b / (a + b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--folder", required=True, help="unlabeled photos (a folder or a set)")
    ap.add_argument("--data", nargs="+", required=True, help="labelled sets to score")
    ap.add_argument("--train-prior", type=float, default=0.385)
    args = ap.parse_args()
    from adapt_batchnorm import probabilities
    from mask_hysteresis import pooled
    from seg_self_training import load_inputs

    from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm

    predictor, size, paths, sets = load_inputs(args.weights, args.folder, args.data)
    net = predictor.seg_net.eval()
    recalibrate_batchnorm(net, folder_batches(paths, size))
    folder = torch.cat(list(folder_batches(paths, size)))
    prior, threshold = em_prior(probabilities(net, folder, size).numpy(), args.train_prior)
    print(f"weights {args.weights or 'shipped'}, folder {args.folder} ({len(paths)} photos): "
          f"EM water prior {prior:.4f} (training {args.train_prior}), "
          f"threshold {threshold:.3f}")  # fmt: skip
    print("| mask | " + " | ".join(f"{Path(d).name} P / R / F1 %" for d in sets) + " | mean F1 |")
    print("|---|" + "---|" * (len(sets) + 1))
    probs = {d: probabilities(net, images, size)[:, 0].numpy() for d, (images, _) in sets.items()}
    for label, t in (
        ("AdaBN, threshold 0.5", 0.5),
        (f"AdaBN, EM threshold {threshold:.3f}", threshold),
    ):
        row = [pooled(probs[d] >= t, gt) for d, (_, gt) in sets.items()]
        cells = " | ".join("{:.2f} / {:.2f} / {:.2f}".format(*r) for r in row)
        print(f"| {label} | {cells} | **{np.mean([r[2] for r in row]):.2f}** |", flush=True)


if __name__ == "__main__":
    main()
