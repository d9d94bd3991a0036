"""Time alignment of the wrench stream to frame stamps.

A bounded buffer of wrench samples ordered by ``stamp_ns``. The wrench at a
frame's capture time is interpolated linearly between the two samples around
it; both must lie within ``max_skew_ns`` of the frame. Out-of-order samples are
inserted in place; a duplicate (same stamp, or same seq as one already held) is
ignored and counted.
"""

from __future__ import annotations

import bisect
from collections import deque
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

    def lookup(self, stamp_ns: int) -> tuple[Lookup, Aligned | None]:
        """The wrench at ``stamp_ns``, or why not."""
        stamps = self._stamps
        if not stamps:
            return Lookup.EMPTY, None
        if stamp_ns > stamps[-1]:
            return Lookup.WAIT, None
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
        force = tuple(b + w * (a - b) for b, a in zip(before.force_n, after.force_n, strict=True))
        torque = tuple(b + w * (a - b) for b, a in zip(before.torque_nm, after.torque_nm, strict=True))
        return Lookup.OK, Aligned(force, torque, skew)  # type: ignore[arg-type]
