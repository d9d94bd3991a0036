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
from common.messages import CurrentCommand, MotorState, decode, encode
from services.motor import objects as obj
from services.motor.master import Epos4Master, MasterConfig
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from tests.conftest import ProcessManager, wait_until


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


def test_killed_service_process_makes_the_drive_fault_to_zero_amps(
        processes: ProcessManager, can_server: LoopbackCanServer,
        remote_network: canopen.Network, zenoh_router: str,
        zenoh_session: zenoh.Session, rig_name: str) -> None:
    drive = SimulatedEpos4(remote_network, SimulatedDriveConfig(node_id=4))
    drive.start()
    try:
        motor = processes.python(
            "-m", "services.motor", "--rig", rig_name, "--connect", zenoh_router,
            *can_server.args, "--node-id", "4", name="motor")
        key = keys.full_key(rig_name, keys.CURRENT_CMD)

        def commanded() -> bool:
            assert motor.alive, motor.output()
            msg = CurrentCommand(stamp_ns=time.time_ns(), current_a=0.6, grip_force_n=2.0,
                                 cause_stamp_ns=time.time_ns())
            zenoh_session.put(key, encode(msg))
            return abs(drive.actual_current_a - 0.6) < 0.01

        wait_until(commanded, 20.0, 0.02, what="0.6 A on the drive")
        motor.stop(signal.SIGKILL)  # no clean-up at all: the drive's watchdog acts
        wait_until(lambda: drive.state == obj.State.FAULT, 5.0, what="heartbeat-loss fault")
        assert drive.actual_current_a == 0.0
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
