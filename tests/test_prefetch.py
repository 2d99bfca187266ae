import threading
import time

import pytest

from crossview.errors import InputError
from crossview.prefetch import prefetch


def test_items_come_in_order_and_the_producer_runs_ahead_on_another_thread():
    where = []

    def produce():
        for i in range(20):
            where.append(threading.current_thread().name)
            yield i

    assert list(prefetch(produce())) == list(range(20))
    assert set(where) == {"prefetch"}


def test_a_producer_error_arrives_at_its_item():
    def produce():
        yield 1
        yield 2
        raise InputError("frame 3 does not decode", "v.mp4")

    got = []
    with pytest.raises(InputError, match="frame 3"):
        for x in prefetch(produce()):
            got.append(x)
    assert got == [1, 2]


def test_stopping_early_stops_the_producer():
    made = []

    def produce():
        for i in range(10_000):
            made.append(i)
            yield i

    for x in prefetch(produce(), depth=2):
        if x == 3:
            break
    time.sleep(0.3)
    assert len(made) <= 3 + 2 + 2       # consumed, queued, one in hand
    assert not any(t.name == "prefetch" for t in threading.enumerate())
