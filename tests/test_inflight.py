"""Two predictions in flight (reflectdepth.inflight): results in order, bounded concurrency,
the same files as one at a time, and errors reported in order."""

import concurrent.futures
import threading
import time

import numpy as np
import pytest

from reflectdepth import inflight, io, lean, outputs
from reflectdepth.data.synth import render_scene
from reflectdepth.errors import UserError
from reflectdepth.predictor import Predictor


def test_in_order_keeps_the_order_and_at_most_depth_calls_running():
    running, peak, lock = [0], [0], threading.Lock()
    pulled = []

    def work(i):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.02 * (3 - i % 3))  # later items finish first
        with lock:
            running[0] -= 1
        return i * i

    def items():
        for i in range(7):
            pulled.append(i)
            yield i

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        got = []
        for item, future in inflight.in_order(pool, work, items(), 2):
            got.append((item, future.result()))
            assert len(pulled) <= item + 2  # the items are pulled only as calls start
    assert got == [(i, i * i) for i in range(7)]
    assert peak[0] == 2


def test_depth_one_runs_in_the_callers_thread_and_hands_errors_over():
    def work(i):
        if i == 2:
            raise UserError("bad item")
        return threading.get_ident()

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        got = list(inflight.in_order(pool, work, range(4), 1))
    assert [item for item, _ in got] == [0, 1, 2, 3]
    assert {f.result() for i, f in got if i != 2} == {threading.get_ident()}
    with pytest.raises(UserError, match="bad item"):
        got[2][1].result()


def test_parallel_calls_of_each_predictor(tiny_model, tmp_path, monkeypatch):
    monkeypatch.setenv(lean.CACHE_ENV, str(tmp_path / "cache"))
    fast = lean.LeanPredictor.from_weights(tiny_model)
    assert inflight.parallel_calls(fast) == 2
    assert inflight.parallel_calls(fast, refine_steps=5) == 1  # refinement: one at a time
    assert inflight.parallel_calls(Predictor.from_weights(tiny_model)) == 1


def test_two_in_flight_write_the_same_files_as_one_at_a_time(tiny_model, tmp_path, monkeypatch):
    monkeypatch.setenv(lean.CACHE_ENV, str(tmp_path / "cache"))
    (tmp_path / "in").mkdir()
    for i in range(5):
        io.write_image_png(tmp_path / "in" / f"p{i}.png", render_scene(i, 96, 48).rgb)
    files = sorted((tmp_path / "in").glob("*.png"))
    predictor = lean.LeanPredictor.from_weights(tiny_model)
    outputs.predict_files(predictor, files, tmp_path / "two", outputs="depth,json")
    monkeypatch.setattr(lean.LeanPredictor, "parallel_calls", 1)
    outputs.predict_files(predictor, files, tmp_path / "one", outputs="depth,json")
    for f in files:
        a = np.load(tmp_path / "two" / f"{f.stem}_depth.npy")
        b = np.load(tmp_path / "one" / f"{f.stem}_depth.npy")
        assert np.array_equal(a, b), f.name


class _SlowFirst:
    """A predictor that takes two calls at once, is slow on the first photo and refuses
    the third."""

    parallel_calls = 2

    def __init__(self):
        self.inner = None

    def predict(self, image, K=None, mask=None, **_):
        if image[0, 0, 0] == 2:
            raise UserError("photo 2 is bad")
        if image[0, 0, 0] == 0:
            time.sleep(0.1)
        return self.inner.predict(image, K=K, mask=mask)

    def describe(self):
        return self.inner.describe()


@pytest.mark.parametrize("skip_bad", [True, False])
def test_errors_come_back_in_file_order(tiny_model, tmp_path, monkeypatch, skip_bad):
    monkeypatch.setenv(lean.CACHE_ENV, str(tmp_path / "cache"))
    slow = _SlowFirst()
    slow.inner = lean.LeanPredictor.from_weights(tiny_model)
    (tmp_path / "in").mkdir()
    for i in range(4):
        rgb = render_scene(i, 96, 48).rgb.copy()
        rgb[0, 0, 0] = i
        io.write_image_png(tmp_path / "in" / f"p{i}.png", rgb)
    files = sorted((tmp_path / "in").glob("*.png"))
    skipped = []
    if not skip_bad:
        with pytest.raises(UserError, match="photo 2 is bad"):
            outputs.predict_files(slow, files, tmp_path / "out", outputs="json")
        return
    written, failures = outputs.predict_files(
        slow, files, tmp_path / "out", outputs="json", skip_bad=True,
        on_skip=lambda path, message: skipped.append(path.name),
    )  # fmt: skip
    assert [p["json"].name for p in written] == ["p0.json", "p1.json", "p3.json"]
    assert [(p.name, m) for p, m in failures] == [("p2.png", "photo 2 is bad")]
    assert skipped == ["p2.png"]
