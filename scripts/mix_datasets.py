"""Join datasets in our layout (DESIGN.md section 4) into one, by symbolic links.

    python scripts/mix_datasets.py OUT SRC [SRC ...]

OUT gets rgb/, depth/ and mask/ links to every scene of each SRC, renamed ``s{k}_NAME``
(k = the source's position), one merged cameras.json, and splits/train.txt and
splits/test.txt as the union of the sources' splits. Nothing is copied, so OUT stays valid
only while the sources exist. `make weights` (scripts/train_default.sh) trains the shipped
model on the mix of generator versions 1 and 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def mix(out: Path, sources: list[Path]) -> int:
    """Write the joined dataset to ``out``; returns the number of scenes."""
    cameras: dict[str, dict] = {}
    splits: dict[str, list[str]] = {"train": [], "test": []}
    for kind in ("rgb", "depth", "mask", "splits"):
        (out / kind).mkdir(parents=True, exist_ok=True)
    for k, src in enumerate(sources):
        src = src.resolve()
        prefix = f"s{k}_"
        for kind in ("rgb", "depth", "mask"):
            for path in sorted((src / kind).iterdir()):
                link = out / kind / f"{prefix}{path.name}"
                if link.is_symlink() or link.exists():
                    link.unlink()
                link.symlink_to(path)
        entries = json.loads((src / "cameras.json").read_text(encoding="utf-8"))
        cameras.update({prefix + name: entry for name, entry in entries.items()})
        for split, names in splits.items():
            file = src / "splits" / f"{split}.txt"
            lines = file.read_text(encoding="utf-8").split() if file.is_file() else []
            names.extend(prefix + name for name in lines)
    (out / "cameras.json").write_text(json.dumps(cameras) + "\n", encoding="utf-8")
    for split, names in splits.items():
        (out / "splits" / f"{split}.txt").write_text("".join(f"{n}\n" for n in names))
    return len(cameras)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("sources", type=Path, nargs="+")
    args = parser.parse_args(argv)
    for src in args.sources:
        if not (src / "cameras.json").is_file() or not (src / "rgb").is_dir():
            print(f"error: {src} is not a dataset in our layout (rgb/, cameras.json)")
            return 2
    n = mix(args.out, args.sources)
    print(f"{args.out}: {n} scenes from {len(args.sources)} datasets")
    return 0


if __name__ == "__main__":
    sys.exit(main())
