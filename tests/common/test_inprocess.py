"""InProcessBus: the Runtime interface on a simulated clock."""

from __future__ import annotations

import threading

import msgpack
import pytest

from common import keys
from common.errors import DeviceError, DeviceTimeoutError
from common.inprocess import DEFAULT_START_NS, InProcessBus
from common.messages import Status, Wrench
from common.runtime import Runtime
from tests.common.tiny_service import TinyService

MS = 1_000_000
S = 1_000_000_000


def _wrench(i: int, stamp_ns: int) -> Wrench:
    return Wrench(stamp_ns=stamp_ns, force_n=(float(i), 0.0, 1.0), torque_nm=(0.0, 0.0, 0.0), status=i, valid=True)


class Producer:
    """Publishes a wrench every 10 ms, stamped with the simulated clock."""

    name = "producer"

    def __init__(self) -> None:
        self.n = 0

    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        rt.every(0.01, self.tick)

    def tick(self) -> None:
        self.rt.publish("tiny/in", _wrench(self.n, self.rt.now_ns()))
        self.n += 1

    def close(self) -> None:
        pass


def test_tiny_service_runs_unchanged_on_the_bus() -> None:
    with InProcessBus(latency_ns=1 * MS, status_period_s=None) as bus:
        tiny = TinyService()
        tiny_rt = bus.add(tiny)
        driver = bus.runtime("driver")
        echoes: list[tuple[int, Wrench]] = []
        driver.subscribe("tiny/out", Wrench, lambda m: echoes.append((driver.now_ns(), m)))
        t0 = bus.now_ns
        driver.publish("tiny/in", _wrench(7, t0))
        bus.run_for(0.1)
        assert len(echoes) == 1
        recv_ns, echo = echoes[0]
        assert recv_ns == t0 + 2 * MS  # one hop in, one hop out
        assert echo.stamp_ns == t0 and echo.force_n == (7.0, 0.0, 1.0) and echo.seq == 0
        assert bus.query("tiny/echo", b"x") == b"echo:x"
        assert bus.query(keys.full_key("rig0", "tiny/echo")) == b"echo:"
        with pytest.raises(DeviceError, match="always fails"):
            bus.query("tiny/fail")
        with pytest.raises(DeviceTimeoutError):
            bus.query("tiny/nothing")
        assert bus.query("tiny/stop") == b"stopping"  # closed once the handler returns
        assert tiny.closed and tiny_rt.exit_code == 3
        driver.publish("tiny/in", _wrench(8, bus.now_ns))
        bus.run_for(0.1)
        assert len(echoes) == 1  # a stopped service receives nothing


def _run_scenario() -> list[tuple[str, bytes, int]]:
    """Two services and a recorder for 2.5 simulated seconds; everything on the bus."""
    with InProcessBus(start_ns=DEFAULT_START_NS, latency_ns=300_000) as bus:
        seen: list[tuple[str, bytes, int]] = []
        recorder = bus.runtime("recorder")
        recorder.subscribe_raw("slipgrip/rig0/**", lambda k, p, t: seen.append((k, p, t)))
        bus.add(TinyService())
        bus.add(Producer())
        bus.run_for(2.5)
    return seen


def test_runs_are_deterministic() -> None:
    first = _run_scenario()
    second = _run_scenario()
    assert len(first) > 500
    assert first == second
    seen_keys = {k for k, _, _ in first}
    assert {"slipgrip/rig0/tiny/in", "slipgrip/rig0/tiny/out", "slipgrip/rig0/tiny/status"} <= seen_keys
    times = [t for _, _, t in first]
    assert times == sorted(times)


def test_timers_fire_in_time_then_insertion_order() -> None:
    bus = InProcessBus(start_ns=1000, status_period_s=None)
    rt = bus.runtime("clock")
    fired: list[tuple[int, str]] = []

    def note(tag: str) -> None:
        fired.append((bus.now_ns - 1000, tag))

    rt.every(0.3, lambda: note("every-0.3"))
    rt.every(0.2, lambda: note("every-0.2"))
    rt.call_later(0.6, lambda: note("later-0.6"))
    once = rt.call_later(0.1, lambda: note("cancelled"))
    once.cancel()
    rt.call_soon(lambda: note("soon"))
    bus.run_until(1000 + 600 * MS)
    assert fired == [
        (0, "soon"),
        (200 * MS, "every-0.2"),
        (300 * MS, "every-0.3"),
        (400 * MS, "every-0.2"),
        # Same time: scheduled first, runs first (later-0.6 at 0, every-0.3's tick at 300 ms,
        # every-0.2's at 400 ms).
        (600 * MS, "later-0.6"),
        (600 * MS, "every-0.3"),
        (600 * MS, "every-0.2"),
    ]
    assert bus.now_ns == 1000 + 600 * MS
    with pytest.raises(ValueError, match="before now"):
        bus.run_until(0)
    with pytest.raises(ValueError):
        rt.every(0.0, lambda: None)


def test_status_every_simulated_second_with_exact_rates_and_rejections() -> None:
    bus = InProcessBus()
    statuses: list[Status] = []
    watcher = bus.runtime("watcher")
    watcher.subscribe("*/status", Status, statuses.append)
    bus.add(TinyService())
    bus.add(Producer())
    bus.run_for(1.5)
    for payload in (b"\xc1", msgpack.packb({"v": 1}), msgpack.packb([1])):
        watcher.publish_raw(keys.full_key("rig0", "tiny/in"), payload)
    bus.run_for(1.0)
    tiny = [s for s in statuses if s.service == "tiny"]
    producer = [s for s in statuses if s.service == "producer"]
    assert [s.seq for s in tiny] == [0, 1] and [s.seq for s in producer] == [0, 1]
    assert tiny[1].stamp_ns - tiny[0].stamp_ns == S
    assert producer[0].rates_hz == {"out:tiny/in": pytest.approx(99.0)}  # tick 100 lands after status
    assert tiny[0].rejected == 0 and tiny[1].rejected == 3
    assert tiny[1].last_error is not None and tiny[1].last_error.startswith("tiny/in: Wrench: ")
    assert tiny[1].rates_hz["in:tiny/in"] == pytest.approx(103.0)
    assert tiny[1].rates_hz["out:tiny/out"] == pytest.approx(100.0)


def test_handler_errors_raise_in_tests_or_are_recorded() -> None:
    for raise_errors in (True, False):
        bus = InProcessBus(raise_errors=raise_errors, status_period_s=None)
        rt = bus.runtime("broken")

        def boom(msg: Wrench) -> None:
            raise ZeroDivisionError("boom")

        rt.subscribe("x", Wrench, boom)
        rt.publish("x", _wrench(0, 0))
        if raise_errors:
            with pytest.raises(ZeroDivisionError):
                bus.run_for(0.01)
        else:
            bus.run_for(0.01)
            assert rt.last_error == "x: ZeroDivisionError: boom"
            assert rt.rejected == 0


def test_call_soon_from_another_thread() -> None:
    bus = InProcessBus(status_period_s=None)
    rt = bus.runtime("dev")
    got: list[int] = []
    threads = [threading.Thread(target=lambda i=i: rt.call_soon(lambda: got.append(i))) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    bus.run_for(0.0)
    assert sorted(got) == [0, 1, 2, 3]


def test_step_and_pending() -> None:
    bus = InProcessBus(status_period_s=None)
    rt = bus.runtime("s")
    assert not bus.step()
    rt.call_later(0.5, lambda: None)
    assert bus.pending == 1 and bus.step() and bus.now_ns == DEFAULT_START_NS + S // 2


def test_faster_than_real_time() -> None:
    import time

    bus = InProcessBus(status_period_s=1.0)
    bus.add(TinyService())
    bus.add(Producer())
    started = time.perf_counter()
    bus.run_for(10.0)
    wall_s = time.perf_counter() - started
    print(f"10 s simulated (2000 messages) in {wall_s:.3f} s wall")
    assert bus.now_ns == DEFAULT_START_NS + 10 * S
