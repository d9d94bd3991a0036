"""Runtime.subscribe_latest: the newest message of a key, decoded (or rejected and
counted) where it arrives, with no work for the service thread per message
(ZenohRuntime) and the same answers on the in-process bus."""

from __future__ import annotations

import msgpack

from common import keys
from common.inprocess import InProcessBus
from common.messages import Wrench
from common.runtime import ZenohRuntime
from tests.conftest import loopback_config, wait_until


def _wrench(i: int) -> Wrench:
    return Wrench(stamp_ns=1000 + i, force_n=(0.1 * i, 0.0, 1.0), torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)


def test_zenoh_latest_is_the_newest_decoded_once_and_queues_nothing() -> None:
    with ZenohRuntime("solo", "riglatest", loopback_config(), status_period_s=None) as rt:
        latest = rt.subscribe_latest("solo/w", Wrench)
        assert latest() is None
        for i in range(5):
            rt.publish("solo/w", _wrench(i))
        wait_until(lambda: (got := latest()) is not None and got[0].seq == 4, what="the fifth wrench")
        got = latest()
        assert got is not None
        msg, recv_ns = got
        assert msg.stamp_ns == 1004 and msg.force_n[0] == 0.4 and recv_ns > 0
        again = latest()
        assert again is not None and again[0] is msg  # not decoded twice
        assert not rt._queue  # nothing for the service thread
        assert rt.status().rates_hz["in:solo/w"] > 0
        # a bad newest payload: rejected as it arrives, None until a good one comes
        rt.publish_raw(keys.full_key("riglatest", "solo/w"), msgpack.packb({"v": 1, "seq": 0}))
        wait_until(lambda: latest() is None, what="the bad payload")
        assert rt.rejected == 1
        rt.publish("solo/w", _wrench(7))
        wait_until(lambda: (got := latest()) is not None and got[0].stamp_ns == 1007, what="a good one again")
        assert rt.rejected == 1
        # bad payloads a good one replaces before anyone reads: every one counted,
        # with nothing read (nothing queued for the service thread either)
        for _ in range(20):
            rt.publish_raw(keys.full_key("riglatest", "solo/w"), b"\xc1 not msgpack")
            rt.publish_raw(keys.full_key("riglatest", "solo/w"), b"x" * 2_000_000)  # over the bound
        rt.publish("solo/w", _wrench(8))
        wait_until(lambda: rt.rejected == 41, what=f"41 rejected (now {rt.rejected})")
        got = latest()
        assert got is not None and got[0].stamp_ns == 1008
        assert not rt._queue


def test_in_process_latest_follows_the_simulated_delivery() -> None:
    bus = InProcessBus(status_period_s=None)
    pub = bus.runtime("pub")
    sub = bus.runtime("sub")
    latest = sub.subscribe_latest("pub/w", Wrench)
    assert latest() is None
    pub.publish("pub/w", _wrench(1))
    pub.publish("pub/w", _wrench(2))
    bus.run_for(0.01)
    got = latest()
    assert got is not None and got[0].stamp_ns == 1002 and 0 < got[1] <= bus.now_ns
    assert sub.status().rates_hz["in:pub/w"] > 0
    # a bad payload replaced before it is read is counted all the same
    pub.publish_raw(keys.full_key(pub.rig, "pub/w"), b"\xc1 not msgpack")
    pub.publish("pub/w", _wrench(3))
    bus.run_for(0.01)
    got = latest()
    assert sub.rejected == 1 and got is not None and got[0].stamp_ns == 1003
    bus.close()
