"""The progress line of a scenario run, lockstep or real time."""

from __future__ import annotations

import math
import sys
import time


class Progress:
    """One updating line on a terminal; a line every few seconds into a log."""

    def __init__(self, prefix: str, total_s: float, enabled: bool = True) -> None:
        self.prefix, self.total_s, self.enabled = prefix, total_s, enabled
        self.tty = sys.stderr.isatty()
        self._last = -math.inf

    def due(self, t_s: float) -> bool:
        """Whether ``update(t_s)`` would write a line now (so its ``extra`` is worth making)."""
        if not self.enabled:
            return False
        return self.tty or time.monotonic() - self._last >= 5.0 or t_s >= self.total_s

    def update(self, t_s: float, extra: str = "") -> None:
        if not self.due(t_s):
            return
        now = time.monotonic()
        self._last = now
        end = "\r" if self.tty else "\n"
        sys.stderr.write(f"{self.prefix} t = {t_s:6.1f} / {self.total_s:.1f} s  {extra}   {end}")
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
