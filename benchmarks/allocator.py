"""Allocator choices side by side: page faults and latency of U-Net forwards (DESIGN §9).

Each choice runs in its own fresh process (glibc reads its tunables only at start-up), the
choices interleaved round by round so drifting machine load hits all alike:

* ``system``: glibc's default malloc;
* ``tunables``: what ``reflectdepth`` sets by default (``reflectdepth.runtime``:
  ``GLIBC_TUNABLES`` with ``mmap_max=0``, large ``trim_threshold`` and ``top_pad``);
* ``threshold``: only raising ``mmap_threshold`` to its 32 MiB maximum (shows why that is
  not enough: larger activations are still fresh mmaps);
* ``jemalloc`` / ``tcmalloc``: ``LD_PRELOAD`` when installed (Debian: libjemalloc2,
  libtcmalloc-minimal4).

    .venv/bin/python benchmarks/allocator.py [--cases 16:512x256,64:1024x512] [--rounds 3]

Prints a table and updates the "allocator" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402

from reflectdepth import runtime  # noqa: E402

THRESHOLD_ONLY = "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=4294967296"


def variants() -> dict[str, dict[str, str]]:
    """Environment changes of each allocator choice available on this machine."""
    base = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "LD_PRELOAD")}
    base.pop(runtime.REEXEC_MARK, None)
    out = {
        "system": base,
        "tunables": {**base, "GLIBC_TUNABLES": runtime.GLIBC_MALLOC_TUNABLES},
        "threshold": {**base, "GLIBC_TUNABLES": THRESHOLD_ONLY},
    }
    for name in ("jemalloc", "tcmalloc"):
        lib = runtime.find_allocator_library(name)
        if lib:
            out[name] = {**base, "LD_PRELOAD": lib}
    return out


def worker(width: int, size: tuple[int, int], repeats: int) -> dict[str, float]:
    """Median latency and page faults of ``repeats`` forwards (after one warm-up)."""
    import torch

    from reflectdepth.networks import build_network

    torch.manual_seed(0)
    net = build_network("segmentation", {"width": width}).eval()
    x = torch.rand(1, 3, size[1], size[0])
    times, faults = [], []
    with torch.inference_mode():
        net(x)
        for _ in range(repeats):
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.perf_counter()
            net(x)
            times.append(time.perf_counter() - t0)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"latency_s": statistics.median(times), "faults": statistics.median(faults),
            "max_rss_mib": rss}  # fmt: skip


def run_case(width: int, size: tuple[int, int], repeats: int, rounds: int) -> dict[str, dict]:
    envs = variants()
    results: dict[str, list[dict]] = {k: [] for k in envs}
    for _ in range(rounds):
        for name, env in envs.items():
            cmd = [sys.executable, __file__, "--worker", f"{width}:{size[0]}x{size[1]}",
                   "--repeats", str(repeats)]  # fmt: skip
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            results[name].append(json.loads(proc.stdout.strip().splitlines()[-1]))
    return {
        name: {key: statistics.median(r[key] for r in runs) for key in runs[0]}
        for name, runs in results.items()
    }


def parse_case(text: str) -> tuple[int, tuple[int, int]]:
    width, size = text.split(":")
    w, h = size.lower().split("x")
    return int(width), (int(w), int(h))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cases", default="16:512x256,64:1024x512",
                   help="comma-separated WIDTH:WxH U-Net forwards")  # fmt: skip
    p.add_argument("--repeats", type=int, default=3, help="timed forwards per process")
    p.add_argument("--rounds", type=int, default=3, help="processes per choice (interleaved)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--no-record", action="store_true", help="do not update BENCHMARKS.md")
    p.add_argument("--force-record", action="store_true", help="record even on a busy machine")
    args = p.parse_args()
    if args.worker:
        width, size = parse_case(args.worker)
        print(json.dumps(worker(width, size, args.repeats)))
        return 0
    monitor = _report.LoadMonitor().start()
    rows = []
    for case in args.cases.split(","):
        width, size = parse_case(case)
        res = run_case(width, size, args.repeats, args.rounds)
        base = res["system"]["latency_s"]
        for name, r in res.items():
            rows.append([f"U-Net width {width}, {size[0]}x{size[1]}", name,
                         f"{r['latency_s'] * 1000:.0f}", f"{base / r['latency_s']:.2f}x",
                         f"{r['faults']:.0f}", f"{r['max_rss_mib']:.0f}"])  # fmt: skip
    other = monitor.stop()
    headers = ["forward", "allocator", "median ms", "speed-up vs system",
               "page faults / forward", "max RSS MiB"]  # fmt: skip
    text = _report.table(headers, rows)
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores\n{text}")
    partial = not _report.quiet(other) and not args.force_record
    if partial:
        # Page-fault counts do not depend on the load; latencies do: keep only the counts.
        keep = [0, 1, 4, 5]
        text = _report.table([headers[i] for i in keep], [[r[i] for i in keep] for r in rows])
        text += ("\n\nLatencies left out: the machine was busy (rerun the command on a quiet "
                 "machine for them).")  # fmt: skip
    if not args.no_record:
        body = (
            "One U-Net forward (batch 1, random init, `torch.inference_mode`), median over "
            f"{args.repeats} forwards x {args.rounds} fresh processes per choice, interleaved. "
            "`tunables` is what the `reflectdepth` command sets by default "
            f"(`GLIBC_TUNABLES={runtime.GLIBC_MALLOC_TUNABLES}`; opt out with "
            "`REFLECTDEPTH_ALLOCATOR=system`).\n\n" + text
        )
        section = _report.section("allocator", body, other, args.force_record, partial)
        _report.update_benchmarks_md("allocator", section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
