"""Wrench alignment: interpolation, skew, waiting, out-of-order and duplicate samples."""

import pytest

from services.estimator.alignment import Lookup, WrenchBuffer, WrenchSample

MS = 1_000_000


def _s(seq, t_ms, fx, valid=True):
    return WrenchSample(int(t_ms * MS), seq, (fx, 2 * fx, -1.0), (0.0, 0.0, 0.0), valid)


def test_interpolates_between_neighbours():
    b = WrenchBuffer(max_skew_ns=5 * MS)
    b.add(_s(0, 10, 1.0))
    b.add(_s(1, 12, 3.0))
    status, w = b.lookup(int(10.5 * MS))
    assert status is Lookup.OK
    assert w.force_n == pytest.approx((1.5, 3.0, -1.0))
    assert w.skew_ns == int(1.5 * MS)


def test_exact_stamp_and_wait_and_too_old():
    b = WrenchBuffer(capacity=3)
    for i in range(5):
        b.add(_s(i, 10 + 2 * i, float(i)))
    assert b.lookup(14 * MS)[1].force_n[0] == 2.0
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
    assert b.lookup(13 * MS)[1].force_n[0] == pytest.approx(3.0)
