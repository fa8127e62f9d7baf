"""Several ``predict`` calls in flight, results in order: the loops of ``predict`` over
photos (:func:`reflectdepth.outputs.predict_files`) and over a video's frames
(:func:`reflectdepth.video.predict_video`).

One call of the torch-free predictor cannot fill two cores: its reflection SIFT runs in one
thread beside the networks, and the stereo and the fusion are partly single-threaded. With
a second call in flight the other core takes up the slack (measured on the 2-core box: 217
→ 191 ms a 512x256 photo, the same depths bit for bit). A predictor says how many calls its
``predict`` takes at once with ``parallel_calls`` (default 1: the torch predictor, and any
call that refines, which trains in torch, run one at a time).
"""

from __future__ import annotations

import collections
import concurrent.futures
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def parallel_calls(predictor: Any, refine_steps: int = 0) -> int:
    """How many ``predictor.predict`` calls may run at once (>= 1; 1 when refining)."""
    if refine_steps:
        return 1
    return max(1, int(getattr(predictor, "parallel_calls", 1)))


def in_order(
    pool: concurrent.futures.Executor,
    fn: Callable[[T], R],
    items: Iterable[T],
    depth: int,
) -> Iterator[tuple[T, concurrent.futures.Future[R]]]:
    """``(item, future of fn(item))`` in the order of ``items``, with up to ``depth`` calls
    submitted to ``pool`` ahead of the one the caller waits for. ``items`` is pulled only as
    calls are submitted, so a lazy iterator (frames being decoded) stays just ahead.

    ``depth`` 1 calls ``fn`` in the caller's own thread as each item is pulled (its future
    already done), so Ctrl-C stops a long call (``--refine``) at once, as a plain loop
    would."""
    if depth <= 1:
        for item in items:
            done: concurrent.futures.Future[R] = concurrent.futures.Future()
            try:
                done.set_result(fn(item))
            except Exception as exc:  # noqa: BLE001 - handed to the caller, as a pool would
                done.set_exception(exc)
            yield item, done
        return
    queue: collections.deque[tuple[T, concurrent.futures.Future[R]]] = collections.deque()
    for item in items:
        queue.append((item, pool.submit(fn, item)))
        if len(queue) >= depth:
            yield queue.popleft()
    while queue:
        yield queue.popleft()
