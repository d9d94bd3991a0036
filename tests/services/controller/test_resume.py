"""A restarted controller resumes from the grip the drive holds (``motor/state``),
not from its start-up grip: a real controller process against a fake motor/state
publisher on a real zenoh session; the rules on the simulated clock."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from common import keys
from common.inprocess import InProcessBus
from common.messages import CurrentCommand, MotorState, SlipEstimate, decode, encode
from common.transmission import Transmission
from services.controller.service import ControllerService, ControllerSettings
from tests.conftest import ProcessManager, ServiceProcess, wait_until

HELD_N = 20.2  # the grip the controller found on the drive
HELD_A = Transmission().current_for_force_a(HELD_N)


class FakeMotor:
    """Publishes a MotorState every 10 ms (the motor rate) until closed."""

    def __init__(self, session: zenoh.Session, rig: str, current_a: float,
                 enabled: bool = True) -> None:
        self._pub = session.declare_publisher(keys.full_key(rig, keys.MOTOR_STATE))
        self._msg = MotorState(stamp_ns=0, current_a=current_a, position_m=0.0,
                               velocity_m_s=0.0, enabled=enabled)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(0.01):
            self._msg.seq = seq
            self._pub.put(encode(self._msg))
            seq += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._pub.undeclare()


class Commands:
    """Every CurrentCommand the controller publishes."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self._lock = threading.Lock()
        self.received: list[CurrentCommand] = []
        self._sub = session.declare_subscriber(keys.full_key(rig, keys.CURRENT_CMD), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.received.append(decode(sample.payload.to_bytes(), CurrentCommand))

    def first(self) -> CurrentCommand | None:
        with self._lock:
            return self.received[0] if self.received else None

    def all(self) -> list[CurrentCommand]:
        with self._lock:
            return list(self.received)


@pytest.fixture
def commands(zenoh_session: zenoh.Session, rig_name: str) -> Iterator[Commands]:
    c = Commands(zenoh_session, rig_name)
    yield c
    c._sub.undeclare()


def _controller(processes: ProcessManager, router: str, rig: str, *flags: str) -> ServiceProcess:
    return processes.python("-m", "services.controller", "--rig", rig, "--connect", router,
                            "--log-level", "INFO", *flags, name="controller")


def test_restarted_controller_starts_from_the_grip_the_drive_holds(
        processes: ProcessManager, zenoh_router: str, zenoh_session: zenoh.Session,
        rig_name: str, commands: Commands) -> None:
    motor = FakeMotor(zenoh_session, rig_name, HELD_A)
    try:
        started = time.monotonic()
        ctl = _controller(processes, zenoh_router, rig_name)
        wait_until(lambda: commands.first() is not None or not ctl.alive, 30.0,
                   what="the controller's first command")
        print(f"resume: process start to the first command {time.monotonic() - started:.2f} s")
        wait_until(lambda: len(commands.all()) >= 3 or not ctl.alive, 30.0,
                   what="the controller's first commands")
        assert ctl.alive, ctl.output()
        sent = commands.all()
        assert sent[0].grip_force_n == pytest.approx(HELD_N, rel=1e-6)
        assert min(c.current_a for c in sent) == pytest.approx(HELD_A, rel=1e-6)
        ctl.wait_for_output("(motor/state)", timeout_s=5.0)
        assert ctl.stop(signal.SIGTERM, timeout_s=10.0) == 0, ctl.output()
    finally:
        motor.close()


def test_without_motor_state_the_controller_falls_back_to_its_start_up_grip(
        processes: ProcessManager, zenoh_router: str, rig_name: str,
        commands: Commands) -> None:
    ctl = _controller(processes, zenoh_router, rig_name, "--resume-wait-ms", "300",
                      "--initial-grip-force-n", "1.5")
    wait_until(lambda: commands.first() is not None or not ctl.alive, 30.0,
               what="the controller's first command")
    assert ctl.alive, ctl.output()
    first = commands.first()
    assert first is not None and first.grip_force_n == 1.5
    # nothing on the bus at all: the wait is 5 x 300 ms from its start
    ctl.wait_for_output("no motor/state, wrench or estimate within 1500 ms", timeout_s=5.0)
    assert ctl.stop(signal.SIGTERM, timeout_s=10.0) == 0, ctl.output()


# --- the rules, on the simulated clock ---------------------------------------------------

def _run(states: list[MotorState], estimate_first: bool = False) -> ControllerService:
    with InProcessBus(status_period_s=None) as bus:
        controller = ControllerService(ControllerSettings(resume_wait_ms=500.0))
        bus.add(controller)
        feeder = bus.runtime("feeder")
        if estimate_first:
            feeder.publish(keys.SLIP, SlipEstimate(
                stamp_ns=bus.now_ns, phi=0.2, gamma=0.8, alpha=0.0, contact_radius_m=0.005,
                eccentricity=(0.0, 0.0), displacement_m=0.0, tangential_force_n=1.0,
                normal_force_n=5.0, valid=False, reason="registering_template", frame_seq=0,
                wrench_skew_ns=0))
            bus.run_for(0.01)
        for msg in states:
            feeder.publish(keys.MOTOR_STATE, msg)
        bus.run_for(0.1)
        return controller


def _state(current_a: float, enabled: bool = True, fault: str | None = None) -> MotorState:
    return MotorState(stamp_ns=0, current_a=current_a, position_m=0.0, velocity_m_s=0.0,
                      enabled=enabled, fault=fault)


def test_a_drive_holding_less_than_the_start_up_grip_starts_at_the_start_up_grip() -> None:
    controller = _run([_state(0.0)])  # a cold start: the motor service enabled at 0 A
    assert controller.resumed_from == "start-up grip"
    assert controller.core.grip_force_n == 1.0


def test_a_disabled_or_faulted_drive_holds_nothing() -> None:
    for state in (_state(HELD_A, enabled=False), _state(HELD_A, fault="estop: button")):
        controller = _run([state])
        assert controller.resumed_from == "start-up grip"
        assert controller.core.grip_force_n == 1.0


def test_the_grip_resumed_from_is_within_the_force_limits() -> None:
    controller = _run([_state(10.0)])  # 520 N by the transmission
    assert controller.resumed_from == "motor/state"
    assert controller.core.grip_force_n == controller.settings.control.max_grip_force_n


def test_only_the_first_motor_state_counts_and_an_estimate_first_does_not_end_the_wait() -> None:
    controller = _run([_state(HELD_A), _state(0.0)])
    assert controller.core.grip_force_n == pytest.approx(HELD_N)
    controller = _run([_state(HELD_A)], estimate_first=True)
    assert controller.resumed_from == "motor/state"
    assert controller.core.grip_force_n == pytest.approx(HELD_N)
    assert controller.estimates_seen == 0  # the estimate of the wait was not acted on


def _estimate(stamp_ns: int, reason: str = "registering_template") -> SlipEstimate:
    return SlipEstimate(stamp_ns=stamp_ns, phi=0.2, gamma=0.8, alpha=0.0, contact_radius_m=0.005,
                        eccentricity=(0.0, 0.0), displacement_m=0.0, tangential_force_n=1.0,
                        normal_force_n=5.0, valid=False, reason=reason, frame_seq=0, wrench_skew_ns=0)


def test_estimates_without_motor_state_are_acted_on_after_the_wait_and_a_gross_slip_at_once() -> None:
    with InProcessBus(status_period_s=None) as bus:
        controller = ControllerService(ControllerSettings(resume_wait_ms=500.0))
        bus.add(controller)
        feeder = bus.runtime("feeder")
        feeder.publish(keys.SLIP, _estimate(bus.now_ns))
        bus.run_for(0.4)
        assert controller.resumed_from is None and controller.estimates_seen == 0
        bus.run_for(0.2)  # past the wait: the start-up grip, then estimates count
        feeder.publish(keys.SLIP, _estimate(bus.now_ns))
        bus.run_for(0.01)
        assert controller.resumed_from == "start-up grip" and controller.estimates_seen == 1
    with InProcessBus(status_period_s=None) as bus:
        controller = ControllerService(ControllerSettings(resume_wait_ms=500.0))
        bus.add(controller)
        bus.runtime("feeder").publish(keys.SLIP, _estimate(bus.now_ns, "gross_slip"))
        bus.run_for(0.01)
        assert controller.resumed_from == "start-up grip" and controller.estimates_seen == 1
