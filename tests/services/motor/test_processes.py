"""Separate processes over the loopback CAN server (python-can-remote on 127.0.0.1):
the simulated drive as its own process, and the motor service as its own process."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator

import canopen
import pytest
import zenoh

from common import keys
from common.canbus import LoopbackCanServer, open_bus
from common.messages import CurrentCommand, Estop, MotorState, decode, encode
from services.motor import objects as obj
from services.motor.master import Epos4Master, MasterConfig
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from tests.conftest import ProcessManager, ServiceProcess, wait_until


@pytest.fixture
def can_server() -> Iterator[LoopbackCanServer]:
    with LoopbackCanServer() as server:
        yield server


@pytest.fixture
def remote_network(can_server: LoopbackCanServer) -> Iterator[canopen.Network]:
    network = canopen.Network(open_bus(can_server.settings))
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    yield network
    network.disconnect()


def test_master_drives_the_standalone_simulated_drive(
        processes: ProcessManager, can_server: LoopbackCanServer,
        remote_network: canopen.Network) -> None:
    drive = processes.python("-m", "services.motor.simulated", *can_server.args, "--node-id", "3",
                             name="drive")
    drive.wait_for_output("simulated EPOS4 node 3", timeout_s=20.0)
    master = Epos4Master(remote_network, MasterConfig(node_id=3, max_current_a=2.0))
    try:
        master.start()
        assert master.feedback.enabled and master.feedback.mode == obj.Mode.CYCLIC_SYNC_TORQUE
        master.set_current(0.8)
        assert master.wait_for(lambda fb: abs(fb.current_a - 0.8) < 0.005, 5.0)
    finally:
        master.close()
    assert master.feedback.state == obj.State.SWITCH_ON_DISABLED
    assert master.feedback.current_a == 0.0
    assert drive.stop(signal.SIGTERM) == 0, drive.output()


def test_service_process_sigterm_leaves_zero_amps_and_disabled(
        processes: ProcessManager, can_server: LoopbackCanServer,
        remote_network: canopen.Network, zenoh_router: str,
        zenoh_session: zenoh.Session, rig_name: str) -> None:
    drive = SimulatedEpos4(remote_network, SimulatedDriveConfig(node_id=2))
    drive.start()
    try:
        motor = processes.python(
            "-m", "services.motor", "--rig", rig_name, "--connect", zenoh_router,
            *can_server.args, "--node-id", "2", "--max-current-a", "1.5", name="motor")
        wait_until(lambda: drive.state == obj.State.OPERATION_ENABLED or not motor.alive,
                   20.0, what="operation enabled")
        assert motor.alive, motor.output()
        states: list[MotorState] = []
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            with lock:
                states.append(decode(sample.payload.to_bytes(), MotorState))

        zenoh_session.declare_subscriber(keys.full_key(rig_name, keys.MOTOR_STATE), on_state)
        key = keys.full_key(rig_name, keys.CURRENT_CMD)

        def commanded() -> bool:
            msg = CurrentCommand(stamp_ns=time.time_ns(), current_a=1.0, grip_force_n=2.0,
                                 cause_stamp_ns=time.time_ns())
            zenoh_session.put(key, encode(msg))
            with lock:
                last = states[-1] if states else None
            return last is not None and abs(last.current_a - 1.0) < 0.01 and last.enabled

        wait_until(commanded, 20.0, 0.02, what="1 A reported in motor/state")
        assert abs(drive.actual_current_a - 1.0) < 0.01
        assert motor.stop(signal.SIGTERM, timeout_s=10.0) == 0, motor.output()
        assert drive.state == obj.State.SWITCH_ON_DISABLED
        assert drive.actual_current_a == 0.0
    finally:
        drive.stop()


class CurrentProbe:
    """Samples the simulated drive's actual current and state in a thread (every
    millisecond or so) until stopped: the dips a master would cause."""

    def __init__(self, drive: SimulatedEpos4) -> None:
        self.drive = drive
        self.samples: list[tuple[float, float, obj.State]] = []  # (monotonic s, A, state)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            self.samples.append((time.monotonic(), self.drive.actual_current_a,
                                 self.drive.state))

    def stop(self) -> list[tuple[float, float, obj.State]]:
        self._stop.set()
        self._thread.join(timeout=2.0)
        return self.samples


def _command_until_held(motor: ServiceProcess, session: zenoh.Session, rig: str,
                        drive: SimulatedEpos4, current_a: float) -> None:
    key = keys.full_key(rig, keys.CURRENT_CMD)

    def held() -> bool:
        assert motor.alive, motor.output()
        msg = CurrentCommand(stamp_ns=time.time_ns(), current_a=current_a, grip_force_n=2.0,
                             cause_stamp_ns=time.time_ns())
        session.put(key, encode(msg))
        return abs(drive.actual_current_a - current_a) < 0.01

    wait_until(held, 20.0, 0.02, what=f"{current_a} A on the drive")


def test_killed_service_process_leaves_the_current_on_for_the_watchdog_time_then_quick_stop(
        processes: ProcessManager, can_server: LoopbackCanServer,
        remote_network: canopen.Network, zenoh_router: str,
        zenoh_session: zenoh.Session, rig_name: str) -> None:
    """A gripper's safe state is holding: the drive keeps the current for the
    heartbeat consumer time 0x1016 after the master died, then reacts as 0x6007
    (quick stop by default): 0 A, switch on disabled, no fault latched."""
    drive = SimulatedEpos4(remote_network, SimulatedDriveConfig(node_id=4))
    drive.start()
    try:
        motor = processes.python(
            "-m", "services.motor", "--rig", rig_name, "--connect", zenoh_router,
            *can_server.args, "--node-id", "4", "--watchdog-ms", "600", name="motor")
        _command_until_held(motor, zenoh_session, rig_name, drive, 0.6)
        probe = CurrentProbe(drive)
        killed = time.monotonic()
        motor.stop(signal.SIGKILL)  # no clean-up at all: the drive's watchdog acts
        wait_until(lambda: drive.master_losses == 1, 10.0, what="heartbeat loss")
        wait_until(lambda: drive.state == obj.State.SWITCH_ON_DISABLED, 5.0,
                   what="quick stop to switch on disabled")
        samples = probe.stop()
        assert drive.actual_current_a == 0.0
        held = [(t, a) for t, a, state in samples if state == obj.State.OPERATION_ENABLED]
        assert held and min(a for _, a in held) > 0.59  # held, not released
        # The bound is the consumer time after the last heartbeat (sent every 100 ms
        # before the kill): held for at least 600 - 100 ms. A lower bound by design.
        print(f"lost master: held {held[-1][0] - killed:.2f} s after the kill (consumer 0.6 s)")
        assert held[-1][0] - killed >= 0.45
    finally:
        drive.stop()


def test_restarted_service_takes_over_the_enabled_drive_without_a_current_dip(
        processes: ProcessManager, can_server: LoopbackCanServer,
        remote_network: canopen.Network, zenoh_router: str,
        zenoh_session: zenoh.Session, rig_name: str) -> None:
    """SIGKILL, then a new motor service: it finds the drive enabled in CST and
    takes it over at the current it holds (no start-up sequence); estop then
    still releases at once."""
    drive = SimulatedEpos4(remote_network, SimulatedDriveConfig(node_id=5))
    drive.start()
    # The take-over is the subject, not the bound: a consumer time no loaded
    # machine outlasts while the second process starts.
    args = ("-m", "services.motor", "--rig", rig_name, "--connect", zenoh_router,
            *can_server.args, "--node-id", "5", "--watchdog-ms", "30000")
    try:
        first = processes.python(*args, name="motor1")
        _command_until_held(first, zenoh_session, rig_name, drive, 0.6)
        syncs_before = drive.sync_count
        probe = CurrentProbe(drive)
        beats: list[float] = []
        remote_network.subscribe(0x700 + 127, lambda *_: beats.append(time.monotonic()))
        killed = time.monotonic()
        first.stop(signal.SIGKILL)
        second = processes.python(*args, name="motor2")
        second.wait_for_output("took over the enabled drive", timeout_s=30.0)
        took_over = time.monotonic()
        first_beat = next(t for t in beats if t > killed + 0.01)
        print(f"take-over: kill to the new master's first heartbeat {first_beat - killed:.2f} s,"
              f" to 'took over' {took_over - killed:.2f} s")
        wait_until(lambda: drive.sync_count > syncs_before + 50, 10.0,
                   what="the new master's SYNC")
        samples = probe.stop()
        currents = [a for _, a, _ in samples]
        assert {state for _, _, state in samples} == {obj.State.OPERATION_ENABLED}
        lowest = min(currents)
        print(f"take-over: {len(samples)} samples, lowest {lowest:.4f} A of 0.6 A")
        assert lowest >= 0.97 * 0.6, second.output()
        assert drive.master_losses == 0
        # and the new service commands the drive as the first did
        _command_until_held(second, zenoh_session, rig_name, drive, 0.3)
        zenoh_session.put(keys.full_key(rig_name, keys.ESTOP), encode(Estop(reason="test")))
        wait_until(lambda: drive.state == obj.State.SWITCH_ON_DISABLED
                   and drive.actual_current_a == 0.0, 5.0, what="estop to 0 A")
        assert second.stop(signal.SIGTERM, timeout_s=10.0) == 0, second.output()
    finally:
        drive.stop()


def test_service_without_a_drive_exits_1_with_a_hint(processes: ProcessManager,
                                                     rig_name: str) -> None:
    motor = processes.python("-m", "services.motor", "--rig", rig_name, "--can-interface",
                             "virtual", "--can-channel", f"nodrive-{rig_name}", name="motor")
    assert motor.wait(timeout_s=30.0) == 1
    assert "did not answer by SDO" in motor.output()


def test_bad_flag_exits_2(processes: ProcessManager) -> None:
    motor = processes.python("-m", "services.motor", "--rate-hz", "0", name="motor")
    assert motor.wait(timeout_s=30.0) == 2
    assert "rate_hz" in motor.output()
