"""Wrench alignment: interpolation, skew, waiting, out-of-order and duplicate samples."""

import pytest

from services.estimator.alignment import Aligned, Lookup, WrenchBuffer, WrenchSample

MS = 1_000_000


def _s(seq, t_ms, fx, valid=True):
    return WrenchSample(int(t_ms * MS), seq, (fx, 2 * fx, -1.0), (0.0, 0.0, 0.0), valid)


def _found(b: WrenchBuffer, stamp_ns: int, extrapolate: bool = False) -> Aligned:
    """The wrench a lookup that must succeed finds."""
    status, w = b.lookup(stamp_ns, extrapolate=extrapolate)
    assert status is Lookup.OK and w is not None, status
    return w


def test_interpolates_between_neighbours():
    b = WrenchBuffer(max_skew_ns=5 * MS)
    b.add(_s(0, 10, 1.0))
    b.add(_s(1, 12, 3.0))
    w = _found(b, int(10.5 * MS))
    assert w.force_n == pytest.approx((1.5, 3.0, -1.0))
    assert w.skew_ns == int(1.5 * MS)


def test_exact_stamp_and_wait_and_too_old():
    b = WrenchBuffer(capacity=3)
    for i in range(5):
        b.add(_s(i, 10 + 2 * i, float(i)))
    assert _found(b, 14 * MS).force_n[0] == 2.0
    assert b.lookup(19 * MS)[0] is Lookup.WAIT
    assert b.lookup(11 * MS)[0] is Lookup.TOO_OLD  # capacity 3 keeps 14, 16, 18
    assert WrenchBuffer().lookup(0)[0] is Lookup.EMPTY


def test_skew_exceeded_and_invalid_neighbour():
    b = WrenchBuffer(max_skew_ns=5 * MS)
    b.add(_s(0, 0, 0.0))
    b.add(_s(1, 20, 1.0))
    assert b.lookup(10 * MS)[0] is Lookup.NO_SAMPLE_NEAR
    b.add(_s(2, 22, 1.0, valid=False))
    assert b.lookup(21 * MS)[0] is Lookup.INVALID_SAMPLE


def test_out_of_order_and_duplicates():
    b = WrenchBuffer()
    b.add(_s(0, 10, 0.0))
    b.add(_s(2, 14, 4.0))
    assert b.add(_s(1, 12, 2.0))  # late but in place
    assert b.out_of_order == 1
    assert not b.add(_s(1, 12, 2.0))  # same seq
    assert not b.add(_s(7, 14, 9.0))  # same stamp
    assert b.duplicates == 2
    assert _found(b, 13 * MS).force_n[0] == pytest.approx(3.0)


def test_extrapolation_extends_the_recent_line_and_never_beats_interpolation():
    b = WrenchBuffer(max_skew_ns=5 * MS)
    b.add(_s(0, 8, 0.0))
    b.add(_s(1, 10, 1.0))
    b.add(_s(2, 12, 2.0))  # a ramp of 0.5 per ms
    assert b.lookup(13 * MS)[0] is Lookup.WAIT  # the default waits for the sample after
    w = _found(b, 13 * MS, extrapolate=True)
    assert w.force_n == pytest.approx((2.5, 5.0, -1.0))  # on the line, not held at 2.0
    assert w.skew_ns == 1 * MS  # the newest sample's age
    # only the samples of the last max_skew count: from 13.5 ms, the one at 8 ms is out
    off = WrenchBuffer(max_skew_ns=5 * MS)
    for i, (t, fx) in enumerate([(8, 100.0), (10, 1.0), (12, 2.0)]):
        off.add(_s(i, t, fx))
    assert _found(off, int(13.5 * MS), extrapolate=True).force_n[0] == pytest.approx(2.75)
    assert _found(b, 11 * MS, extrapolate=True).force_n[0] == pytest.approx(1.5)  # bracketed: interpolated
    lone = WrenchBuffer(max_skew_ns=5 * MS)
    lone.add(_s(0, 0, 1.0))
    lone.add(_s(1, 10, 1.0))
    assert lone.lookup(12 * MS, extrapolate=True)[0] is Lookup.WAIT  # one sample in the window: no trend
    b.add(_s(3, 13, 5.0, valid=False))
    assert b.lookup(14 * MS, extrapolate=True)[0] is Lookup.INVALID_SAMPLE
    assert WrenchBuffer().lookup(0, extrapolate=True)[0] is Lookup.EMPTY


def _ramp_buffer(rate_n_per_s: float, n: int = 20, period_ns: int = 2_000_000) -> WrenchBuffer:
    buf = WrenchBuffer(max_skew_ns=5_000_000)
    for i in range(n):
        t = i * period_ns
        f = rate_n_per_s * t * 1e-9
        buf.add(WrenchSample(t, i, (0.6 * f, 0.8 * f, -5.0), (0.0, 0.0, 0.0), True))
    return buf


def test_load_rate_is_the_tangential_load_slope_around_the_stamp():
    buf = _ramp_buffer(6.85)
    assert buf.load_rate(15_000_000) == pytest.approx(6.85, rel=1e-9)  # between samples
    assert buf.load_rate(16_000_000) == pytest.approx(6.85, rel=1e-9)  # on one
    assert buf.load_rate(39_000_000) == pytest.approx(6.85, rel=1e-9)  # past the newest (extrapolation)
    assert buf.load_rate(60_000_000) == 0.0  # no sample within max_skew
    assert WrenchBuffer().load_rate(0) == 0.0


def test_load_rate_uses_no_sample_after_the_one_the_lookup_needs():
    buf = _ramp_buffer(2.0, n=9)  # samples at 0..16 ms
    before = buf.load_rate(15_000_000)
    # a step after the sample at 16 ms: an interpolated estimate at 15 ms was resolved
    # by then, and must come out the same whether this sample arrived or not
    buf.add(WrenchSample(18_000_000, 100, (0.0, 50.0, -5.0), (0.0, 0.0, 0.0), True))
    assert buf.load_rate(15_000_000) == before == pytest.approx(2.0, rel=1e-9)


def test_load_rate_skips_invalid_samples():
    buf = _ramp_buffer(2.0, n=5)  # samples at 0, 2, 4, 6, 8 ms
    buf.add(WrenchSample(9_000_000, 100, (0.0, 99.0, -5.0), (0.0, 0.0, 0.0), False))
    assert buf.load_rate(9_000_000) == pytest.approx(2.0, rel=1e-9)


def test_between_takes_the_valid_samples_strictly_inside_from_either_end():
    buf = WrenchBuffer(capacity=50, max_skew_ns=5)
    for i in range(60):  # the first ten pushed out by the capacity
        buf.add(WrenchSample(i * 10, i, (float(i), 0.0, 0.0), (0.0, 0.0, 0.0), valid=i % 7 != 0))
    held = list(buf._samples)
    for after_ns in range(-5, 610, 15):
        for before_ns in range(-5, 610, 35):
            want = [s for s in held if after_ns < s.stamp_ns < before_ns and s.valid]
            assert buf.between(after_ns, before_ns) == want
    assert [s.seq for s in buf.between(540, 600)] == [55, 57, 58, 59]  # 56 invalid
