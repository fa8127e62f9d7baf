"""``reflectdepth serve``: a local web page (Gradio) that predicts one photo at a time.

A server's life:

* **start** — the predictor (the one ``predict`` builds for the same flags) is built once, in a
  background thread, while Gradio imports and the page starts answering; the first request
  waits for it. Refinement steps build the torch predictor once, on first use.
* **a request** — :func:`reflectdepth.serve_request.run_request`: checks, intrinsics, the
  prediction and what the page shows (the water mask over the photo, the colour depth with
  its colour bar, the plane, a 3D view of the point cloud, the depth ``.npy``, PLY and JSON
  to download, the time of each stage).
* **files** — one temporary folder per server (``reflectdepth-serve-*`` in ``$TMPDIR``, which
  the server's own temporary files then use too) holds Gradio's cache (uploads, examples) and
  the requests' outputs, which are bounded (:mod:`reflectdepth.serve_request`); it goes on exit.
* **load** — requests queue and run one at a time (``default_concurrency_limit=1``, at most
  :data:`QUEUE_SIZE` waiting); a bad file is an error on the page and the next request runs.
  Uploads above :data:`~reflectdepth.serve_request.MAX_UPLOAD_BYTES` are refused by the
  upload itself.
* **stop** — SIGINT (Ctrl-C) or SIGTERM closes the server and removes the folder (exit 130 / 0).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from reflectdepth.errors import UserError
from reflectdepth.serve_request import EXAMPLES, MAX_REFINE, Session, run_request

INSTALL_HINT = "the web page needs gradio: pip install 'reflectdepth[web]'"
QUEUE_SIZE = 32


def gradio_available() -> bool:
    """Whether ``import gradio`` can work, without importing it (~5 s)."""
    try:
        return importlib.util.find_spec("gradio") is not None
    except (ImportError, ValueError):  # ValueError: sys.modules["gradio"] is None
        return False


def timing_markdown(times: dict[str, float]) -> str:
    """The timing panel's text: one table row per stage."""
    rows = "\n".join(f"| {stage} | {seconds:.3f} |" for stage, seconds in times.items())
    return f"| stage | seconds |\n|---|---:|\n{rows}"


def build_app(session: Session, log: Callable[[str], None] = print) -> Any:
    """The page's Gradio Blocks, queued (Gradio is imported here). ``GRADIO_TEMP_DIR`` must
    point to ``session.cache`` first: files already there are served without a copy."""
    import gradio as gr

    examples = []
    (session.cache / "examples").mkdir()
    meta = json.loads((EXAMPLES / "examples.json").read_text()) if EXAMPLES.is_dir() else {}
    for file, info in meta.items():
        copy = shutil.copy(EXAMPLES / file, session.cache / "examples" / file)
        examples.append([copy, info["fov_deg"], info["camera_height_m"]])
    tracker = gr.Progress(track_tqdm=True)  # also follows the refinement's tqdm bar

    def on_predict(photo, fov, intrinsics, height, refine, progress=tracker):  # noqa: ANN001
        try:
            out = run_request(session, photo, fov, intrinsics, height, refine, progress)
        except UserError as exc:
            log(f"reflectdepth serve: request refused: {exc}")
            raise gr.Error(
                str(exc), None, title="Cannot predict this photo", print_exception=False
            ) from None
        except Exception as exc:  # noqa: BLE001 - the server keeps serving
            traceback.print_exc(file=sys.stderr)
            raise gr.Error(f"internal error: {type(exc).__name__}: {exc}", None) from None
        total, unit, points = out["times"]["total"], out["unit"], out["points"]
        status = f"Done in {total:.2f} s: depth in {unit}, {points} points in the 3D view."
        depth = gr.Image(out["depth_png"], label=f"depth [{out['unit']}]")
        view = gr.Model3D(out["view"], camera_position=out["camera"])
        return (status, out["overlay"], depth, out["plane_text"], view, out["downloads"],
                timing_markdown(out["times"]))  # fmt: skip

    with gr.Blocks(title="reflectdepth", analytics_enabled=False, delete_cache=(600, 3600)) as demo:
        gr.Markdown(
            "## reflectdepth: the depth of a water scene from its reflection\nUpload a photo "
            "(or pick an example), then **Predict**. Field of view and intrinsics are optional "
            "(else the photo's EXIF focal length, else fx = 0.58 W); a camera height above the "
            "water gives depth in metres."
        )
        with gr.Row():
            with gr.Column(scale=1, min_width=320):
                photo = gr.Image(
                    label="photo", type="filepath", image_mode=None, sources=["upload"],
                    elem_id="photo",
                )  # fmt: skip
                # The handler gets the upload's path unopened: Gradio's own preprocessing would
                # fail on a broken file before the handler could say why.
                photo.preprocess = lambda payload: None if payload is None else payload.path
                with gr.Row():
                    fov = gr.Number(label="field of view (°)", info="horizontal", elem_id="fov")
                    intrinsics = gr.Textbox(
                        label="or fx, fy, cx, cy (px)",
                        info="fy, cx, cy optional",
                        elem_id="intrinsics",
                    )
                height = gr.Number(
                    label="camera height (m)",
                    info="above the water: depth in metres",
                    elem_id="height",
                )
                refine = gr.Slider(
                    0, MAX_REFINE, 0, step=10, label="refinement steps (torch; slow)"
                )
                button = gr.Button("Predict", variant="primary", elem_id="predict")
                gr.Examples(
                    examples, [photo, fov, height], label="examples (our generator, unseen seeds)"
                )
                status = gr.Markdown(elem_id="status")
            with gr.Column(scale=2):
                with gr.Row():
                    overlay = gr.Image(label="water mask", elem_id="overlay", interactive=False)
                    depth = gr.Image(label="depth", elem_id="depth", interactive=False)
                with gr.Row():
                    view = gr.Model3D(
                        label="point cloud (drag to turn)", elem_id="cloud", height=340,
                        display_mode="point_cloud", clear_color=(1, 1, 1, 1),
                    )  # fmt: skip
                    plane = gr.Markdown(elem_id="plane")
                with gr.Row():
                    files = gr.File(label="downloads", file_count="multiple", elem_id="downloads")
                    timing = gr.Markdown(elem_id="timing")
        outputs = [status, overlay, depth, plane, view, files, timing]
        button.click(
            on_predict, [photo, fov, intrinsics, height, refine], outputs, api_name="predict"
        )
    return demo.queue(default_concurrency_limit=1, max_size=QUEUE_SIZE)


def serve(
    load_predictor: Callable[[], Any],
    load_refiner: Callable[[], Any],
    host: str = "127.0.0.1",
    port: int = 7860,
    log: Callable[[str], None] = print,
) -> int:
    """Serve the page until SIGINT or SIGTERM: exit status 130 after SIGINT, 0 after SIGTERM;
    :class:`UserError` when the port is taken, the model's error when it fails to load."""
    stop, got = threading.Event(), []

    def on_signal(signum: int, frame: Any) -> None:
        got.append(signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    root = Path(tempfile.mkdtemp(prefix="reflectdepth-serve-"))
    (root / "tmp").mkdir()
    saved = {key: os.environ.get(key) for key in ("TMPDIR", "GRADIO_TEMP_DIR")}, tempfile.tempdir
    os.environ["TMPDIR"] = tempfile.tempdir = str(root / "tmp")  # onnxruntime's, torch's...
    session = demo = None
    ready = False
    try:
        session = Session(load_predictor, load_refiner, root)
        os.environ["GRADIO_TEMP_DIR"] = str(session.cache)
        os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
        demo = build_app(session, log)
        try:
            demo.launch(
                server_name=host, server_port=port, prevent_thread_lock=True, quiet=True,
                max_file_size=session.max_bytes, ssr_mode=False,
            )  # fmt: skip
        except OSError as exc:
            raise UserError(f"cannot listen on {host}:{port}: {str(exc).split('. ')[0]}") from None
        log(f"reflectdepth serve: http://{host}:{port} (Ctrl-C stops)")
        while not stop.wait(0.25):
            if session.loading.done() and session.loading.exception() is not None:
                raise session.loading.exception()
            if session.loading.done() and not ready:
                ready = True
                log(f"reflectdepth serve: model ready in {session.loading.result()[1]:.1f} s")
        return 130 if got[0] == signal.SIGINT else 0
    finally:
        if demo is not None:
            demo.close()
        if session is not None:
            session.close()
        shutil.rmtree(root, ignore_errors=True)
        tempfile.tempdir = saved[1]
        for key, value in saved[0].items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        for s, handler in previous.items():
            signal.signal(s, handler)
        if got:
            log("reflectdepth serve: stopped")
