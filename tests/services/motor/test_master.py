"""The EPOS4 master against the simulated drive, through real CAN frames."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable

import can
import canopen
import pytest
from can.interfaces.virtual import VirtualBus

from common.errors import ConfigError, DeviceError, DeviceFaultError, DeviceTimeoutError
from services.motor import objects as obj
from services.motor.master import Epos4Master, MasterConfig, rated_torque_nm
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from tests.conftest import wait_until
from tests.services.motor.conftest import FrameLog


def _rpdo1(frame_log: FrameLog, node_id: int = 1) -> list[tuple[int, int]]:
    """(controlword, target torque) of every RPDO1 on the bus."""
    return [struct.unpack("<Hh", bytes(m.data)) for m in frame_log.frames(0x200 + node_id)]


def test_start_brings_the_drive_to_operation_enabled_in_cst(
        drive: SimulatedEpos4, make_master: Callable[..., Epos4Master],
        frame_log: FrameLog) -> None:
    assert drive.state == obj.State.SWITCH_ON_DISABLED
    master = make_master()
    master.start()
    assert drive.state == obj.State.OPERATION_ENABLED
    assert drive.mode == obj.Mode.CYCLIC_SYNC_TORQUE
    assert drive.nmt_state == "OPERATIONAL"
    fb = master.feedback
    assert fb.enabled and fb.fault is None and fb.mode == 10
    # The controlwords went out in the CiA 402 order, by RPDO.
    sequence = []
    for controlword, _ in _rpdo1(frame_log):
        if not sequence or sequence[-1] != controlword:
            sequence.append(controlword)
    assert sequence[:4] == [obj.CW_DISABLE_VOLTAGE, obj.CW_SHUTDOWN, obj.CW_SWITCH_ON,
                            obj.CW_ENABLE_OPERATION]
    # SYNC at the configured rate follows every RPDO (the passive log's own
    # notifier thread may see it a moment later).
    wait_until(lambda: frame_log.frames(0x080), 2.0, what="a SYNC on the bus")


def test_motor_data_read_from_the_drive(master: Epos4Master, drive: SimulatedEpos4) -> None:
    assert master.nominal_current_a == pytest.approx(drive.config.nominal_current_a)
    assert master.torque_constant_nm_per_a == pytest.approx(drive.config.torque_constant_nm_per_a)
    assert master.rated_torque_nm == pytest.approx(
        drive.config.nominal_current_a * drive.config.torque_constant_nm_per_a, rel=1e-4)


def test_a_drive_that_gives_0x6076_in_mnm_scales_the_same(
        networks: Callable[[], canopen.Network], make_master: Callable[..., Epos4Master],
        frame_log: FrameLog) -> None:
    """CiA 402 gives 0x6076 in mNm, our reading of the EPOS4 uNm: the master tells the
    two apart by the drive's own motor data, so 1 A is 1 A either way."""
    sim = SimulatedEpos4(networks(), SimulatedDriveConfig(rated_torque_unit_nm=1e-3))
    sim.start()
    try:
        master = make_master()
        master.start()
        rated_nm = sim.config.nominal_current_a * sim.config.torque_constant_nm_per_a
        assert master.rated_torque_nm == pytest.approx(rated_nm, rel=0.01)  # mNm: rounded
        master.set_current(1.0)
        wait_until(lambda: abs(sim.target_current_a - 1.0) <= 0.01, 2.0, what="1 A at the drive")
    finally:
        sim.stop()


def test_a_rated_torque_in_neither_unit_is_refused() -> None:
    assert rated_torque_nm(96_000, 0.096) == (pytest.approx(0.096), "uNm")
    assert rated_torque_nm(96, 0.096) == (pytest.approx(0.096), "mNm")
    assert rated_torque_nm(0, 0.096) == (pytest.approx(0.096), "0: nominal current x torque constant")
    with pytest.raises(DeviceError, match="neither in uNm nor in mNm"):
        rated_torque_nm(9_600, 0.096)  # 10x off either way: another motor's data
    with pytest.raises(DeviceError):
        rated_torque_nm(0, 0.0)


@pytest.mark.parametrize("current_a", [0.5, 1.0, -0.75, 1.9])
def test_current_reaches_target_torque_with_the_right_scaling(
        master: Epos4Master, drive: SimulatedEpos4, frame_log: FrameLog,
        current_a: float) -> None:
    master.set_current(current_a)
    rated_nm = drive.config.nominal_current_a * drive.config.torque_constant_nm_per_a
    expected = round(1000 * current_a * drive.config.torque_constant_nm_per_a / rated_nm)
    wait_until(lambda: (obj.CW_ENABLE_OPERATION, expected) in _rpdo1(frame_log), 2.0,
               what=f"RPDO with target torque {expected}")
    # One per mille of the rated torque is nominal/1000 of current.
    quantum_a = drive.config.nominal_current_a / 1000
    wait_until(lambda: abs(drive.target_current_a - current_a) <= quantum_a / 2 + 1e-9, 2.0,
               what="drive target current")
    wait_until(lambda: abs(master.feedback.current_a - current_a) <= quantum_a + 1e-3, 2.0,
               what="actual current reported back by TPDO")


def test_custom_motor_scaling(networks: Callable[[], canopen.Network],
                              make_master: Callable[..., Epos4Master]) -> None:
    sim = SimulatedEpos4(networks(), SimulatedDriveConfig(
        nominal_current_a=0.8, output_current_limit_a=1.6, torque_constant_nm_per_a=0.0123))
    sim.start()
    try:
        master = make_master(max_current_a=1.0)
        master.start()
        master.set_current(0.4)
        assert master.permille_for(0.4) == 500
        wait_until(lambda: abs(sim.target_current_a - 0.4) < 1e-6, 2.0, what="0.4 A")
        master.close()
    finally:
        sim.stop()


def test_set_point_is_clamped_to_max_current(master: Epos4Master, drive: SimulatedEpos4) -> None:
    master.set_current(50.0)
    assert master.commanded_current_a == pytest.approx(2.0)
    wait_until(lambda: abs(drive.target_current_a - 2.0) < 0.01, 2.0, what="2 A")
    master.set_current(-50.0)
    wait_until(lambda: abs(drive.target_current_a + 2.0) < 0.01, 2.0, what="-2 A")
    master.set_current(math.nan)
    wait_until(lambda: drive.target_current_a == 0.0, 2.0, what="NaN as 0 A")


def test_valid_for_falls_back_to_zero_not_before_the_deadline(
        master: Epos4Master, drive: SimulatedEpos4) -> None:
    valid_for_s = 0.1
    master.set_current(1.0, valid_for_s=valid_for_s)
    set_at = time.monotonic()
    wait_until(lambda: drive.target_current_a > 0.9, 2.0, what="current on")
    wait_until(lambda: drive.target_current_a == 0.0, 2.0, what="fallback to 0 A")
    assert time.monotonic() - set_at >= valid_for_s
    assert master.commanded_current_a == 0.0


def test_quick_stop_ends_at_zero_and_disabled(master: Epos4Master, drive: SimulatedEpos4) -> None:
    master.set_current(1.0)
    wait_until(lambda: drive.actual_current_a > 0.9, 2.0, what="current on")
    master.quick_stop()
    wait_until(lambda: drive.state == obj.State.SWITCH_ON_DISABLED, 2.0,
               what="quick stop then switch on disabled (option code 2)")
    assert drive.target_current_a == 0.0
    assert not master.feedback.enabled
    master.set_current(1.0)  # ignored: the controlword is not enable operation
    time.sleep(0.05)  # a few SYNC periods, to see that nothing changes
    assert drive.target_current_a == 0.0
    master.fault_reset()
    assert drive.state == obj.State.OPERATION_ENABLED


def test_close_leaves_zero_amps_and_disabled(master: Epos4Master, drive: SimulatedEpos4,
                                             frame_log: FrameLog) -> None:
    master.set_current(1.5)
    wait_until(lambda: drive.actual_current_a > 1.4, 2.0, what="current on")
    master.close()
    assert drive.state == obj.State.SWITCH_ON_DISABLED
    assert drive.target_current_a == 0.0
    assert abs(drive.actual_current_a) < 1e-3
    wait_until(lambda: _rpdo1(frame_log)[-1] == (obj.CW_DISABLE_VOLTAGE, 0), 2.0,
               what="the last RPDO1 disabling the drive")
    time.sleep(0.05)  # the passive log catches up with anything already sent
    count = len(frame_log.frames(0x080))
    time.sleep(0.05)  # a few periods: no more SYNC after close
    assert len(frame_log.frames(0x080)) == count


def test_close_with_hold_keeps_the_current(master: Epos4Master, drive: SimulatedEpos4) -> None:
    master.set_current(1.0)
    wait_until(lambda: drive.actual_current_a > 0.9, 2.0, what="current on")
    master.close(hold=True)
    assert drive.state == obj.State.OPERATION_ENABLED
    assert drive.target_current_a == pytest.approx(1.0, abs=0.005)


def test_fault_is_reported_with_its_code_and_reset(master: Epos4Master,
                                                   drive: SimulatedEpos4) -> None:
    master.set_current(1.0)
    codes: list[int] = []
    master.add_emcy_callback(codes.append)
    drive.inject_fault(obj.EMCY_OVERCURRENT)
    fb = wait_until(lambda: master.feedback.fault and master.feedback, 2.0, what="fault")
    assert fb.fault == "drive fault 0x2310" and fb.fault_code == 0x2310
    assert not fb.enabled
    assert codes[0] == obj.EMCY_OVERCURRENT
    assert master.read_error_code() == obj.EMCY_OVERCURRENT
    master.fault_reset()
    assert drive.state == obj.State.OPERATION_ENABLED
    assert master.feedback.fault is None
    assert drive.target_current_a == 0.0  # re-enabled at 0 A, not at the old set-point


def test_start_resets_a_fault_first(drive: SimulatedEpos4,
                                    make_master: Callable[..., Epos4Master]) -> None:
    drive.inject_fault(obj.EMCY_UNDERVOLTAGE)
    wait_until(lambda: drive.state == obj.State.FAULT, 2.0, what="fault")
    master = make_master()
    master.start()
    assert drive.state == obj.State.OPERATION_ENABLED


def test_persistent_fault_fails_start_and_leaves_the_drive_off(
        drive: SimulatedEpos4, make_master: Callable[..., Epos4Master]) -> None:
    drive.inject_fault(obj.EMCY_OVERTEMPERATURE, persistent=True)
    master = make_master(state_timeout_s=0.5)
    with pytest.raises(DeviceFaultError, match="0x4210"):
        master.start()
    assert drive.target_current_a == 0.0


def test_no_drive_times_out_with_a_hint(make_master: Callable[..., Epos4Master]) -> None:
    master = make_master(sdo_timeout_s=0.2)
    with pytest.raises(DeviceTimeoutError, match="--node-id"):
        master.start()


def test_position_and_velocity_in_si(drive: SimulatedEpos4,
                                     make_master: Callable[..., Epos4Master]) -> None:
    master = make_master(counts_per_rev=2000, gear_ratio=4.0, pinion_radius_m=0.005)
    master.start()
    drive.position_counts = 2000 * 4  # one pinion revolution
    drive.velocity_rpm = 240  # 4 motor rev/s = 1 pinion rev/s
    circumference_m = 2 * math.pi * 0.005
    fb = wait_until(lambda: master.feedback.position_m > 0 and master.feedback, 2.0,
                    what="position feedback")
    assert fb.position_m == pytest.approx(circumference_m)
    assert fb.velocity_m_s == pytest.approx(circumference_m)


def test_drive_going_silent_makes_the_feedback_stale(
        drive: SimulatedEpos4, make_master: Callable[..., Epos4Master]) -> None:
    master = make_master(state_timeout_s=0.2, sdo_timeout_s=0.1)
    master.start()
    drive.stop()
    fb = wait_until(lambda: master.feedback.stale and master.feedback, 2.0, what="stale")
    assert fb.fault == "no feedback from the drive" and not fb.enabled


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="rate_hz"):
        MasterConfig(rate_hz=0)
    with pytest.raises(ConfigError, match="node_id"):
        MasterConfig(node_id=200)
    with pytest.raises(ConfigError, match="max_current_a"):
        MasterConfig(max_current_a=-1)


def test_fault_reset_sets_a_rebooted_drive_up_again(
        master: Epos4Master, drive: SimulatedEpos4,
        networks: Callable[[], canopen.Network]) -> None:
    master.set_current(1.0)
    wait_until(lambda: drive.target_current_a > 0.9, 2.0, what="current on")
    networks().nmt.send_command(129)  # someone resets the drive: PDO set-up lost
    wait_until(lambda: drive.state == obj.State.SWITCH_ON_DISABLED, 2.0, what="reboot")
    fb = wait_until(lambda: master.feedback.stale and master.feedback, 2.0, what="stale")
    assert fb.fault == "no feedback from the drive"
    master.fault_reset()
    assert drive.state == obj.State.OPERATION_ENABLED
    assert drive.mode == obj.Mode.CYCLIC_SYNC_TORQUE
    assert drive.target_current_a == 0.0
    master.set_current(0.5)
    wait_until(lambda: abs(drive.target_current_a - 0.5) < 0.005, 2.0, what="0.5 A")
    assert master.send_errors == 0


def test_cycle_periods_written_to_the_drive(drive: SimulatedEpos4,
                                            make_master: Callable[..., Epos4Master],
                                            networks: Callable[[], canopen.Network]) -> None:
    master = make_master(rate_hz=50)
    master.start()
    probe = canopen.RemoteNode(1, master.node.object_dictionary)
    networks().add_node(probe)
    assert probe.sdo[obj.COMMUNICATION_CYCLE_PERIOD].raw == 20000
    assert probe.sdo[obj.INTERPOLATION_TIME_PERIOD][1].raw == 20
    assert probe.sdo[obj.INTERPOLATION_TIME_PERIOD][2].raw == -3
    assert probe.sdo[obj.CONSUMER_HEARTBEAT_TIME][1].raw == (127 << 16) | MasterConfig().watchdog_ms
    assert probe.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw == obj.AbortConnectionOption.QUICK_STOP


class _FailingBus(VirtualBus):
    """python-can's virtual bus whose sends fail while ``failing`` is set."""

    failing = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.failing:
            raise can.CanOperationError("bus off (test)")
        super().send(msg, timeout)


def test_a_failing_bus_is_counted_and_sync_resumes_with_it(
        drive: SimulatedEpos4, can_channel: str) -> None:
    bus = _FailingBus(channel=can_channel)
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    master = Epos4Master(network, MasterConfig(max_current_a=2.0))
    try:
        master.start()
        master.set_current(0.5)
        bus.failing = True
        fb = wait_until(lambda: master.feedback.stale and master.feedback, 2.0, what="stale")
        assert fb.fault == "no feedback from the drive"
        assert master.send_errors > 0 and "bus off (test)" in (master.last_error or "")
        syncs = drive.sync_count
        bus.failing = False
        wait_until(lambda: drive.sync_count > syncs + 5, 2.0, what="SYNC again")
        assert master.wait_for(lambda fb: fb.enabled and abs(fb.current_a - 0.5) < 0.005, 2.0)
    finally:
        master.close()
        network.disconnect()
