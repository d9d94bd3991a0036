"""Benchmark: the EPOS4 master against the simulated drive.

Prints: the start-up time (switch on disabled -> operation enabled in CST), the
latency from ``set_current`` to the drive's target current, the timeout-release
latency (master deadline, and end to end through zenoh and the service), and the
SYNC period jitter on python-can's ``virtual`` bus and on the loopback CAN server
(python-can-remote, the bus of separate processes) at a few rates, with the CPU
this process used; and the master's cyclic traffic at 100 Hz on the ``virtual`` bus
as a passive listener sees it (SYNC period mean, standard deviation and p99, RPDO1
and heartbeat rates) with the CPU of the master's own threads (its periodic tasks
and deadline watch, or the old cycle thread, and its network's notifier).

    .venv/bin/python -m pytest -s -m bench bench/test_motor.py
    MOTOR_BENCH_SECONDS=10 .venv/bin/python -m pytest -s -m bench bench/test_motor.py
    MOTOR_CYCLIC_SECONDS=30 .venv/bin/python -m pytest -s -m bench bench/test_motor.py -k cyclic
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import can
import canopen
import numpy as np
import pytest
import zenoh

from common import keys
from common.canbus import LoopbackCanServer, open_bus
from common.messages import CurrentCommand, encode
from common.runtime import ZenohRuntime
from common.transport import free_loopback_port, zenoh_config
from services.motor.master import Epos4Master, MasterConfig
from services.motor.service import MotorService, MotorSettings
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4

pytestmark = pytest.mark.bench

SECONDS = float(os.environ.get("MOTOR_BENCH_SECONDS", "3"))
CYCLIC_SECONDS = float(os.environ.get("MOTOR_CYCLIC_SECONDS", "10"))
RATES_HZ = [float(v) for v in os.environ.get("MOTOR_BENCH_RATES", "100,200,500").split(",")]


def _stats_ms(values_s: list[float]) -> str:
    a = np.asarray(values_s) * 1e3
    return (f"n={a.size} p50={np.percentile(a, 50):.2f} p99={np.percentile(a, 99):.2f} "
            f"max={a.max():.2f} ms")


def _wait(cond: Callable[[], object], timeout_s: float, poll_s: float = 0.0002) -> float:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(poll_s)
    return time.monotonic()


@contextmanager
def _rig(open_network: Callable[[], canopen.Network], **master_fields: Any
         ) -> Iterator[tuple[SimulatedEpos4, Epos4Master]]:
    drive_net, master_net = open_network(), open_network()
    drive = SimulatedEpos4(drive_net, SimulatedDriveConfig())
    drive.start()
    master = Epos4Master(master_net, MasterConfig(max_current_a=2.0, **master_fields))
    try:
        yield drive, master
    finally:
        master.close()
        drive.stop()
        master_net.disconnect()
        drive_net.disconnect()


def _networks(make_bus: Callable[[], can.BusABC]) -> Callable[[], canopen.Network]:
    """A factory of connected canopen networks, each on a new bus from ``make_bus``."""

    def open_network() -> canopen.Network:
        network = canopen.Network(make_bus())
        network.NOTIFIER_CYCLE = 0.05
        network.connect()
        return network

    return open_network


def _virtual_bus(channel: str) -> Callable[[], can.BusABC]:
    return lambda: can.Bus(interface="virtual", channel=channel)


def _virtual() -> Callable[[], canopen.Network]:
    return _networks(_virtual_bus(f"bench-{uuid.uuid4().hex[:8]}"))


def test_start_and_command_latency() -> None:
    starts = []
    for _ in range(5):
        with _rig(_virtual()) as (_, master):
            t0 = time.monotonic()
            master.start()
            starts.append(time.monotonic() - t0)
    print(f"\nmotor start-up (SDO set-up + SOD -> operation enabled, 100 Hz): {_stats_ms(starts)}")
    latencies = []
    with _rig(_virtual()) as (drive, master):
        master.start()
        for i in range(60):
            current = 0.5 + 0.5 * (i % 2)

            def reached(c: float = current) -> bool:  # a def: mypy infers no lambda with a default
                return abs(drive.target_current_a - c) < 0.01

            t0 = time.monotonic()
            master.set_current(current)
            t1 = _wait(reached, 2.0)
            latencies.append(t1 - t0)
            time.sleep(0.003 * (i % 5))  # spread the phase against the SYNC
    print(f"set_current -> drive target current (RPDO + SYNC, period 10 ms): "
          f"{_stats_ms(latencies)}")


def test_timeout_release_latency() -> None:
    timeout_s = 0.1
    period_s = 0.01
    late = []
    with _rig(_virtual()) as (drive, master):
        master.start()
        for i in range(20):
            master.set_current(1.0)
            _wait(lambda: drive.target_current_a > 0.9, 2.0)
            time.sleep(0.002 * i % 0.01)
            t0 = time.monotonic()
            master.set_current(1.0, valid_for_s=timeout_s)
            t1 = _wait(lambda: drive.target_current_a == 0.0, 2.0)
            late.append(t1 - t0)
    over = [t - timeout_s for t in late]
    print(f"\nrelease after the last set-point (master deadline {timeout_s * 1e3:.0f} ms): "
          f"{_stats_ms(late)}; beyond the timeout {_stats_ms(over)}; bound = one period "
          f"{period_s * 1e3:.0f} ms; within bound {sum(o <= period_s for o in over)}/{len(over)}")

    # End to end: publish on zenoh -> service -> master -> drive.
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rig = f"b{uuid.uuid4().hex[:8]}"
    with zenoh.open(zenoh_config(mode="router", listen=[endpoint])), \
            zenoh.open(zenoh_config(connect=[endpoint])) as session, \
            _rig(_virtual()) as (drive, master):
        service = MotorService(master, MotorSettings(command_timeout_s=timeout_s,
                                                     on_timeout="release"))
        rt = ZenohRuntime("motor", rig, zenoh_config(connect=[endpoint]))
        rt.open()
        service.attach(rt)
        thread = threading.Thread(target=rt.run, daemon=True)
        thread.start()
        try:
            key = keys.full_key(rig, keys.CURRENT_CMD)
            e2e = []
            for _ in range(15):
                t_last = 0.0
                while drive.target_current_a < 0.9 or not t_last:
                    session.put(key, encode(CurrentCommand(
                        stamp_ns=time.time_ns(), current_a=1.0, grip_force_n=1.0,
                        cause_stamp_ns=time.time_ns())))
                    t_last = time.monotonic()
                    time.sleep(0.02)
                t1 = _wait(lambda: drive.target_current_a == 0.0, 2.0)
                e2e.append(t1 - t_last)
        finally:
            rt.request_stop()
            thread.join(5.0)
            service.close()
            rt.close()
    over = [t - timeout_s for t in e2e]
    print(f"release after the last published command (service, --on-timeout release, "
          f"{timeout_s * 1e3:.0f} ms): {_stats_ms(e2e)}; beyond the timeout {_stats_ms(over)}; "
          f"within timeout + one period {sum(o <= period_s for o in over)}/{len(over)}")


class _SyncStamps(can.Listener):
    def __init__(self) -> None:
        self.stamps: list[float] = []

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == 0x080:
            self.stamps.append(time.monotonic())


def _jitter(open_network: Callable[[], canopen.Network], listen_bus: can.BusABC, label: str
            ) -> None:
    for rate_hz in RATES_HZ:
        listener = _SyncStamps()
        notifier = can.Notifier(listen_bus, [listener], timeout=0.05)
        try:
            with _rig(open_network, rate_hz=rate_hz, feedback_timeout_s=0.5) as (drive, master):
                master.start()
                master.set_current(0.5)
                listener.stamps.clear()
                cpu0, wall0 = time.process_time(), time.monotonic()
                time.sleep(SECONDS)  # the measurement window
                cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
                stamps = list(listener.stamps)
                healthy = master.feedback.enabled
        finally:
            notifier.stop()
        periods = np.diff(stamps)
        expected = SECONDS * rate_hz
        dev = np.abs(periods - 1 / rate_hz)
        print(f"{label} {rate_hz:.0f} Hz: {len(stamps)}/{expected:.0f} SYNC, period mean "
              f"{periods.mean() * 1e3:.2f} ms, |dev| p50 {np.percentile(dev, 50) * 1e3:.2f} "
              f"p99 {np.percentile(dev, 99) * 1e3:.2f} max {dev.max() * 1e3:.2f} ms, "
              f"drive enabled {healthy}, CPU of this process {cpu * 100:.0f} %")


def test_sync_jitter_virtual_bus() -> None:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    open_network = _networks(_virtual_bus(channel))
    listen_bus = can.Bus(interface="virtual", channel=channel)
    try:
        print()
        _jitter(open_network, listen_bus, "virtual bus")
    finally:
        listen_bus.shutdown()


def test_sync_jitter_loopback_server() -> None:
    with LoopbackCanServer() as server:
        listen_bus = open_bus(server.settings)
        open_network = _networks(lambda: open_bus(server.settings))

        try:
            print()
            _jitter(open_network, listen_bus, "loopback CAN server")
        finally:
            listen_bus.shutdown()


class _FrameStamps(can.Listener):
    """Arrival time (monotonic) and bus stamp of every frame, by CAN ID."""

    def __init__(self) -> None:
        self.arrivals: dict[int, list[float]] = {}
        self.stamps: dict[int, list[float]] = {}
        self.recording = False

    def on_message_received(self, msg: can.Message) -> None:
        if self.recording:
            self.arrivals.setdefault(msg.arbitration_id, []).append(time.monotonic())
            self.stamps.setdefault(msg.arbitration_id, []).append(msg.timestamp)


def _thread_cpu_s(idents: set[int]) -> float:
    """CPU time [s] of the threads ``idents`` of this process (Linux thread clocks)."""
    return sum(time.clock_gettime(time.pthread_getcpuclockid(i)) for i in idents)


def _period_stats_ms(times_s: list[float], period_s: float) -> str:
    d = np.diff(np.asarray(times_s)) * 1e3
    return (f"mean {d.mean():.3f} std {d.std():.3f} p1 {np.percentile(d, 1):.2f} "
            f"p99 {np.percentile(d, 99):.2f} max {d.max():.2f} ms, "
            f"|dev| p99 {np.percentile(np.abs(d - period_s * 1e3), 99):.2f} ms")


def test_cyclic_traffic_100hz_virtual_bus() -> None:
    """SYNC at 100 Hz as a passive listener on python-can's virtual bus sees it, and
    the CPU of the master's threads per second (the drive's and the listener's
    threads are not counted: they exist before the master's network is opened)."""
    rate_hz = 100.0
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    open_network = _networks(_virtual_bus(channel))
    listen_bus = can.Bus(interface="virtual", channel=channel)
    listener = _FrameStamps()
    notifier = can.Notifier(listen_bus, [listener], timeout=0.05)
    drive_net = open_network()
    drive = SimulatedEpos4(drive_net, SimulatedDriveConfig())
    drive.start()
    before = {t.ident for t in threading.enumerate()}
    master_net = open_network()
    master = Epos4Master(master_net, MasterConfig(max_current_a=2.0, rate_hz=rate_hz))
    try:
        master.start()
        master.set_current(0.5)
        assert master.wait_for(lambda fb: abs(fb.current_a - 0.5) < 0.01, 5.0)
        mine = {t.ident for t in threading.enumerate() if t.is_alive()} - before
        names = sorted(t.name for t in threading.enumerate() if t.ident in mine)
        mine_int = {i for i in mine if i is not None}
        listener.recording = True
        cpu0, proc0, wall0 = _thread_cpu_s(mine_int), time.process_time(), time.monotonic()
        time.sleep(CYCLIC_SECONDS)  # the measurement window
        cpu1, proc1, wall1 = _thread_cpu_s(mine_int), time.process_time(), time.monotonic()
        listener.recording = False
        healthy = master.feedback.enabled
    finally:
        master.close()
        drive.stop()
        master_net.disconnect()
        drive_net.disconnect()
        notifier.stop()
        listen_bus.shutdown()
    wall = wall1 - wall0
    sync_arrivals = listener.arrivals.get(0x080, [])
    sync_stamps = listener.stamps.get(0x080, [])
    rpdo = len(listener.arrivals.get(0x201, []))
    beats = len(listener.arrivals.get(0x77F, []))
    print(f"\ncyclic traffic, virtual bus, {rate_hz:.0f} Hz, {wall:.1f} s, drive enabled {healthy}")
    print(f"  master threads: {', '.join(names)}")
    print(f"  SYNC {len(sync_arrivals) / wall:.2f}/s, inter-arrival {_period_stats_ms(sync_arrivals, 1 / rate_hz)}")
    print(f"  SYNC bus stamps: {_period_stats_ms(sync_stamps, 1 / rate_hz)}")
    print(f"  RPDO1 {rpdo / wall:.2f}/s, heartbeat {beats / wall:.2f}/s")
    print(f"  CPU of the master's threads {(cpu1 - cpu0) / wall * 1e3:.1f} ms/s; of this process "
          f"(drive, listener, master) {(proc1 - proc0) / wall * 1e3:.1f} ms/s")
