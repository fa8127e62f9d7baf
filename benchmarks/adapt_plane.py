"""Does ``reflectdepth adapt`` teach the pose net the plane of the user's photos? (no labels)

The reflection's plane normal (:mod:`reflectdepth.reflection_plane`) is within about a degree
of the truth where it is found; the pose net's normal is what ``predict`` falls back to where
it is not. This scores each model's pose-net normal against the reflection normals of photos
that the adaptation did NOT see (held out from its photo folder), as prepared by another
``adapt`` run over all the photos (``RUN/prepared.safetensors``: every photo's normal and
where it came from). No label enters: the reference is the reflection's own estimate.

    .venv/bin/python benchmarks/adapt_plane.py --reference runs/adapt_v2prior \\
        --photos /tmp/pool20 --weights src/reflectdepth/weights/default.safetensors \\
        runs/adapt_pose80/model.safetensors
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import machine  # noqa: E402

from reflectdepth import io  # noqa: E402
from reflectdepth.predictor import Predictor  # noqa: E402
from reflectdepth.training.adapt_data import PreparedPhotos, find_photos  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", required=True, help="an adapt run over all the photos")
    parser.add_argument("--photos", required=True, help="the held-out photos (a folder)")
    parser.add_argument("--weights", nargs="+", required=True)
    args = parser.parse_args()
    prepared = PreparedPhotos.load(Path(args.reference) / "prepared.safetensors")
    index = {name: i for i, name in enumerate(prepared.names)}
    photos = [
        p
        for p in find_photos(args.photos)
        if p.path.name in index
        and prepared.info[index[p.path.name]]["plane_source"] == "reflection"
    ]
    print(f"{len(photos)} held-out photos of {args.photos} with a reflection normal; {machine()}")
    print("| pose net of | mean angle to the reflection normal (deg) | median | 90th pct. | > 3° |")
    print("|---|---|---|---|---|")
    for weights in args.weights:
        predictor = Predictor.from_weights(weights, plane="network", level="network", fuse="none")
        angles = []
        for photo in photos:
            image = io.read_image(photo.path)
            normal = predictor.predict(image, K=photo.K).normal
            ref = prepared.tensors["normal"][index[photo.path.name]].double().numpy()
            cos = float(np.dot(normal, ref) / np.linalg.norm(normal) / np.linalg.norm(ref))
            angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        a = np.asarray(angles)
        print(
            f"| `{weights}` | {a.mean():.2f} | {np.median(a):.2f} | "
            f"{np.percentile(a, 90):.2f} | {int((a > 3).sum())} of {len(a)} |"
        )


if __name__ == "__main__":
    main()
