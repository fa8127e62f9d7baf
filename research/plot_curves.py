"""Plot training curves of depth runs from their CSV logs (RUN/csv/version_*/metrics.csv).

One panel per metric, one line per run; the logs of a resumed run (several ``version_*``
folders) are joined by step, later versions winning. Validation metrics are whatever the
runs validated on (``val_split`` or ``val_holdout``); say which in the caption.

    python research/plot_curves.py runs/occ_full/s0 runs/occ_full/s1 \
        --labels "seed 0" "seed 1" --hline 0.532 constant --hline 0.319 "40 % bar" \
        --out docs/occlusion_curves.png
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

DEFAULT_METRICS = [
    "val/entire/abs_rel",
    "val/non_reflective/abs_rel",
    "val/water/abs_rel",
    "train/photometric",
]


def read_run(run: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``{metric: [(step, value), ...]}`` sorted by step, from all of ``run``'s CSV logs."""
    paths = sorted(
        Path(run).glob("csv/version_*/metrics.csv"), key=lambda p: int(p.parent.name[8:])
    )
    if not paths:
        raise SystemExit(f"{run}: no csv/version_*/metrics.csv")
    series: dict[str, dict[int, float]] = {}
    for path in paths:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                step = int(row["step"])
                for key, value in row.items():
                    if key in ("epoch", "step") or value in ("", None):
                        continue
                    series.setdefault(key, {})[step] = float(value)
    return {k: sorted(v.items()) for k, v in series.items()}


def smooth(values: list[float], window: int) -> list[float]:
    """Trailing moving average over ``window`` points (1 = unchanged)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="run folders")
    p.add_argument("--labels", nargs="+", help="one label per run (default: folder names)")
    p.add_argument("--metrics", nargs="+", default=DEFAULT_METRICS)
    p.add_argument(
        "--hline", nargs=2, action="append", default=[], metavar=("Y", "LABEL"),
        help="a labelled horizontal line on the first panel (repeatable)",
    )  # fmt: skip
    p.add_argument("--smooth", type=int, default=10, help="moving average for train/ series")
    p.add_argument("--out", required=True, help="PNG to write")
    args = p.parse_args(argv)
    labels = args.labels or [Path(r).name for r in args.runs]
    if len(labels) != len(args.runs):
        raise SystemExit("--labels needs one label per run")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = [read_run(r) for r in args.runs]
    n = len(args.metrics)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), squeeze=False)
    for i, (ax, metric) in enumerate(zip(axes.flat, args.metrics, strict=False)):
        for label, series in zip(labels, data, strict=True):
            points = series.get(metric)
            if not points:
                continue
            steps, values = zip(*points, strict=True)
            if metric.startswith("train/"):
                values = smooth(list(values), args.smooth)
            ax.plot(steps, values, marker="o" if len(steps) < 40 else None, ms=3, label=label)
        if i == 0:
            for y, text in args.hline:
                ax.axhline(float(y), ls="--", lw=1, color="grey")
                ax.annotate(
                    text, (0, float(y)), xycoords=("axes fraction", "data"), xytext=(3, 2),
                    textcoords="offset points", fontsize=8, color="grey",
                )  # fmt: skip
        ax.set_title(metric)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
