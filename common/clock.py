"""Stamps from the wrong clock: a bound on how far a message's stamp may stray.

Stamps are CLOCK_REALTIME nanoseconds (the contract). A frame or a wrench stamped
an hour ahead, by a host whose clock is wrong or a client that stamps in another
unit, must not become the newest sample: every later, rightly stamped message
would then look old. Such a message is rejected with a reason and counted, never
stored.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

#: how far from the receiver's clock a stamp may be, s: hosts synchronised by NTP
#: or PTP agree to milliseconds; a recording replayed in lockstep uses its own clock
MAX_STAMP_SKEW_S = 5.0

STAMP_IN_FUTURE = "stamp_in_future"
STAMP_TOO_OLD = "stamp_too_old"


def stamp_problem(stamp_ns: int, now_ns: int, max_skew_s: float = MAX_STAMP_SKEW_S) -> str | None:
    """``stamp_in_future`` or ``stamp_too_old`` when ``stamp_ns`` lies more than
    ``max_skew_s`` from ``now_ns``, else None."""
    bound_ns = int(max_skew_s * 1e9)
    if stamp_ns > now_ns + bound_ns:
        return STAMP_IN_FUTURE
    if stamp_ns < now_ns - bound_ns:
        return STAMP_TOO_OLD
    return None


class StampCheck:
    """A service's check of incoming stamps, per stream (``what``: "frame", "wrench").

    A stream's stamps are compared with the receiver's clock through the offset
    stamp - now, and a message is rejected when its offset lies more than
    ``max_skew_s`` from the stream's reference offset: at first 0 (the stamps are
    CLOCK_REALTIME, the same clock as ours), or the offset the stream keeps when it
    keeps one (``REANCHOR_AFTER`` messages in a row off the reference, none
    accepted between: a recording replayed with its own stamps, or a host whose
    clock stepped). So one frame an hour ahead among good ones is dropped, and a
    stream that is consistently elsewhere is taken, its offset reported (the skew
    the receiver sees: ``offsets_s``).

    Counts the rejected ones by what and why (``rejected``, e.g.
    ``{"frame:stamp_in_future": 3}``) and reports at most once a second through
    ``report`` (a runtime's ``report_error``: the status's last_error)."""

    REANCHOR_AFTER = 25
    #: messages per stream over which the least lag (receive time - stamp) is kept
    LAG_WINDOW = 500

    def __init__(self, max_skew_s: float = MAX_STAMP_SKEW_S) -> None:
        self.max_skew_s = max_skew_s
        self.rejected: dict[str, int] = {}
        self._reference_ns: dict[str, int] = {}
        self._off_run: dict[str, list[int]] = {}  # offsets of the messages rejected in a row
        self._reported_ns: int | None = None
        self._lags: dict[str, deque[int]] = {}

    @property
    def lags_s(self) -> dict[str, dict[str, float]]:
        """Per stream, receive time - stamp of the accepted messages, s: the least over
        the last ``LAG_WINDOW`` and the last. With the sender's clock ours, the least is
        the latency from stamp to here (positive, milliseconds); a negative one says the
        sender's clock runs ahead of this one by at least as much, a large one behind
        (two hosts without NTP or PTP). The stream's taken offset (``offsets_s``) is
        already out of it."""
        return {what: {"min_s": min(lags) * 1e-9, "last_s": lags[-1] * 1e-9}
                for what, lags in self._lags.items() if lags}

    @property
    def offsets_s(self) -> dict[str, float]:
        """Each stream's reference offset, stamp - now, s (0 while its clock is ours)."""
        return {what: ref * 1e-9 for what, ref in self._reference_ns.items()}

    def reject(self, what: str, stamp_ns: int, now_ns: int, report: Callable[[str], None]) -> bool:
        """True (counted, maybe reported) when the message's offset is off its stream's."""
        reference = self._reference_ns.get(what, 0)
        offset = stamp_ns - now_ns
        problem = stamp_problem(offset, reference, self.max_skew_s)
        if problem is None:
            self._off_run.pop(what, None)
            self._lags.setdefault(what, deque(maxlen=self.LAG_WINDOW)).append(reference - offset)
            return False
        run = self._off_run.setdefault(what, [])
        run.append(offset)
        if len(run) >= self.REANCHOR_AFTER and max(run) - min(run) <= int(2 * self.max_skew_s * 1e9):
            # the stream keeps to another clock: take it, and say so
            self._reference_ns[what] = run[-1]
            self._off_run.pop(what, None)
            report(f"{what}: the stamps keep {offset * 1e-9:+.3f} s from this clock; taken as the stream's "
                   "offset (a replayed recording, or a host's clock off: check NTP/PTP)")
            return False
        key = f"{what}:{problem}"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        if self._reported_ns is None or now_ns - self._reported_ns >= 1_000_000_000:
            self._reported_ns = now_ns
            report(f"{what} stamped {(offset - reference) * 1e-9:+.3f} s from its stream's clock: {problem} "
                   f"(rejected so far: {self.rejected})")
        return True
