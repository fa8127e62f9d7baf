"""``reflectdepth serve`` (reflectdepth.serve): a headless Chromium drives the page, a loopback
load test, bad uploads, SIGTERM, and the one-line hint without Gradio.

One server (the tiny model, its ONNX graphs exported here first) serves the module's tests,
in its own TMPDIR and working folder; the last test stops it with SIGTERM and checks that
nothing is left behind. ``REFLECTDEPTH_SCREENSHOT=1`` runs the server with the shipped model
instead and saves the browser test's page to docs/serve_screenshot.png (the README's).
"""

import concurrent.futures
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from reflectdepth import cli, io, serve, serve_request

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOT = os.environ.get("REFLECTDEPTH_SCREENSHOT") == "1"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
START_LIMIT_S = 20.0


def water_photo(seed: int = 0, width: int = 512, height: int = 256) -> np.ndarray:
    """A generated photo: textured land above the horizon, its darker mirror image below."""
    rng = np.random.default_rng(seed)
    horizon = height // 2
    land = np.cumsum(rng.normal(0, 6, (horizon, width, 3)), axis=1) % 200 + 30
    land[: horizon // 3] = (200, 215, 235)  # sky
    water = land[::-1] * 0.6 + np.float32([10, 20, 40])
    return np.clip(np.concatenate([land, water]), 0, 255).astype(np.uint8)


def rss_kb(pid: int) -> int:
    """Resident memory of a process (Linux ``/proc``), KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for process {pid}")


class Server:
    """A ``reflectdepth serve`` subprocess on a free loopback port."""

    def __init__(self, weights: Path | None, base: Path) -> None:
        self.tmp, self.cwd = base / "tmp", base / "cwd"
        self.tmp.mkdir()
        self.cwd.mkdir()
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}/"
        self.log = base / "serve.log"
        args = [sys.executable, "-m", "reflectdepth", "serve", "--port", str(self.port)]
        args += [] if weights is None else ["--weights", str(weights)]
        env = {**os.environ, "TMPDIR": str(self.tmp), "PYTHONUNBUFFERED": "1"}
        start = time.perf_counter()
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(args, cwd=self.cwd, env=env, stdout=log, stderr=log)
        while time.perf_counter() - start < 60:
            try:
                with urllib.request.urlopen(self.url, timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                assert self.proc.poll() is None, f"serve exited: {self.log.read_text()}"
                time.sleep(0.2)
        self.start_s = time.perf_counter() - start
        while SCREENSHOT and "model ready" not in self.log.read_text():  # a typical request
            assert self.proc.poll() is None and time.perf_counter() - start < 120
            time.sleep(0.2)

    def client(self, workers: int = 1):
        from gradio_client import Client

        return Client(self.url, verbose=False, max_workers=workers, download_files=False)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@pytest.fixture(scope="module")
def server(tiny_model, tmp_path_factory):
    if SCREENSHOT:
        weights = None
    else:
        from reflectdepth.lean import onnx_folder, weights_paths

        weights = tiny_model
        onnx_folder(weights_paths(weights))  # the server then starts without torch
    srv = Server(weights, tmp_path_factory.mktemp("serve"))
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def photo(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("photos") / "harbour.png"
    io.write_image_png(path, water_photo())
    return path


def predict(client, path, fov=None, intrinsics="", height=None, refine=0):
    from gradio_client import handle_file

    return client.predict(
        handle_file(str(path)), fov, intrinsics, height, refine, api_name="/predict"
    )


def test_page_answers_within_the_start_limit(server):
    assert server.proc.poll() is None, server.log.read_text()
    assert server.start_s < START_LIMIT_S, f"GET / after {server.start_s:.1f} s"


@pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="no Chromium + chromedriver installed (apt-get install chromium chromium-driver)",
)
def test_browser_upload_predict_shows_depth_and_3d_view(server, photo, tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    os.environ.setdefault("SE_OFFLINE", "true")  # Selenium Manager never downloads anything
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                f"--window-size=1400,{1300 if SCREENSHOT else 1100}", "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader"):  # fmt: skip
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        driver.get(server.url)
        wait = WebDriverWait(driver, 60)
        upload = wait.until(lambda d: d.find_element(By.CSS_SELECTOR, "#photo input[type=file]"))
        if SCREENSHOT:  # the shipped model on an example, with its camera
            photo = serve_request.EXAMPLES / "lake.png"
        upload.send_keys(str(photo))
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#photo img"))
        if SCREENSHOT:
            for field, value in (("fov", "71"), ("height", "2.87")):
                box = driver.find_element(By.CSS_SELECTOR, f"#{field} input")
                box.clear()
                box.send_keys(value)
        driver.find_element(By.ID, "predict").click()
        wait.until(lambda d: d.find_element(By.ID, "status").text.startswith("Done"))
        depth = driver.find_element(By.CSS_SELECTOR, "#depth img")
        assert "/file=" in depth.get_attribute("src")
        assert driver.find_elements(By.CSS_SELECTOR, "#cloud canvas"), "no 3D view"
        assert driver.find_elements(By.CSS_SELECTOR, "#overlay img")
        downloads = driver.find_element(By.ID, "downloads").text.replace("\n", "")
        for name in ("_depth.npy", ".ply", ".json"):
            assert name in downloads, downloads
        assert "predict" in driver.find_element(By.ID, "timing").text
        assert "pitch" in driver.find_element(By.ID, "plane").text
        if SCREENSHOT:
            time.sleep(4)  # the 3D view draws
            driver.save_screenshot(str(ROOT / "docs" / "serve_screenshot.png"))
    finally:
        driver.quit()


def test_bad_uploads_are_errors_and_the_server_keeps_serving(server, photo, tmp_path):
    from gradio_client.exceptions import AppError

    client = server.client()
    text = tmp_path / "notes.png"
    text.write_text("not a picture\n" * 50)
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(photo.read_bytes()[:3000])
    huge = tmp_path / "huge.png"
    io.write_image_png(huge, np.zeros((4000, 4200), np.uint8))  # 16.8 MP, a few kB
    for path, words in ((text, "not an image"), (truncated, "cannot read"), (huge, "MP")):
        with pytest.raises(AppError, match=words):
            predict(client, path)
    bulky = tmp_path / "bulky.png"
    bulky.write_bytes(os.urandom(serve_request.MAX_UPLOAD_BYTES + 1024))
    with pytest.raises(Exception, match="(?i)size"):  # refused at the upload itself
        predict(client, bulky)
    with pytest.raises(AppError, match="not both"):
        predict(client, photo, fov=60, intrinsics="300")
    status, *_, timing = predict(client, photo, intrinsics="300, 300, 255.5, 127.5", height=2.0)
    client.close()
    assert status.startswith("Done") and "depth in m" in status
    assert server.proc.poll() is None


def test_load_20_requests_4_at_a_time_then_sigterm_leaves_nothing(server, photo):
    client, rss = server.client(workers=4), []

    def one(_: int) -> str:
        status = predict(client, photo)[0]
        rss.append(rss_kb(server.proc.pid))
        return status

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        statuses = list(pool.map(one, range(20), timeout=240))
    client.close()
    assert all(s.startswith("Done") for s in statuses), statuses
    first, last = np.mean(rss[:5]), np.mean(rss[-5:])
    print(f"server RSS (MiB) after each of 20 requests: {[round(r / 1024) for r in rss]}")
    assert last <= 1.15 * first, f"RSS grew from {first / 1024:.0f} to {last / 1024:.0f} MiB"
    requests = list(server.tmp.glob("reflectdepth-serve-*/gradio/requests/*"))
    assert 0 < len(requests) <= serve_request.KEEP_REQUESTS
    assert server.stop() == 0, server.log.read_text()
    assert "stopped" in server.log.read_text()
    assert not list(server.tmp.iterdir()), "temporary files left behind"
    assert not list(server.cwd.iterdir()), "files left in the working folder"


def test_serve_without_gradio_prints_the_hint(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "gradio", None)  # import gradio -> ImportError
    assert not serve.gradio_available()
    assert cli.main(["serve", "--port", "7999"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "pip install 'reflectdepth[web]'" in err


def test_plane_summary_pitch_roll_and_camera_K(tmp_path):
    pitch, roll = np.radians(-8.0), np.radians(2.0)
    normal = np.array([np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch), -np.sin(pitch)])

    class Pred:
        unit, unit_description, distance = "m", "metres", 2.5
        plane_source, level_source, plane_checks = "reflection", "stereo", []

    Pred.normal = normal
    plane = serve_request.plane_summary(Pred())
    assert plane["pitch_deg"] == pytest.approx(-8.0) and plane["roll_deg"] == pytest.approx(2.0)
    path = tmp_path / "p.png"
    io.write_image_png(path, water_photo(1, 64, 32))
    K, source = serve_request.camera_K(path, 64, 32, None, "50, 40")
    assert K[0, 0] == 50 and K[1, 1] == 40 and K[0, 2] == 31.5 and "given" in source
    K, source = serve_request.camera_K(path, 64, 32, 90.0, "")
    assert K[0, 0] == pytest.approx(32.0) and source.startswith("fov")
    with pytest.raises(serve_request.UserError, match="fx"):
        serve_request.camera_K(path, 64, 32, None, "1 2 3")
