"""Pacing for the benchmarks' publishers."""

from __future__ import annotations

import time
from collections.abc import Iterator


def paced(rate_hz: float, count: int) -> Iterator[int]:
    """Yield 0..count-1 on absolute deadlines of 1/rate_hz (a late one is not made up)."""
    period_ns = round(1e9 / rate_hz)
    next_ns = time.monotonic_ns()
    for i in range(count):
        yield i
        next_ns += period_ns
        delay_ns = next_ns - time.monotonic_ns()
        if delay_ns > 0:
            time.sleep(delay_ns / 1e9)
        else:
            next_ns = time.monotonic_ns()
