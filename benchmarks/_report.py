"""Shared by the performance benchmarks: machine description, load check, BENCHMARKS.md sections.

Every benchmark prints its command and the machine with its figures and writes them into its
own ``## Performance: ...`` section of BENCHMARKS.md (between ``<!-- perf:KEY -->`` markers,
replaced on every run; other sections are left alone). Figures are only recorded when the
machine was quiet: :class:`LoadMonitor` measures the CPU time that OTHER processes used
during the run (from ``/proc/stat``, minus this process and its children); above
``MAX_OTHER_LOAD`` cores the section keeps the command and says "to be measured on a quiet
machine" instead of noisy numbers (``--force-record`` overrides, and says so).
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS_MD = ROOT / "BENCHMARKS.md"
#: Cores' worth of CPU used by other processes above which figures are not recorded.
MAX_OTHER_LOAD = 0.5
QUIET_NOTE = (
    "To be measured on a quiet machine (the last run shared the CPU with other work; "
    "rerun the command above)."
)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """One line: CPU model, cores, torch threads, torch version, GPU when present."""
    import torch  # here, so torch-free benchmarks (bench_synth) can share cpu_model()

    gpu = ""
    if torch.cuda.is_available():
        gpu = f", GPU {torch.cuda.get_device_name(0)}"
    return (
        f"{cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), Python {platform.python_version()}{gpu}"
    )


def command() -> str:
    return " ".join(shlex.quote(a) for a in [".venv/bin/python", *sys.argv])


def _busy_jiffies() -> tuple[float, float] | None:
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    values = [float(v) for v in fields]
    idle = values[3] + (values[4] if len(values) > 4 else 0.0)
    return sum(values[:8]) - idle, float(os.sysconf("SC_CLK_TCK"))


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class LoadMonitor:
    """CPU cores used by other processes between ``start()`` and ``stop()``."""

    def start(self) -> LoadMonitor:
        self._busy, self._own, self._wall = _busy_jiffies(), _own_cpu(), time.perf_counter()
        self.load_at_start = os.getloadavg()[0]
        return self

    def stop(self) -> float:
        """Average number of cores other processes kept busy (nan when unknown)."""
        busy = _busy_jiffies()
        wall = time.perf_counter() - self._wall
        if busy is None or self._busy is None or wall <= 0:
            return float("nan")
        total = (busy[0] - self._busy[0]) / busy[1]
        self.other_load = max(0.0, (total - (_own_cpu() - self._own)) / wall)
        return self.other_load


def quiet(other_load: float) -> bool:
    return other_load == other_load and other_load <= MAX_OTHER_LOAD


def section(
    title: str, body: str, other_load: float, force: bool = False, load_independent: bool = False
) -> str:
    """Markdown of one section: command, machine, load, then ``body`` or the quiet-machine note.

    ``load_independent``: ``body`` holds only figures the load does not change (counts,
    accuracy), recorded whatever the load.
    """
    lines = [
        f"Command: `{command()}`  ",
        f"Machine: {machine()}  ",
        f"Date: {time.strftime('%Y-%m-%d')}"
        + (
            ""
            if other_load != other_load
            else f"; other processes' load during the run: {other_load:.2f} cores"
        ),
        "",
    ]
    if quiet(other_load) or force or load_independent:
        if not quiet(other_load) and not load_independent:
            lines.append(
                f"**Recorded with --force-record on a busy machine ({other_load:.2f} cores "
                "used by other processes): noisy figures.**\n"
            )
        lines.append(body.rstrip())
    else:
        lines.append(QUIET_NOTE)
    return f"## Performance: {title}\n\n" + "\n".join(lines) + "\n"


def update_benchmarks_md(key: str, text: str, path: Path = BENCHMARKS_MD) -> Path:
    """Replace (or append) the ``<!-- perf:KEY -->`` block of BENCHMARKS.md with ``text``.

    A busy run (``text`` with :data:`QUIET_NOTE`) does not replace figures of a quiet one.
    """
    start, end = f"<!-- perf:{key} -->", f"<!-- /perf:{key} -->"
    block = f"{start}\n{text.rstrip()}\n{end}\n"
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end) + r"\n?", re.S)
    found = pattern.search(old)
    if found and QUIET_NOTE in text and QUIET_NOTE not in found.group(0):
        print(f"BENCHMARKS.md: kept the earlier quiet figures of '{key}' (this run was busy)")
        return path
    if found:
        new = pattern.sub(lambda _: block, old)
    else:
        new = old.rstrip() + "\n\n" + block
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, path)
    return path


def table(headers: list[str], rows: list[list[object]]) -> str:
    """A Markdown table."""
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def matmul_seconds(repeats: int = 5) -> float:
    """Median seconds of one 2048³ fp32 matmul in this process (the unit the issues quote
    times in, measured in the same run)."""
    import statistics

    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


PAPER_INFERENCE = ["--plane", "network", "--level", "network", "--fuse", "none", "--tta", "none"]
"""``predict`` options of the paper's inference (the pose net's plane and the network's own
level, no stereo fusion, one depth pass), for the benchmarks that time it beside the
defaults."""
