"""Rebuild docs/demo_figure.png from a demo run: scenes 0, 2 and 4, stacked.

    reflectdepth demo --out demo_out && .venv/bin/python scripts/demo_figure.py demo_out
"""

import sys
from pathlib import Path

from PIL import Image


def main(demo_out: str = "demo_out", scenes: tuple[int, ...] = (0, 2, 4)) -> None:
    folder = Path(demo_out) / "predictions"
    rows = [Image.open(folder / f"scene_{i:06d}_figure.png").convert("RGB") for i in scenes]
    out = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows)), "white")
    top = 0
    for row in rows:
        out.paste(row, (0, top))
        top += row.height
    target = Path(__file__).resolve().parents[1] / "docs" / "demo_figure.png"
    out.save(target, optimize=True)
    print(target)


if __name__ == "__main__":
    main(*sys.argv[1:2])
