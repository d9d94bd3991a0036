"""common.children.StopRequest: a stop flag a signal handler can set while the main
thread waits on it."""

from __future__ import annotations

import signal
import time

from common.children import StopRequest


def test_a_signal_handler_ends_a_wait_on_the_main_thread() -> None:
    stop = StopRequest()
    previous = signal.signal(signal.SIGALRM, lambda signum, frame: stop.set())
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.1)  # the handler runs inside stop.wait()
        t0 = time.monotonic()
        assert stop.wait(10.0) is True
        assert time.monotonic() - t0 < 2.0
        assert stop.is_set()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def test_wait_times_out_unset() -> None:
    stop = StopRequest(poll_s=0.01)
    t0 = time.monotonic()
    assert stop.wait(0.05) is False
    assert 0.04 <= time.monotonic() - t0 < 1.0
    assert not stop.is_set()
