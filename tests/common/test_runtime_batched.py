"""subscribe_raw's max_delay_s: samples that may wait for the service thread (the
recorder's subscription), on ZenohRuntime and on the in-process bus."""

from __future__ import annotations

import functools
import threading
from collections.abc import Sized

import pytest

from common import keys
from common.inprocess import InProcessBus
from common.messages import Wrench
from common.runtime import ZenohRuntime
from tests.conftest import loopback_config, wait_until

RIG = "rigbatch"


def _has(items: Sized, n: int) -> bool:
    return len(items) == n


def _wrench(i: int) -> Wrench:
    return Wrench(stamp_ns=i, force_n=(0.1 * i, 0.0, 1.0), torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)


def test_samples_that_may_wait_run_in_order_before_work_queued_after_them() -> None:
    """A call_soon behind samples that may wait a whole second wakes the service
    thread, and the samples run first, in the order they came."""
    order: list[object] = []
    with ZenohRuntime("solo", RIG, loopback_config(), status_period_s=None) as rt:
        rt.subscribe_raw(keys.full_key(RIG, "**"), lambda k, p, t: order.append(k), max_delay_s=1.0)
        for i in range(5):
            rt.publish(f"w/{i}", _wrench(i))
        wait_until(lambda: len(rt._queue) == 5, what="the five samples queued")
        rt.call_soon(lambda: order.append("call_soon"))
        rt.call_soon(rt.request_stop)
        assert rt.run() == 0
    assert order == [keys.full_key(RIG, f"w/{i}") for i in range(5)] + ["call_soon"]


def test_samples_that_may_wait_reach_the_handler_with_nothing_else_queued() -> None:
    got: list[tuple[str, int]] = []
    with ZenohRuntime("solo", RIG, loopback_config(), status_period_s=None) as rt:
        rt.subscribe_raw(keys.full_key(RIG, "w"), lambda k, p, t: got.append((k, t)), max_delay_s=0.05)
        thread = threading.Thread(target=rt.run, daemon=True)
        thread.start()
        for batch in range(3):  # each batch after the previous one ran: a fresh wake-up each
            for i in range(4):
                rt.publish("w", _wrench(4 * batch + i))
            wait_until(functools.partial(_has, got, 4 * batch + 4), what=f"batch {batch} delivered")
        rt.request_stop()
        thread.join(5)
        assert not thread.is_alive()
        assert rt.rates_hz()["in:w"] > 0  # counted as any sample
    assert [t for _, t in got] == sorted(t for _, t in got)


def test_a_full_queue_drops_the_oldest_samples_that_may_wait_and_counts() -> None:
    seqs: list[int] = []
    with ZenohRuntime("solo", RIG, loopback_config(), queue_size=3, status_period_s=None) as rt:
        rt.subscribe_raw(keys.full_key(RIG, "w"), lambda k, p, t: seqs.append(len(seqs)), max_delay_s=0.5)
        for i in range(5):
            rt.publish("w", _wrench(i))
        wait_until(lambda: rt.dropped == 2, what="two samples dropped")
        thread = threading.Thread(target=rt.run, daemon=True)
        thread.start()
        wait_until(lambda: len(seqs) == 3, what="the three samples kept")
        rt.request_stop()
        thread.join(5)
        assert rt.dropped == 2


@pytest.mark.parametrize("max_delay_s", [-0.01, 1.5, float("nan")])
def test_a_delay_outside_0_to_1_s_is_refused(max_delay_s: float) -> None:
    with (
        ZenohRuntime("solo", RIG, loopback_config(), status_period_s=None) as rt,
        pytest.raises(ValueError, match="max_delay_s"),
    ):
        rt.subscribe_raw(keys.full_key(RIG, "w"), lambda k, p, t: None, max_delay_s=max_delay_s)


def test_the_in_process_bus_delivers_samples_that_may_wait_as_any() -> None:
    bus = InProcessBus()
    got: list[tuple[str, int]] = []
    rec = bus.runtime("recorder", RIG)
    rec.subscribe_raw(keys.full_key(RIG, "**"), lambda k, p, t: got.append((k, t)), max_delay_s=0.05)
    pub = bus.runtime("pub", RIG)
    pub.publish("w", _wrench(1))
    sent_ns = bus.now_ns
    bus.run_for(0.01)
    assert [k for k, _ in got if k.endswith("/w")] == [keys.full_key(RIG, "w")]
    assert all(t >= sent_ns for _, t in got)
