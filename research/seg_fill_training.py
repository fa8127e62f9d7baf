"""Can the reflection's filled water teach the segmentation the reflections it misses?

Session 23, issue 15 (the water's recall; findings §27 (b)). ``--mask-fill reflection``
(:mod:`reflectdepth.reflection_mask`) marks water the segmentation missed where the
reflection's SIFT matches land on "land", but only where the net's probability is at least
0.2 and a seed lies: much of the missed water stays missed. Self-training on the net's own
confident labels (findings §20 (d)) cannot teach it anything it does not already say; the
filled water can: new, near-certain labels exactly where the net fails. Here a copy of the
adapted model's segmentation (its BatchNorm statistics the folder's, frozen) is trained
(``seg_self_training.self_train``: masked BCE, photometric augmentation, flips) on labels at
the network's size:

* ``confident`` (the control, §20 (d)): water where the teacher's flip-averaged probability
  is >= 0.8, dry where <= 0.2, the rest ignored;
* ``fill``: the same, and water on the pixels the fill added (the predictor's mask, downsized
  nearest) with weight ``--fill-weight``.

Label-free check on the folder: the students train on all but every ``--hold``-th photo and
are scored on those held out: the share of the teacher's *filled* pixels they call water
(the fill's precision on our labelled scenes is 99.6-100 %, findings §27), the share of the
teacher's confident dry pixels they call water, and the share of their water above the plane's
horizon (impossible water). On our labelled sets (``--data``) the pooled F1 checks that the
student has not turned water-happy. ``--export DIR`` also trains the ``fill`` student on all
of the folder's photos and writes it as a segmentation bundle
(``evaluate --weights ADAPTED --weights DIR/seg.safetensors``).

    .venv/bin/python research/seg_fill_training.py --weights runs/adapt_s19/model.safetensors \\
        --folder ../shared/foreign/pool --data /tmp/sel_v2 /tmp/conf_v2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


NEAREST = cv2.INTER_NEAREST_EXACT


def teacher_labels(predictor, photos, size):
    """Per photo at the network ``size`` (W, H): the teacher's probability (the predictor's:
    its ``tta`` does not touch the segmentation), the fill's added pixels and the pixels
    above the plane's horizon, ``(N, 1, h, w)`` each."""
    from reflectdepth import io
    from reflectdepth.intrinsics import resolve_intrinsics
    from reflectdepth.reflection_mask import below_horizon

    w, h = size
    probs, filled, above = [], [], []
    for photo in photos:
        image = io.read_image(photo.path)
        K = photo.K
        if K is None:
            K, _ = resolve_intrinsics(photo.path, image.shape[1], image.shape[0])
        pred = predictor.predict(image, K=K)
        added = pred.mask & (pred.water_prob < predictor.threshold)
        sky = ~below_horizon(K, pred.normal, pred.mask.shape, margin_deg=0.0)
        small = lambda m: cv2.resize(m.astype(np.uint8), (w, h), interpolation=NEAREST)  # noqa: E731
        probs.append(cv2.resize(pred.water_prob, (w, h), interpolation=cv2.INTER_AREA))
        filled.append(small(added))
        above.append(small(sky))
    as_tensor = lambda xs: torch.from_numpy(np.stack(xs)[:, None].astype(np.float32))  # noqa: E731
    return as_tensor(probs), as_tensor(filled) > 0, as_tensor(above) > 0


def labels(prob, filled, kind: str, fill_weight: float):
    """Targets and weights ``(N, 1, h, w)`` of a label ``kind`` (module docstring)."""
    target = (prob >= 0.8).float()
    weight = ((prob >= 0.8) | (prob <= 0.2)).float()
    if kind == "fill":
        target = torch.where(filled, 1.0, target)
        weight = torch.where(filled, float(fill_weight), weight)
    return target, weight


def held_out_scores(net, images, prob, filled, above):
    """(% of the filled pixels called water, % of the confident dry called water, % of the
    water above the horizon) of ``net`` on ``images`` at the network size."""
    with torch.no_grad():
        p = torch.cat([net(images[i : i + 16]).prob for i in range(0, len(images), 16)])
    water = p >= 0.5
    dry = (prob <= 0.2) & ~filled
    return (
        100 * float(water[filled].float().mean()),
        100 * float(water[dry].float().mean()),
        100 * float((water & above).sum() / water.sum().clamp_min(1)),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True, help="the adapted model (its AdaBN statistics)")
    ap.add_argument("--folder", required=True)
    ap.add_argument("--data", nargs="+", default=[])
    ap.add_argument("--hold", type=int, default=5, help="every N-th photo is held out")
    ap.add_argument("--fill-weight", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--export", default=None)
    ap.add_argument("--kinds", nargs="+", default=["confident", "fill"])
    ap.add_argument(
        "--source", default=None, help="a labelled set (its train split): half of every batch"
    )
    ap.add_argument("--anchor", type=float, default=0.0, help="weight of the pull to the teacher")
    args = ap.parse_args()
    from adapt_batchnorm import probabilities
    from mask_hysteresis import pooled
    from seg_self_training import load_source

    from reflectdepth.data.dataset import WaterSceneDataset
    from reflectdepth.predictor import Predictor
    from reflectdepth.training.adapt_batchnorm import folder_batches
    from reflectdepth.training.adapt_data import find_photos
    from reflectdepth.training.adapt_segmentation import self_train

    torch.set_num_threads(2)
    predictor = Predictor.from_weights(args.weights, runtime="torch", mask_fill="reflection")
    size = predictor.network_size or (256, 128)
    photos = find_photos(args.folder)
    t0 = time.time()
    images = torch.cat(list(folder_batches([str(p.path) for p in photos], size)))
    prob, filled, above = teacher_labels(predictor, photos, size)
    share = 100 * float(filled.sum() / (prob >= 0.5).sum())
    print(f"{args.folder}: {len(photos)} photos, teacher {args.weights} "
          f"({time.time() - t0:.0f} s); filled pixels {int(filled.sum())} ({share:.2f} % of the "
          f"water) on {int(filled.flatten(1).any(1).sum())} photos", flush=True)  # fmt: skip
    held = torch.arange(len(photos)) % args.hold == 0
    sets = {}
    for name in args.data:
        ds = WaterSceneDataset(name, split=None)
        sets[name] = (
            torch.stack([ds[i]["image"] for i in range(len(ds))]),
            torch.stack([ds[i]["mask"][0] for i in range(len(ds))]).numpy() > 0.5,
        )

    def report(net, label):
        ho = held_out_scores(net, images[held], prob[held], filled[held], above[held])
        cells = []
        for imgs, gt in sets.values():
            cells.append(pooled(probabilities(net, imgs, size)[:, 0].numpy() >= 0.5, gt)[2])
        f1 = " | ".join(f"{c:.2f}" for c in cells)
        print(f"| {label} | {ho[0]:.1f} | {ho[1]:.3f} | {ho[2]:.3f} | {f1} |", flush=True)

    print(f"held out: {int(held.sum())} photos with {int(filled[held].sum())} filled pixels")
    print("| segmentation net | held-out filled px called water % | held-out confident dry "
          "called water % | water above the horizon % | " + " | ".join(f"{Path(d).name} F1 %"
          for d in sets) + " |")  # fmt: skip
    teacher = predictor.seg_net.eval()
    report(teacher, "teacher (the adapted model's AdaBN)")
    train = ~held
    source = load_source(args.source, size) if args.source else None
    mixed = f", half of each batch from {args.source}" if args.source else ""
    mixed += f", anchor {args.anchor:g}" if args.anchor else ""
    for kind in args.kinds:
        target, weight = labels(prob, filled, kind, args.fill_weight)
        t0 = time.time()
        student = self_train(teacher, images[train], target[train], weight[train], args.steps,
                             args.batch, args.lr, args.seed, source, args.anchor,
                             prob[train])  # fmt: skip
        report(student, f"{kind} labels, {args.steps} steps{mixed} ({time.time() - t0:.0f} s)")
    if args.export:
        from reflectdepth.training.export import export_networks

        target, weight = labels(prob, filled, "fill", args.fill_weight)
        student = self_train(teacher, images, target, weight, args.steps, args.batch, args.lr,
                             args.seed, source, args.anchor, prob)  # fmt: skip
        out = Path(args.export)
        out.mkdir(parents=True, exist_ok=True)
        note = f"research/seg_fill_training.py on {args.folder}, fill labels"
        extra = {"kind": "segmentation", "input_size": list(size), "note": note}
        export_networks(out / "seg", {"segmentation": student}, extra)
        (out / "args.json").write_text(json.dumps(vars(args), indent=1))
        print(f"wrote {out / 'seg.safetensors'}")


if __name__ == "__main__":
    main()
