"""Warm caches before a periodic message is due: ``--prewarm-ms``.

A service that handles a message every frame period (33 ms at 30 fps) and idles
in between finds its code and data evicted from the caches by the other
processes: the contact analysis then takes about twice as long as back to back,
and the Python around it up to ten times (``bench/test_vision.py``). A
``Prewarm`` learns the period from the arrivals (the median of the last
``INTERVALS`` intervals) and runs the service's warm-up function ``lead_ms``
before the next one is due, on the service thread. The function redoes the
newest message's work without publishing or changing state, so the outputs are
the same with or without it; it costs one more pass of that work per message.

Below ``MIN_PERIOD_MS`` the messages keep the caches warm themselves and
nothing is run.
"""

from __future__ import annotations

import itertools
import statistics
from collections import deque
from collections.abc import Callable

from common.errors import ConfigError
from common.runtime import Runtime, Timer

INTERVALS = 8  # arrival intervals whose median predicts the next arrival
MIN_PERIOD_MS = 10.0  # messages this close keep the caches warm: no prewarm
MAX_LEAD_MS = 100.0


def check_lead_ms(lead_ms: float) -> float:
    """``lead_ms`` if it is a valid ``--prewarm-ms`` (0: off), else ConfigError."""
    if not 0 <= lead_ms <= MAX_LEAD_MS:
        raise ConfigError(f"prewarm_ms = {lead_ms!r}: must be in [0, {MAX_LEAD_MS:g}] ms")
    return lead_ms


class Prewarm:
    """Calls ``warm`` ``lead_ms`` before the next arrival is due (see the module)."""

    def __init__(self, rt: Runtime, lead_ms: float, warm: Callable[[], None]) -> None:
        self._rt = rt
        self._lead_ns = check_lead_ms(lead_ms) * 1e6
        self._warm = warm
        self._arrivals: deque[int] = deque(maxlen=INTERVALS + 1)
        self._timer: Timer | None = None
        self.runs = 0

    def arrived(self, arrived_ns: int) -> None:
        """Note an arrival (its receipt, ``rt.now_ns()`` when its handler began) and arm
        the timer for the next; call it after the message's work is out."""
        if self._lead_ns <= 0:
            return
        self._arrivals.append(arrived_ns)
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if len(self._arrivals) < 3:
            return
        period_ns = statistics.median(b - a for a, b in itertools.pairwise(self._arrivals))
        if period_ns < MIN_PERIOD_MS * 1e6:
            return
        delay_ns = arrived_ns + period_ns - self._lead_ns - self._rt.now_ns()
        if delay_ns > 0:
            self._timer = self._rt.call_later(delay_ns * 1e-9, self._run)

    def _run(self) -> None:
        self._timer = None
        self.runs += 1
        self._warm()
