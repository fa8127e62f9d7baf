"""DataLoader throughput: training samples/s of the data pipeline at the CPU config's size.

Reads a dataset in the DESIGN §4 layout (``--data``; default: 64 synthetic 512x256 scenes
generated into a temporary folder first, not timed) through ``WaterSceneDataModule``'s
training loader (decode PNG RGB / 16-bit depth / mask, K-aware resize to ``--size``,
collate) for each ``--workers`` count, one full pass after a warm-up batch.

    .venv/bin/python benchmarks/dataloader_throughput.py [--data DIR] [--size 256x128]
        [--batch 4] [--workers 0,1,2]

Compare the figure with the training step's images/s (train_throughput.py): the loader
needs to be faster than the step, or training waits for data.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402


def throughput(data: Path, size: tuple[int, int], batch: int, workers: int) -> tuple[float, int]:
    from reflectdepth.data.datamodule import WaterSceneDataModule

    dm = WaterSceneDataModule(data, size=size, batch_size=batch, num_workers=workers,
                              val_split=None, test_split=None)  # fmt: skip
    dm.setup("fit")
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)  # warm-up: worker start, first decode
    count, t0 = 0, time.perf_counter()
    for sample in it:
        count += len(sample["image"])
    return count / (time.perf_counter() - t0), count


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", help="dataset folder (default: generate 64 synthetic scenes)")
    p.add_argument("--num", type=int, default=64, help="scenes to generate without --data")
    p.add_argument("--size", default="256x128", help="network input size WxH")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--workers", default="0,1,2")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--force-record", action="store_true")
    args = p.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(args.data) if args.data else Path(tmp) / "synth"
        if not args.data:
            from reflectdepth.data.synth import write_dataset

            write_dataset(data, args.num, size=(512, 256), seed=0, progress=False,
                          test_fraction=0.0)  # fmt: skip
        monitor = _report.LoadMonitor().start()
        rows = []
        for workers in (int(w) for w in args.workers.split(",")):
            rate, count = throughput(data, size, args.batch, workers)
            rows.append([workers, args.batch, f"{size[0]}x{size[1]}", count, f"{rate:.1f}"])
            print(rows[-1], file=sys.stderr, flush=True)
        other = monitor.stop()
    source = args.data or f"{args.num} synthetic 512x256 scenes (reflectdepth synth)"
    text = _report.table(["workers", "batch", "size", "samples", "samples / s"], rows)
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores\n{text}")
    if not args.no_record:
        body = f"Training loader over {source}, one pass after a warm-up batch.\n\n{text}"
        _report.update_benchmarks_md(
            "dataloader", _report.section("DataLoader throughput", body, other,
                                          args.force_record),
        )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
