"""The motor service on a real zenoh session (in this process) over the simulated
drive on a real CAN bus: commands in, MotorState out, timeout policies, estop,
fault reset, and the safe stop."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator

import msgpack
import pytest
import zenoh

from common import keys
from common.messages import CurrentCommand, Estop, MotorState, decode, encode
from common.runtime import ZenohRuntime, query
from services.motor import objects as obj
from services.motor.master import Epos4Master
from services.motor.service import FAULT_RESET_KEY, MotorService, MotorSettings
from services.motor.simulated import SimulatedEpos4
from tests.conftest import loopback_config, wait_until

StartMotor = Callable[..., tuple[MotorService, ZenohRuntime]]


@pytest.fixture
def start_motor(zenoh_router: str, rig_name: str, drive: SimulatedEpos4,
                make_master: Callable[..., Epos4Master]) -> Iterator[StartMotor]:
    """``start_motor(settings, **master_fields)``: the service attached to a
    ZenohRuntime running on its own thread; stopped and closed at teardown."""
    running: list[tuple[MotorService, ZenohRuntime, threading.Thread]] = []

    def start(settings: MotorSettings | None = None, **master_fields: object
              ) -> tuple[MotorService, ZenohRuntime]:
        service = MotorService(make_master(**master_fields), settings)
        rt = ZenohRuntime("motor", rig_name, loopback_config(connect=[zenoh_router]))
        rt.open()
        service.attach(rt)
        thread = threading.Thread(target=rt.run, name="motor-service", daemon=True)
        thread.start()
        running.append((service, rt, thread))
        return service, rt

    yield start
    for service, rt, thread in running:
        rt.request_stop()
        thread.join(timeout=5.0)
        service.close()
        rt.close()


class Peer:
    """The test's side: publishes commands and estops, collects MotorState."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.session = session
        self.rig = rig
        self._lock = threading.Lock()
        self._states: list[MotorState] = []
        session.declare_subscriber(keys.full_key(rig, keys.MOTOR_STATE), self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), MotorState)
        with self._lock:
            self._states.append(msg)

    def states(self) -> list[MotorState]:
        with self._lock:
            return list(self._states)

    def last_state(self) -> MotorState | None:
        with self._lock:
            return self._states[-1] if self._states else None

    def command(self, current_a: float) -> None:
        msg = CurrentCommand(stamp_ns=time.time_ns(), current_a=current_a, grip_force_n=1.0,
                             cause_stamp_ns=time.time_ns())
        self.session.put(keys.full_key(self.rig, keys.CURRENT_CMD), encode(msg))

    def estop(self, reason: str) -> None:
        self.session.put(keys.full_key(self.rig, keys.ESTOP), encode(Estop(reason=reason)))

    def command_until(self, current_a: float, condition: Callable[[], object],
                      timeout_s: float = 5.0) -> None:
        """Send the command at 50 Hz until ``condition()`` (the first ones may
        precede the zenoh route)."""
        def sent_and_true() -> object:
            self.command(current_a)
            return condition()

        wait_until(sent_and_true, timeout_s, 0.02, what=f"{current_a} A taking effect")


@pytest.fixture
def peer(zenoh_session: zenoh.Session, rig_name: str) -> Peer:
    return Peer(zenoh_session, rig_name)


def test_commands_reach_the_drive_and_state_comes_back(
        start_motor: StartMotor, peer: Peer, drive: SimulatedEpos4) -> None:
    start_motor()
    assert drive.state == obj.State.OPERATION_ENABLED
    peer.command_until(1.2, lambda: abs(drive.actual_current_a - 1.2) < 0.01)
    state = wait_until(lambda: (s := peer.last_state()) and abs(s.current_a - 1.2) < 0.01 and s,
                       3.0, what="MotorState with 1.2 A")
    assert state.enabled and state.fault is None
    seqs = [s.seq for s in peer.states()]
    assert seqs == sorted(seqs)


def test_command_is_clamped_to_max_current(start_motor: StartMotor, peer: Peer,
                                           drive: SimulatedEpos4) -> None:
    start_motor(max_current_a=0.5)
    peer.command_until(3.0, lambda: abs(drive.target_current_a - 0.5) < 0.005)


def test_timeout_hold_keeps_the_last_current(start_motor: StartMotor, peer: Peer,
                                             drive: SimulatedEpos4) -> None:
    service, _ = start_motor(MotorSettings(command_timeout_s=0.1, on_timeout="hold"))
    peer.command_until(1.0, lambda: abs(drive.target_current_a - 1.0) < 0.005)
    wait_until(lambda: service._timed_out, 3.0, what="timeout detected")
    time.sleep(0.1)  # one more timeout length: the current must still be there
    assert drive.target_current_a == pytest.approx(1.0, abs=0.005)
    state = peer.last_state()
    assert state is not None and state.enabled


def test_timeout_release_goes_to_zero_amps(start_motor: StartMotor, peer: Peer,
                                           drive: SimulatedEpos4) -> None:
    start_motor(MotorSettings(command_timeout_s=0.1, on_timeout="release"))
    peer.command_until(1.0, lambda: abs(drive.target_current_a - 1.0) < 0.005)
    last_sent = time.monotonic()
    wait_until(lambda: drive.target_current_a == 0.0, 3.0, what="release to 0 A")
    released_after_s = time.monotonic() - last_sent
    assert released_after_s >= 0.1 - 0.02  # not before the timeout (less the zenoh latency)
    assert drive.state == obj.State.OPERATION_ENABLED  # released, still enabled
    # Commands again: current again.
    peer.command_until(0.5, lambda: abs(drive.target_current_a - 0.5) < 0.005)


def test_estop_quick_stops_and_latches_until_fault_reset(
        start_motor: StartMotor, peer: Peer, drive: SimulatedEpos4,
        zenoh_session: zenoh.Session, rig_name: str) -> None:
    service, _ = start_motor()
    peer.command_until(1.0, lambda: abs(drive.target_current_a - 1.0) < 0.005)

    def estopped() -> bool:
        peer.estop("test button")
        return drive.state == obj.State.SWITCH_ON_DISABLED

    wait_until(estopped, 3.0, 0.05, what="quick stop to switch on disabled")
    assert drive.target_current_a == 0.0
    state = wait_until(lambda: (s := peer.last_state()) and s.fault and s, 3.0, what="fault")
    assert state.fault == "estop: test button" and not state.enabled
    for _ in range(5):
        peer.command(1.0)
    wait_until(lambda: service.ignored_commands >= 5, 3.0, what="the five commands, ignored")
    assert drive.target_current_a == 0.0 and service.ignored_commands > 0
    reply = json.loads(query(zenoh_session, FAULT_RESET_KEY, rig=rig_name, timeout_s=5.0))
    assert reply == {"ok": True, "state": "OPERATION_ENABLED"}
    peer.command_until(0.7, lambda: abs(drive.target_current_a - 0.7) < 0.005)
    wait_until(lambda: (s := peer.last_state()) and s.fault is None, 3.0, what="fault cleared")


def test_drive_fault_is_published_and_reset_on_request(
        start_motor: StartMotor, peer: Peer, drive: SimulatedEpos4,
        zenoh_session: zenoh.Session, rig_name: str) -> None:
    _, rt = start_motor()
    peer.command_until(1.0, lambda: abs(drive.target_current_a - 1.0) < 0.005)
    drive.inject_fault(obj.EMCY_OVERCURRENT)
    state = wait_until(lambda: (s := peer.last_state()) and s.fault and s, 3.0, what="fault")
    assert state.fault == "drive fault 0x2310" and not state.enabled
    assert drive.target_current_a == 0.0
    wait_until(lambda: rt.last_error and "0x2310" in rt.last_error, 3.0, what="last_error")
    json.loads(query(zenoh_session, FAULT_RESET_KEY, rig=rig_name, timeout_s=5.0))
    assert drive.state == obj.State.OPERATION_ENABLED
    wait_until(lambda: (s := peer.last_state()) and s.enabled and s.fault is None, 3.0,
               what="enabled again")


def test_bad_command_is_counted_not_fatal(start_motor: StartMotor, peer: Peer,
                                          drive: SimulatedEpos4) -> None:
    _, rt = start_motor()
    bad = msgpack.packb({"v": 1, "seq": 0, "stamp_ns": 1, "grip_force_n": 1.0})
    key = keys.full_key(peer.rig, keys.CURRENT_CMD)
    wait_until(lambda: peer.session.put(key, bad) or rt.rejected > 0, 3.0, 0.02,
               what="rejection")
    peer.command_until(0.3, lambda: abs(drive.target_current_a - 0.3) < 0.005)


def test_close_leaves_zero_amps_and_disabled(start_motor: StartMotor, peer: Peer,
                                             drive: SimulatedEpos4) -> None:
    service, rt = start_motor()
    peer.command_until(1.0, lambda: abs(drive.actual_current_a - 1.0) < 0.01)
    service.close()
    assert drive.state == obj.State.SWITCH_ON_DISABLED
    assert drive.actual_current_a == 0.0


def test_hold_on_exit_leaves_the_current(start_motor: StartMotor, peer: Peer,
                                         drive: SimulatedEpos4) -> None:
    service, rt = start_motor(MotorSettings(hold_on_exit=True))
    peer.command_until(1.0, lambda: abs(drive.actual_current_a - 1.0) < 0.01)
    service.close()
    assert drive.state == obj.State.OPERATION_ENABLED
    assert drive.target_current_a == pytest.approx(1.0, abs=0.005)
