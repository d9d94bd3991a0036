"""ZenohRuntime: in this process, and across real processes on loopback."""

from __future__ import annotations

import argparse
import functools
import gc
import math
import signal
import threading
import time
import weakref

import msgpack
import pytest
import zenoh

from common import keys
from common.errors import DeviceError, DeviceTimeoutError
from common.messages import Status, Wrench, decode, encode
from common.runtime import STOP_TIMEOUT_S, ZenohRuntime, query, run_service
from common.transport import add_common_args
from tests.conftest import ProcessManager, ServiceProcess, loopback_config, wait_until


def _wrench(i: int, stamp_ns: int = 0) -> Wrench:
    return Wrench(seq=i, stamp_ns=stamp_ns, force_n=(0.1 * i, 0.0, 1.0), torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)


# ---------------------------------------------------------------------------- in this process


def _run_in_thread(rt: ZenohRuntime) -> threading.Thread:
    thread = threading.Thread(target=rt.run, daemon=True)
    thread.start()
    return thread


def test_publish_reaches_own_subscription_with_seq_per_key() -> None:
    got: list[Wrench] = []
    with ZenohRuntime("solo", "rigsolo", loopback_config(), status_period_s=None) as rt:
        rt.subscribe("solo/w", Wrench, got.append)
        for i in range(3):
            rt.publish("solo/w", _wrench(i))
        rt.publish("solo/other", _wrench(9))
        thread = _run_in_thread(rt)
        wait_until(lambda: len(got) == 3, what="three wrenches")
        rt.request_stop()
        thread.join(5)
        assert not thread.is_alive()
    assert [m.seq for m in got] == [0, 1, 2]
    assert [m.force_n[0] for m in got] == pytest.approx([0.0, 0.1, 0.2])


def test_handlers_timers_and_call_soon_run_on_the_service_thread() -> None:
    threads: set[str] = set()
    ticks: list[int] = []

    with ZenohRuntime("solo", "rigsolo", loopback_config(), status_period_s=None) as rt:

        def tick() -> None:
            threads.add(threading.current_thread().name)
            ticks.append(rt.now_ns())
            if len(ticks) == 3:
                rt.call_later(0.0, rt.request_stop)

        rt.every(0.01, tick)
        thread = threading.Thread(target=rt.run, name="service-thread")
        thread.start()
        device = threading.Thread(
            target=lambda: rt.call_soon(lambda: threads.add(threading.current_thread().name))
        )
        device.start()
        device.join()
        thread.join(5)
        assert not thread.is_alive()
    assert threads == {"service-thread"}
    assert len(ticks) >= 3 and ticks == sorted(ticks)


def test_full_queue_drops_the_oldest_and_counts() -> None:
    order: list[int] = []
    with ZenohRuntime("solo", "rigsolo", loopback_config(), queue_size=3, status_period_s=None) as rt:
        for i in range(5):
            rt.call_soon(functools.partial(order.append, i))
        assert rt.dropped == 2
        rt.call_later(0.05, rt.request_stop)
        assert rt.run() == 0
    assert order == [2, 3, 4]


def test_work_that_arrived_before_a_timer_was_due_runs_first() -> None:
    """A deadline timer must not overtake the message it waits for (the estimator's
    timeout once did): queued work and timers run in the order they became ready."""
    order: list[str] = []
    with ZenohRuntime("solo", "rigsolo", loopback_config(), status_period_s=None) as rt:
        rt.call_soon(lambda: order.append("message"))  # arrives first...
        rt.call_later(0.0, lambda: order.append("timer"))  # ...the timer is due just after
        time.sleep(0.01)  # both ready before the loop looks: the arrival order must decide
        late = time.monotonic_ns()
        rt.call_later(0.0, lambda: order.append("timer-2"))
        while time.monotonic_ns() <= late:
            pass
        rt.call_soon(lambda: order.append("message-2"))  # arrived after timer-2 was due
        rt.call_soon(rt.request_stop)
        assert rt.run() == 0
    assert order == ["message", "timer", "timer-2", "message-2"]


class _Node:
    other: object = None


def test_garbage_is_collected_between_work_items_not_during_them() -> None:
    """``collect_garbage_when_idle``: a work item that allocates past the collector's
    threshold is not interrupted by a collection; the loop collects once it is done."""
    collected: list[str] = []
    seen_during: list[bool] = []
    kept: list[object] = []  # what survives a work item is what drives the collector

    def make_garbage() -> None:
        node = _Node()
        node.other = node  # a cycle: only the collector frees it
        weakref.finalize(node, collected.append, "cycle")
        del node
        kept.extend([] for _ in range(3 * gc.get_threshold()[0]))  # past the threshold
        seen_during.append(bool(collected))

    with ZenohRuntime("solo", "rigsolo", loopback_config(), status_period_s=None) as rt:
        rt.collect_garbage_when_idle()
        try:
            assert not gc.isenabled() and gc.get_freeze_count() > 0
            rt.call_soon(make_garbage)
            rt.every(0.005, lambda: rt.request_stop() if collected else None)
            rt.call_later(5.0, lambda: rt.request_stop(9))  # should the collection never come
            assert rt.run() == 0  # stopped by the timer that saw the cycle collected
        finally:
            gc.enable()
            gc.unfreeze()
    assert seen_during == [False]  # with the collector left on, the allocations collect it
    assert collected == ["cycle"]


def test_run_returns_the_exit_code_given_to_request_stop() -> None:
    with ZenohRuntime("solo", "rigsolo", loopback_config(), status_period_s=None) as rt:
        rt.call_soon(lambda: rt.request_stop(7))
        assert rt.run() == 7


def test_bad_payloads_are_counted_not_raised(open_session) -> None:
    got: list[Wrench] = []
    with ZenohRuntime("solo", "rigsolo", loopback_config(), status_period_s=None) as rt:
        rt.subscribe("solo/w", Wrench, got.append)
        rt.publish_raw(keys.full_key("rigsolo", "solo/w"), b"\xc1 not msgpack")
        rt.publish_raw(keys.full_key("rigsolo", "solo/w"), msgpack.packb({"v": 1, "seq": 0}))
        rt.publish("solo/w", _wrench(1))
        thread = _run_in_thread(rt)
        wait_until(lambda: got and rt.rejected == 2, what="one good and two rejected")
        rt.request_stop()
        thread.join(5)
        assert rt.last_error is not None and "solo/w" in rt.last_error
        status = rt.status()
    assert status.rejected == 2
    assert status.rates_hz["in:solo/w"] > 0 and status.rates_hz["out:solo/w"] > 0


# ---------------------------------------------------------------------------- across processes


def _tiny(processes: ProcessManager, rig: str, endpoint: str) -> ServiceProcess:
    return processes.python(
        "-m", "tests.common.tiny_service", "--rig", rig, "--connect", endpoint, name="tiny"
    )


def _alive(session: zenoh.Session, rig: str) -> list[str]:
    replies = session.liveliness().get(keys.alive_key(rig, "tiny"), timeout=1.0)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]


def _wait_ready(session: zenoh.Session, rig: str, proc: ServiceProcess) -> None:
    def ready() -> bool:
        if not proc.alive:
            raise AssertionError(f"tiny exited early:\n{proc.output()}")
        return bool(_alive(session, rig))

    wait_until(ready, timeout_s=20, interval_s=0.05, what="the tiny service's liveliness token")


def test_pub_sub_status_and_liveliness_across_processes(
    processes: ProcessManager, zenoh_router: str, zenoh_session: zenoh.Session, rig_name: str
) -> None:
    echoes: list[Wrench] = []
    statuses: list[Status] = []
    lock = threading.Lock()

    def on_echo(sample: zenoh.Sample) -> None:
        with lock:
            echoes.append(decode(sample.payload.to_bytes(), Wrench))

    def on_status(sample: zenoh.Sample) -> None:
        with lock:
            statuses.append(decode(sample.payload.to_bytes(), Status))

    zenoh_session.declare_subscriber(keys.full_key(rig_name, "tiny/out"), on_echo)
    zenoh_session.declare_subscriber(keys.full_key(rig_name, keys.status_key("tiny")), on_status)
    proc = _tiny(processes, rig_name, zenoh_router)
    _wait_ready(zenoh_session, rig_name, proc)
    # a liveliness query may come back empty now and then: the exact key of the
    # first answer that is not is what counts
    answer = wait_until(lambda: _alive(zenoh_session, rig_name), timeout_s=10, what="the token again")
    assert answer == [keys.alive_key(rig_name, "tiny")]

    pub = zenoh_session.declare_publisher(keys.full_key(rig_name, "tiny/in"), encoding="application/msgpack")
    sent = 0

    def first_echo() -> bool:
        nonlocal sent
        pub.put(encode(_wrench(sent, stamp_ns=1000 + sent)))
        sent += 1
        time.sleep(0.02)
        return bool(echoes)

    wait_until(first_echo, timeout_s=10, what="the first echo")
    for _ in range(20):
        pub.put(encode(_wrench(sent, stamp_ns=1000 + sent)))
        sent += 1
    wait_until(lambda: len(echoes) >= 21, what="21 echoes")
    last = echoes[-1]
    assert last.stamp_ns == 1000 + sent - 1 and last.status == sent - 1  # the seq tiny received
    assert [m.seq for m in echoes] == list(range(len(echoes)))  # tiny's publisher seq

    bad = [
        b"\x93\x01\x02",  # msgpack, but a list
        b"\xc1",  # not msgpack
        msgpack.packb({"v": 1, "seq": 0, "stamp_ns": 0, "torque_nm": [0, 0, 0], "status": 0, "valid": True}),
        msgpack.packb(
            {"v": 1, "seq": 0, "stamp_ns": 0, "force_n": [math.nan, 0, 0], "torque_nm": [0, 0, 0], "status": 0, "valid": True}
        ),
    ]
    for payload in bad:
        pub.put(payload)
    final = wait_until(
        lambda: next((s for s in statuses if s.rejected == len(bad)), None),
        timeout_s=10,
        what=f"a Status with rejected == {len(bad)}",
    )
    assert final.service == "tiny" and final.last_error and "tiny/in" in final.last_error
    wait_until(lambda: len(statuses) >= 3, timeout_s=10, what="three statuses")
    with lock:
        seqs = [s.seq for s in statuses]
        stamps = [s.stamp_ns for s in statuses]
        rated = [s for s in statuses if s.rates_hz.get("out:tiny/out", 0) > 0]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    gaps_s = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:], strict=False)]
    assert all(0.5 < g < 5.0 for g in gaps_s), gaps_s  # ~1 Hz, loosely: the machine is shared
    assert rated and rated[0].rates_hz["in:tiny/in"] > 0
    assert all(s.rejected <= len(bad) for s in statuses)
    # Rate-limited: four rejections in a burst make fewer than four warning lines.
    assert 1 <= proc.output().count("rejected a message on tiny/in") < len(bad)

    assert proc.stop(signal.SIGINT) == 0
    # gone means gone three queries in a row, not one empty answer
    wait_until(lambda: not any(_alive(zenoh_session, rig_name) for _ in range(3)), what="the token to go")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_cleanly(
    processes: ProcessManager, zenoh_router: str, zenoh_session: zenoh.Session, rig_name: str, sig: int
) -> None:
    proc = _tiny(processes, rig_name, zenoh_router)
    _wait_ready(zenoh_session, rig_name, proc)
    started = time.monotonic()
    # The contract: a service exits within STOP_TIMEOUT_S (2 s) of the signal. It takes
    # tens of ms here, so the limit is no race.
    code = proc.stop(sig, timeout_s=STOP_TIMEOUT_S)
    elapsed_s = time.monotonic() - started
    print(f"{signal.Signals(sig).name}: exit {code} after {elapsed_s:.3f} s")
    assert code == 0
    out = proc.output()
    assert "tiny closed" in out and "stopped (exit 0)" in out


def test_queryable_round_trip(
    processes: ProcessManager, zenoh_router: str, zenoh_session: zenoh.Session, rig_name: str
) -> None:
    proc = _tiny(processes, rig_name, zenoh_router)
    _wait_ready(zenoh_session, rig_name, proc)
    assert query(zenoh_session, "tiny/echo", b"hi", rig=rig_name) == b"echo:hi"
    assert query(zenoh_session, "tiny/echo", None, rig=rig_name) == b"echo:"
    assert query(zenoh_session, keys.full_key(rig_name, "tiny/echo"), b"full") == b"echo:full"
    args = add_common_args(argparse.ArgumentParser()).parse_args(
        ["--rig", rig_name, "--connect", zenoh_router]
    )
    assert query(args, "tiny/echo", b"flags") == b"echo:flags"
    with pytest.raises(DeviceError, match="always fails"):
        query(zenoh_session, "tiny/fail", rig=rig_name)
    with pytest.raises(DeviceTimeoutError, match="tiny/nothing"):
        query(zenoh_session, "tiny/nothing", rig=rig_name, timeout_s=0.3)
    # A handler may stop its service; the exit code it gives is the process's.
    assert query(zenoh_session, "tiny/stop", rig=rig_name) == b"stopping"
    assert proc.wait(10) == 3
    assert "tiny closed" in proc.output()


class _Broken:
    name = "broken"

    def __init__(self) -> None:
        self.closed = False

    def attach(self, rt: object) -> None:
        raise RuntimeError("no device")

    def close(self) -> None:
        self.closed = True


def _flags(*argv: str) -> argparse.Namespace:
    return add_common_args(argparse.ArgumentParser()).parse_args(list(argv))


def test_run_service_exit_codes() -> None:
    broken = _Broken()
    assert run_service(broken, _flags("--rig", "rigbroken")) == 1  # attach raised
    assert broken.closed  # close() is called all the same: the device is left safe
    assert run_service(_Broken(), _flags("--mode", "client")) == 2  # client without --connect
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored
