"""Run a producer one step ahead on a thread: decoding the next video frame while
the current one is ray cast. Both sides spend their time in OpenCV, Embree or
numpy, which release the GIL, so on two cores they overlap."""
from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")
_END = object()


def prefetch(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    """The items of `items`, produced on a background thread at most `depth` ahead.
    An exception of the producer is raised here, at the item where it happened; a
    consumer that stops early stops the producer too."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for x in items:
                if not put((True, x)):
                    return
        except BaseException as err:    # noqa: BLE001  (handed to the consumer)
            put((False, err))
            return
        put((True, _END))

    th = threading.Thread(target=produce, name="prefetch", daemon=True)
    th.start()
    try:
        while True:
            ok, x = q.get()
            if not ok:
                raise x
            if x is _END:
                return
            yield x
    finally:
        stop.set()
        th.join()
