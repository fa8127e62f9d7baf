"""Does a hysteresis water mask beat the plain 0.5 threshold? Chosen on our own scenes.

On photos we did not make the segmentation misses water it is unsure of (probability
0.2-0.5, findings section 17). :func:`reflectdepth.water_mask.water_mask` with a ``low``
grows the thresholded mask into connected pixels at or above ``low``. This scores each
``low`` on labelled sets of our own scenes under each of ``benchmarks/robustness.py``'s fixed
photometric perturbations (a simulated domain shift; and none), with the shipped model and
its statistics:

    python benchmarks/mask_hysteresis.py --data /tmp/sel_v1 /tmp/sel_v2 --lows 0.4 0.3 0.25 0.2

Prints per set and input the pooled precision / recall / F1 (%) of the mask at the photo's
resolution (as ``evaluate`` pools them) for the threshold alone and for each ``low``, then
the mean over all sets and inputs; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def pooled(masks, gt) -> tuple[float, float, float]:
    """Pooled precision, recall, F1 (%) of boolean ``masks`` against ``gt`` (same shapes), by
    ``evaluate``'s ``SegmentationAccumulator``."""
    import torch
    from adapt_batchnorm import _seg

    from reflectdepth.metrics import SegmentationAccumulator

    seg = SegmentationAccumulator()
    seg.update(torch.from_numpy(masks).float(), torch.from_numpy(gt))
    found = _seg(seg.compute())
    return 100 * found["precision"], 100 * found["recall"], 100 * found["f1"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="labelled sets (our layout)")
    ap.add_argument("--split", default="all", help="split of each set ('all' = every scene)")
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--lows", type=float, nargs="+", default=[0.4, 0.3, 0.25, 0.2])
    ap.add_argument("--perturbations", nargs="*", help="names from robustness.py (default all)")
    ap.add_argument("--json")
    args = ap.parse_args()
    import torch
    from adapt_batchnorm import probabilities
    from robustness import PERTURBATIONS, _tensor, _uint8

    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.predictor import Predictor
    from reflectdepth.water_mask import water_mask

    predictor = Predictor.from_weights(args.weights, runtime="torch")
    net, size = predictor.seg_net, predictor.network_size or (256, 128)
    threshold = predictor.threshold
    names = args.perturbations or list(PERTURBATIONS)
    variants = [None, *args.lows]
    label = lambda low: "threshold" if low is None else f"low {low:g}"  # noqa: E731
    print("| set | input | " + " | ".join(f"{label(v)} P / R / F1 %" for v in variants) + " |")
    print("|---|---|" + "---|" * len(variants))
    rows: dict[str, dict[str, dict[str, list[float]]]] = {}
    for data in args.data:
        ds = WaterSceneDataset(data, split=None if args.split == "all" else args.split)
        images = torch.stack([ds[i]["image"] for i in range(len(ds))])
        gt = torch.stack([ds[i]["mask"][0] for i in range(len(ds))]).numpy() > 0.5
        rows[data] = {}
        for name in names:
            perturbed = torch.stack([_tensor(_uint8(PERTURBATIONS[name](im))) for im in images])
            prob = probabilities(net, perturbed, size)[:, 0].numpy()
            found = rows[data][name] = {}
            for low in variants:
                masks = np.stack([water_mask(p, threshold, low) for p in prob])
                found[label(low)] = list(pooled(masks, gt))
            print(f"| {Path(data).name} | {name} | " + " | ".join(
                "{:.2f} / {:.2f} / {:.2f}".format(*found[label(v)]) for v in variants) + " |",
                flush=True)  # fmt: skip
    mean = {
        label(v): np.mean([rows[d][n][label(v)] for d in rows for n in names], axis=0).tolist()
        for v in variants
    }
    cells = ["{:.2f} / {:.2f} / **{:.2f}**".format(*mean[label(v)]) for v in variants]
    print(f"| mean of {len(rows) * len(names)} | | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows, "mean": mean},
                                              indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
