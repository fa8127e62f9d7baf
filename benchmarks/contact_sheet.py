"""Contact sheet of synthetic scenes: image | water mask | depth, one scene per row.

    .venv/bin/python benchmarks/contact_sheet.py [--out docs/synth_contact_sheet.png]
        [--rows 8] [--size 384x192] [--seed 0] [--generator 1]

    .venv/bin/python benchmarks/contact_sheet.py --generator 2 --rows 5 \
        --out docs/synth_v2_contact_sheet.png      # README's sheet of version 2

Depth uses one fixed colour scale for every row (near = bright, far = dark, sky = black),
with a labelled bar beside each row. Row ``i`` shows scene ``i`` of ``reflectdepth synth
OUT --seed SEED [--generator V]`` at that size (the same seeds), cycling through the families
of that generator version so each appears.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from reflectdepth.data.synth import FAMILIES, FAMILIES_V2, render_scene, scene_seed
from reflectdepth.io import write_image_png
from reflectdepth.viz import colorbar_strip, colorize_depth

DEPTH_RANGE = (0.0, 100.0)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """The image with ``text`` in a dark strip along its top edge."""
    out = img.copy()
    scale = img.shape[1] / 1000.0
    strip = int(26 * scale) + 4
    out[:strip] = (out[:strip] * 0.45).astype(np.uint8)
    cv2.putText(
        out, text, (4, strip - 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
    )
    return out


def contact_sheet(rows: int, size: tuple[int, int], seed: int, generator: int = 1) -> np.ndarray:
    width, height = size
    lines = []
    gap = np.full((height, 4, 3), 255, np.uint8)
    families = FAMILIES if generator == 1 else FAMILIES_V2[::-1]  # version 2: canal first
    for i in range(rows):
        family = families[i % len(families)]
        s = render_scene(scene_seed(seed, i), width, height, generator=generator, family=family)
        text = (
            f"{s.family} {'sun' if s.sunny else 'overcast'} h={s.camera_height:.1f}m "
            f"pitch={s.pitch_deg:.1f} ripple={s.ripple_amplitude * 1e3:.1f}mrad"
        )
        mask = np.repeat((s.mask * 255).astype(np.uint8)[..., None], 3, 2)
        depth = colorize_depth(s.depth, *DEPTH_RANGE)
        bar = colorbar_strip(height, *DEPTH_RANGE, unit="depth [m]")
        lines.append(np.concatenate([_label(s.rgb, text), gap, mask, gap, depth, gap, bar], 1))
        lines.append(np.full((4, lines[-1].shape[1], 3), 255, np.uint8))
    return np.concatenate(lines[:-1], 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="docs/synth_contact_sheet.png")
    parser.add_argument("--rows", type=int, default=8)
    parser.add_argument("--size", default="384x192")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--generator", type=int, choices=(1, 2), default=1)
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    sheet = contact_sheet(args.rows, (w, h), args.seed, args.generator)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_image_png(args.out, sheet)
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


if __name__ == "__main__":
    main()
