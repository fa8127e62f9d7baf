"""``reflectdepth serve`` as a user meets it: the start, and one photo through the page against
``reflectdepth predict``.

Start: from the process start to ``GET /`` answering 200, and to the server's "model ready"
line (the model loads and warms up in the background while the page starts), median of
``--repeats`` fresh servers with the shipped model (its ONNX graphs exported beforehand into a
temporary ``REFLECTDEPTH_CACHE``). Per photo: one synthetic 512x256 photo
(``render_scene(0, 512, 256)``) sent ``--requests`` times through the page's API with
gradio_client (upload, queue, predict, outputs, reply, and the outputs' download, as a browser
fetches them): the round trip and the server's own
stage times (the page's timing panel), medians. Against it, ``reflectdepth predict`` on the
same photo: the wall of a fresh process for 1 photo, and per photo as in predict_cli.py
((wall for ``--num`` copies − wall for 1) / (``--num`` − 1)), medians of ``--repeats``.

    .venv/bin/python benchmarks/serve_page.py [--repeats 3] [--requests 10] [--num 5]
        [--no-record] [--force-record]
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _report  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(env: dict, log: Path) -> tuple[subprocess.Popen, str, float, float]:
    """A server; ``(process, url, seconds to GET /, seconds to "model ready")``."""
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "reflectdepth", "serve", "--port", str(port)],
            env=env, stdout=fh, stderr=fh,
        )  # fmt: skip
    page = ready = None
    while ready is None and time.perf_counter() - t0 < 120:
        if page is None:
            try:
                with urllib.request.urlopen(url, timeout=2) as response:
                    if response.status == 200:
                        page = time.perf_counter() - t0
            except OSError:
                pass
        if "model ready" in log.read_text():
            ready = time.perf_counter() - t0
        if proc.poll() is not None:
            raise RuntimeError(f"serve exited: {log.read_text()}")
        time.sleep(0.05)
    return proc, url, page, ready


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)


def predict_wall(folder: Path, out: Path, env: dict) -> float:
    cmd = [sys.executable, "-m", "reflectdepth", "predict", str(folder), "--out", str(out),
           "--no-progress"]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--requests", type=int, default=10)
    p.add_argument("--num", type=int, default=5, help="photos in predict's large folder")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--force-record", action="store_true")
    args = p.parse_args()
    from gradio_client import Client, handle_file

    from reflectdepth import io
    from reflectdepth.data.synth import render_scene

    med = statistics.median
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        one, many = tmp / "one", tmp / "many"
        one.mkdir()
        many.mkdir()
        io.write_image_png(one / "photo.png", render_scene(0, 512, 256).rgb)
        for i in range(args.num):
            shutil.copy(one / "photo.png", many / f"photo{i}.png")
        env = {**os.environ, "REFLECTDEPTH_CACHE": str(tmp / "cache")}
        predict_wall(one, tmp / "warm", env)  # exports the ONNX graphs once
        monitor = _report.LoadMonitor().start()
        starts, readies, trips, stages = [], [], [], {}
        for rep in range(args.repeats):
            proc, url, page, ready = start_server(env, tmp / f"serve{rep}.log")
            starts.append(page)
            readies.append(ready)
            if rep == 0:
                client = Client(url, verbose=False, download_files=str(tmp / "downloads"))
                for _ in range(args.requests):
                    t0 = time.perf_counter()
                    out = client.predict(handle_file(str(one / "photo.png")), None, "", None, 0,
                                         api_name="/predict")  # fmt: skip
                    trips.append(time.perf_counter() - t0)
                    for row in out[-1].splitlines()[2:]:
                        stage, seconds = (c.strip() for c in row.strip("|").split("|"))
                        stages.setdefault(stage, []).append(float(seconds))
                client.close()
            stop(proc)
        walls1, per_photo = [], []
        for rep in range(args.repeats):
            w1 = predict_wall(one, tmp / f"o{rep}", env)
            wn = predict_wall(many, tmp / f"m{rep}", env)
            walls1.append(w1)
            per_photo.append((wn - w1) / (args.num - 1))
        other = monitor.stop()
    rows = [
        ["serve: start to GET / answering (s)", f"{med(starts):.2f}"],
        ["serve: start to model ready, warmed up (s)", f"{med(readies):.2f}"],
        *[[f"page, server stage: {k}", f"{med(v) * 1e3:.0f} ms"] for k, v in stages.items()],
        ["page, round trip via gradio_client", f"{med(trips) * 1e3:.0f} ms"],
        ["predict CLI: 1 photo, fresh process (wall)", f"{med(walls1):.2f} s"],
        [f"predict CLI: per photo ({args.num} vs 1)", f"{med(per_photo) * 1e3:.0f} ms"],
    ]
    text = _report.table(["what", "median"], rows)
    text += (
        f"\n\n{args.repeats} server starts, {args.requests} requests through the page, "
        f"{args.repeats} x 2 predict processes; shipped model, CPU, --runtime auto."
    )
    print(f"{_report.command()}\n{_report.machine()}\nother load {other:.2f} cores\n{text}")
    if not args.no_record:
        body = "Target (issue 17): the page answers within 20 s of the start.\n\n" + text
        section = _report.section("web page (serve)", body, other, args.force_record)
        _report.update_benchmarks_md("serve", section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
