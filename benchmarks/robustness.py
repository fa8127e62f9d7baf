"""How much do photometric changes of the photo cost a model? (a domain-shift proxy)

Photos and other renderers differ from our generator in exposure, tone curve, white balance,
colourfulness, sharpness, noise and compression. This scores a model with the paper's
protocol (``reflectdepth.evaluation.evaluate``) on the first ``--limit`` test images, once
as they are and once per fixed perturbation of the input photo (the GT is unchanged):

    gamma 0.6 / 1.6        tone curve x^γ (brighter / darker mid-tones)
    warm cast              channel gains (1.15, 1.0, 0.85)
    desaturated            saturation × 0.4
    blur                   Gaussian, σ = 1.2 px
    noise                  Gaussian, σ = 0.03 (fixed seed)
    jpeg 30                JPEG re-compression at quality 30

    python benchmarks/robustness.py --data data/synth --limit 100 [--weights PATH ...]

Prints entire-image and non-reflective AbsRel, water AbsRel and segmentation
precision/recall per perturbation; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torchvision.transforms.v2.functional as TF
from torchvision.io import decode_jpeg, encode_jpeg

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


def _uint8(x: torch.Tensor) -> np.ndarray:
    return (x.clamp(0, 1) * 255.0).round().to(torch.uint8).permute(1, 2, 0).numpy()


def _noise(x: torch.Tensor) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    return x + 0.03 * torch.randn(x.shape, generator=gen)


def _jpeg(x: torch.Tensor) -> torch.Tensor:
    data = encode_jpeg((x.clamp(0, 1) * 255).round().to(torch.uint8), quality=30)
    return decode_jpeg(data).float() / 255.0


PERTURBATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "none": lambda x: x,
    "gamma 0.6": lambda x: x**0.6,
    "gamma 1.6": lambda x: x**1.6,
    "warm cast": lambda x: x * torch.tensor([1.15, 1.0, 0.85])[:, None, None],
    "desaturated": lambda x: TF.adjust_saturation(x, 0.4),
    "blur": lambda x: TF.gaussian_blur(x, kernel_size=9, sigma=1.2),
    "noise": _noise,
    "jpeg 30": _jpeg,
}


class PerturbedPredictor:
    """Calls ``inner.predict`` on a perturbed copy of every photo (same keyword arguments)."""

    def __init__(self, inner: Any, perturb: Callable[[torch.Tensor], torch.Tensor]) -> None:
        self.inner, self.perturb = inner, perturb

    def describe(self) -> dict[str, Any]:
        return self.inner.describe()

    def predict(self, image: np.ndarray, **kwargs: Any) -> Any:
        return self.inner.predict(_uint8(self.perturb(_tensor(image))), **kwargs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=100)
    ap.add_argument("--weights", action="append", help="model (default: the shipped one)")
    ap.add_argument("--json")
    args = ap.parse_args()
    from reflectdepth.evaluation import evaluate
    from reflectdepth.pipeline import Predictor

    predictor = Predictor.from_weights(args.weights)
    rows = {}
    print(f"{args.data}:{args.split}, first {args.limit} images, weights "
          f"{args.weights or 'shipped'}")  # fmt: skip
    print("| input | entire AbsRel | non-reflective AbsRel | water AbsRel | seg precision "
          "| seg recall |\n|---|---|---|---|---|---|")  # fmt: skip
    for name, perturb in PERTURBATIONS.items():
        t0 = time.time()
        res = evaluate(PerturbedPredictor(predictor, perturb), args.data, args.split,
                       limit=args.limit, progress=False)  # fmt: skip
        rows[name] = {
            "entire": res["entire"]["abs_rel"],
            "non_reflective": res["non_reflective"]["abs_rel"],
            "water": res["water"]["abs_rel"],
            "seg_precision": res["segmentation"]["precision"],
            "seg_recall": res["segmentation"]["recall"],
            "seconds": time.time() - t0,
        }
        r = rows[name]
        print(f"| {name} | {r['entire']:.3f} | {r['non_reflective']:.3f} | {r['water']:.3f} | "
              f"{100 * r['seg_precision']:.1f} % | {100 * r['seg_recall']:.1f} % |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
