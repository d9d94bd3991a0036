"""Time alignment of the wrench stream to frame stamps.

A bounded buffer of wrench samples ordered by ``stamp_ns``. The wrench at a
frame's capture time is interpolated linearly between the two samples around
it; both must lie within ``max_skew_ns`` of the frame. With ``extrapolate`` a
time beyond the newest sample is not waited for: the least-squares line
through the samples of the last ``max_skew_ns`` before it (at least two) is
extended to it. A hold of the newest sample would not do: alpha, about
delta / f_l, spans only 2/3..1 over all of phi, so a load 0.7 % off (a 4 ms old
sample on the 1.6 N/s ramp of tests/services/pipeline) moves phi by 0.036 at
phi 0.2; the line has no such bias on a ramp. It extends the sensor's noise
too: with two samples, by up to 2.2 times at one period past the newest.
Out-of-order samples are inserted in place; a duplicate (same stamp, or same
seq as one already held) is ignored and counted.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum


@dataclass(frozen=True)
class WrenchSample:
    """One wrench measurement, SI units; ``valid`` as the force service said."""

    stamp_ns: int
    seq: int
    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    valid: bool


class Lookup(Enum):
    """Outcome of looking up the wrench at a time."""

    OK = "ok"
    WAIT = "wait"  # the buffer has not reached that time yet
    TOO_OLD = "too_old"  # older than the oldest sample held
    NO_SAMPLE_NEAR = "wrench_skew_exceeded"  # a neighbour is farther than max_skew
    INVALID_SAMPLE = "wrench_invalid"  # a neighbour was flagged invalid by the sensor
    EMPTY = "no_wrench"


@dataclass(frozen=True)
class Aligned:
    """The wrench interpolated at a time, and the larger distance to its neighbours."""

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    skew_ns: int


class WrenchBuffer:
    """Bounded, stamp-ordered wrench samples with linear interpolation."""

    def __init__(self, capacity: int = 4096, max_skew_ns: int = 5_000_000) -> None:
        if capacity < 2:
            raise ValueError(f"capacity = {capacity}: must be >= 2")
        if max_skew_ns <= 0:
            raise ValueError(f"max_skew_ns = {max_skew_ns}: must be > 0")
        self.capacity = capacity
        self.max_skew_ns = max_skew_ns
        self._stamps: deque[int] = deque()
        self._samples: deque[WrenchSample] = deque()
        self._recent_seqs: deque[int] = deque(maxlen=64)
        self.duplicates = 0
        self.out_of_order = 0

    def __len__(self) -> int:
        return len(self._samples)

    def add(self, sample: WrenchSample) -> bool:
        """Insert a sample; False (and counted) when it duplicates one already held."""
        if sample.seq in self._recent_seqs:
            self.duplicates += 1
            return False
        stamps = self._stamps
        if not stamps or sample.stamp_ns > stamps[-1]:
            stamps.append(sample.stamp_ns)
            self._samples.append(sample)
        else:
            i = bisect.bisect_left(stamps, sample.stamp_ns)
            if i < len(stamps) and stamps[i] == sample.stamp_ns:
                self.duplicates += 1
                return False
            if i == 0 and len(stamps) >= self.capacity:
                return False  # older than everything held and no room: useless
            self.out_of_order += 1
            stamps.insert(i, sample.stamp_ns)
            self._samples.insert(i, sample)
        self._recent_seqs.append(sample.seq)
        while len(stamps) > self.capacity:
            stamps.popleft()
            self._samples.popleft()
        return True

    def lookup(self, stamp_ns: int, extrapolate: bool = False) -> tuple[Lookup, Aligned | None]:
        """The wrench at ``stamp_ns``, or why not. With ``extrapolate``, a time past
        the newest sample gets the line through the samples of the last
        ``max_skew_ns`` before it, if there are two or more (skew: the newest's age)."""
        stamps = self._stamps
        if not stamps:
            return Lookup.EMPTY, None
        if stamp_ns > stamps[-1]:
            return self._extrapolate(stamp_ns) if extrapolate else (Lookup.WAIT, None)
        if stamp_ns < stamps[0]:
            return Lookup.TOO_OLD, None
        i = bisect.bisect_left(stamps, stamp_ns)
        after = self._samples[i]
        if stamps[i] == stamp_ns:
            if not after.valid:
                return Lookup.INVALID_SAMPLE, None
            return Lookup.OK, Aligned(after.force_n, after.torque_nm, 0)
        before = self._samples[i - 1]
        skew = max(stamp_ns - before.stamp_ns, after.stamp_ns - stamp_ns)
        if skew > self.max_skew_ns:
            return Lookup.NO_SAMPLE_NEAR, None
        if not (before.valid and after.valid):
            return Lookup.INVALID_SAMPLE, None
        w = (stamp_ns - before.stamp_ns) / (after.stamp_ns - before.stamp_ns)
        return Lookup.OK, _blend(before, after, w, skew)

    def between(self, after_ns: int, before_ns: int) -> list[WrenchSample]:
        """The valid samples with after_ns < stamp < before_ns, in stamp order."""
        stamps, samples = self._stamps, self._samples
        lo = bisect.bisect_right(stamps, after_ns)
        hi = bisect.bisect_left(stamps, before_ns)
        n = len(samples)
        if lo <= n - hi:
            return [s for s in itertools.islice(samples, lo, hi) if s.valid]
        # nearer the newest end (a frame's span, the usual case): islice walks a deque
        # from where it starts, so walk it from that end
        newest_first = [s for s in itertools.islice(reversed(samples), n - hi, n - lo) if s.valid]
        newest_first.reverse()
        return newest_first

    def load_rate(self, stamp_ns: int) -> float:
        """|d f_l / dt| at ``stamp_ns``, N/s (f_l the tangential force, the norm of x
        and y): the slope between the oldest valid sample within ``max_skew_ns`` before
        the stamp and the first valid one at or after it (the newest, when none is yet).
        The samples a lookup at the stamp used, no later ones, so the result does not
        depend on when later samples arrived. 0.0 without two such samples."""
        stamps = self._stamps
        if len(stamps) < 2:
            return 0.0
        lo = bisect.bisect_left(stamps, stamp_ns - self.max_skew_ns)
        hi = min(bisect.bisect_left(stamps, stamp_ns), len(stamps) - 1)
        samples = self._samples
        while lo < hi and not samples[lo].valid:
            lo += 1
        while hi > lo and not samples[hi].valid:
            hi -= 1
        if hi <= lo:
            return 0.0
        first, last = samples[lo], samples[hi]
        df = math.hypot(last.force_n[0], last.force_n[1]) - math.hypot(first.force_n[0], first.force_n[1])
        return abs(df) / ((last.stamp_ns - first.stamp_ns) * 1e-9)

    def _extrapolate(self, stamp_ns: int) -> tuple[Lookup, Aligned | None]:
        window = []
        for sample in reversed(self._samples):
            if stamp_ns - sample.stamp_ns > self.max_skew_ns:
                break
            window.append(sample)
        if len(window) < 2:
            return Lookup.WAIT, None  # no trend to extend: wait for the sample after
        if not all(s.valid for s in window):
            return Lookup.INVALID_SAMPLE, None
        t = [(s.stamp_ns - stamp_ns) * 1e-9 for s in window]
        t_mean = sum(t) / len(t)
        stt = sum((ti - t_mean) ** 2 for ti in t)

        def at_stamp(values: list[float]) -> float:
            mean = sum(values) / len(values)
            slope = sum((ti - t_mean) * (v - mean) for ti, v in zip(t, values, strict=True)) / stt
            return mean - slope * t_mean  # the line at t = 0, the stamp

        force = _vec3(at_stamp([s.force_n[k] for s in window]) for k in range(3))
        torque = _vec3(at_stamp([s.torque_nm[k] for s in window]) for k in range(3))
        return Lookup.OK, Aligned(force, torque, stamp_ns - window[0].stamp_ns)


def _blend(before: WrenchSample, after: WrenchSample, w: float, skew: int) -> Aligned:
    force = _vec3(b + w * (a - b) for b, a in zip(before.force_n, after.force_n, strict=True))
    torque = _vec3(b + w * (a - b) for b, a in zip(before.torque_nm, after.torque_nm, strict=True))
    return Aligned(force, torque, skew)


def _vec3(values: Iterable[float]) -> tuple[float, float, float]:
    x, y, z = values  # ValueError unless exactly three
    return x, y, z
