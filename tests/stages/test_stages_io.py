"""`stages._io.imap_frames`: results in input order, one backend per thread, bounded lookahead."""

import threading
import time

import pytest

from stages._io import imap_frames


def _run(threads, n=40, lookahead=None, consume_delay=0.0):
    lock = threading.Lock()
    started, states = [], []

    def make_state():
        with lock:
            states.append(threading.get_ident())
        return threading.get_ident()

    def fn(state, item):
        assert state == threading.get_ident()  # each thread uses its own backend
        with lock:
            started.append(item)
        return item * item

    out, ahead = [], []
    for k, value in enumerate(imap_frames(fn, range(n), threads, make_state, "test", False, lookahead=lookahead)):
        time.sleep(consume_delay)
        with lock:
            ahead.append(len(started) - (k + 1))  # computed but not yet consumed
        out.append(value)
    return out, ahead, states


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_results_come_back_in_order(threads):
    out, _, states = _run(threads)
    assert out == [i * i for i in range(40)]
    assert len(states) == len(set(states)) <= max(threads, 1)


def test_lookahead_bounds_what_waits_in_memory():
    # a slow consumer: the pool must not race ahead by more than the window
    _, ahead, _ = _run(2, n=30, lookahead=4, consume_delay=0.002)
    assert max(ahead) <= 4


def test_an_error_in_one_item_surfaces_and_stops_the_pool():
    def fn(_, item):
        if item == 5:
            raise RuntimeError("bad frame 5")
        return item

    gen = imap_frames(fn, range(100), 2, lambda: None, "test", False)
    got = []
    with pytest.raises(RuntimeError, match="bad frame 5"):
        for v in gen:
            got.append(v)
    assert got == [0, 1, 2, 3, 4]
