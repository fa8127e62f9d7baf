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
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _scores(result: dict) -> dict[str, float]:
    p, r = result["segmentation"]["precision"], result["segmentation"]["recall"]
    return {
        "precision": p,
        "recall": r,
        "f1": 2 * p * r / max(p + r, 1e-12),
        "entire": result["entire"]["abs_rel"],
        "non_reflective": result["non_reflective"]["abs_rel"],
        "water": result["water"]["abs_rel"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folder", required=True, help="unlabeled photos (a folder or rgb/ of a set)")
    ap.add_argument("--data", required=True, help="labelled scenes to score (our layout)")
    ap.add_argument("--split", default="test", help="split of --data ('all' = every scene)")
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--perturbations", nargs="*", help="names from robustness.py (default all)")
    ap.add_argument("--json")
    args = ap.parse_args()
    from robustness import PERTURBATIONS, PerturbedPredictor, _tensor, _uint8

    from reflectdepth.evaluation import evaluate
    from reflectdepth.predictor import Predictor
    from reflectdepth.training.adapt_batchnorm import folder_batches, recalibrate_batchnorm
    from reflectdepth.training.adapt_data import find_photos

    split = None if args.split == "all" else args.split
    paths = [str(p.path) for p in find_photos(args.folder)]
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
