"""Markdown table of the loss ablation written by ``benchmarks/ablation.sh``.

    python benchmarks/ablation_table.py runs/ablation

Reads ``RUNS/constant.json`` and ``RUNS/<loss>_<pose>/eval.json`` (``reflectdepth evaluate``
output) and prints AbsRel and δ<1.25 for the entire image, the non-reflective region and the
water, with predicted masks and with the GT mask (oracle rows), plus each row's AbsRel
relative to the constant baseline on the entire image (issue 4 asks for ≤ 0.6), and the
plane-normal error of the run's last validation (its CSV log; the first 80 test images).
``--names A B ...`` tabulates the runs ``RUNS/A``, ``RUNS/B``, ... instead (rows labelled by
name), e.g. ``runs/occlusion`` written by ``research/occlusion.sh``; ``--checkpoint last``
reads ``eval_last.json`` (the final state) instead of ``eval.json`` (the exported checkpoint,
the best by validation AbsRel).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

LOSSES = ("passim+l1", "ssim+l1", "l1")
POSES = ("mirror", "free")
REGIONS = ("entire", "non_reflective", "water")


def _cells(result: dict, key: str | None) -> list[str]:
    block = result if key is None else result.get(key)
    if block is None:
        return ["—"] * (2 * len(REGIONS))
    return [f"{block[r][m]:.3f}" for r in REGIONS for m in ("abs_rel", "a1")]


def last_logged(run: Path, key: str) -> float | None:
    """The last value of ``key`` in the run's Lightning CSV log (``None`` when never logged)."""
    value = None
    for path in sorted(run.glob("csv/version_*/metrics.csv")):
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                if row.get(key):
                    value = float(row[key])
    return value


def table(runs: Path, names: list[str] | None = None, checkpoint: str = "best") -> str:
    const = json.loads((runs / "constant.json").read_text())
    base = const["entire"]["abs_rel"]
    head = ["model", "masks"] + [f"{r} {m}" for r in REGIONS for m in ("AbsRel", "δ<1.25")]
    head += ["entire / constant", "normal error °"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    cells = " | ".join(_cells(const, None))
    lines.append(f"| constant depth (median-scaled) | — | {cells} | 1.00 | — |")
    if names is None:
        names = [f"{loss}_{pose}" for loss in LOSSES for pose in POSES]
    for name in names:
        label = name.replace("_", ", ", 1)
        path = runs / name / ("eval.json" if checkpoint == "best" else "eval_last.json")
        if not path.exists():
            lines.append(f"| {label} | (not run) |" + " |" * (len(head) - 2))
            continue
        res = json.loads(path.read_text())
        normal = last_logged(path.parent, "val/normal_error_deg")
        normal_cell = "—" if normal is None else f"{normal:.1f}"
        for key, masks in ((None, "predicted"), ("oracle_gt_mask", "GT")):
            block = res if key is None else res[key]
            ratio = block["entire"]["abs_rel"] / base
            cells = " | ".join(_cells(res, key))
            lines.append(f"| {label} | {masks} | {cells} | {ratio:.2f} | {normal_cell} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="?", default=Path("runs/ablation"))
    parser.add_argument("--names", nargs="+", help="run folders under RUNS (default: ablation)")
    parser.add_argument(
        "--checkpoint",
        choices=("best", "last"),
        default="best",
        help="eval.json (the run's exported best checkpoint) or eval_last.json (final state)",
    )
    args = parser.parse_args()
    print(table(args.runs, args.names, args.checkpoint))


if __name__ == "__main__":
    main()
