"""The simulated EPOS4 as any CiA 402 master sees it, through real CAN frames.

These tests drive the simulator with canopen's own ``RemoteNode`` and
``BaseNode402``, not with our master, so that the simulator is checked against
CiA 301/402 rather than against our own reading of it."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from services.motor import objects as obj
from services.motor.od import build_object_dictionary
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from tests.conftest import wait_until
from tests.services.motor.conftest import FrameLog

#: the test's SDO client waits this long for a reply (canopen's default is 0.3 s): the
#: simulated drive answers from a Python thread, which a loaded machine can keep off the
#: CPU for longer (make test had one "No SDO response received" of hundreds)
SDO_TIMEOUT_S = 2.0


def _remote(network: canopen.Network, node_id: int = 1) -> canopen.RemoteNode:
    node = canopen.RemoteNode(node_id, build_object_dictionary(node_id))
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
    network.add_node(node)
    return node


def test_boot_up_message_and_switch_on_disabled(
        networks: Callable[[], canopen.Network], frame_log: FrameLog) -> None:
    sim = SimulatedEpos4(networks(), SimulatedDriveConfig(node_id=7))
    sim.start()
    try:
        boot = wait_until(lambda: frame_log.frames(0x707), 2.0, what="boot-up frame")
        assert bytes(boot[0].data) == b"\x00"
        assert sim.state == obj.State.SWITCH_ON_DISABLED
        assert sim.nmt_state == "PRE-OPERATIONAL"
        node = _remote(networks(), 7)
        assert node.sdo[obj.STATUSWORD].raw & 0x4F == 0x40
        assert node.sdo[obj.DEVICE_TYPE].raw == obj.DEVICE_TYPE_SERVO_402
        assert node.sdo[obj.MOTOR_DATA][obj.MOTOR_TORQUE_CONSTANT_SUB].raw == 36900
    finally:
        sim.stop()


def test_heartbeat_follows_0x1017(drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
                                  frame_log: FrameLog) -> None:
    node = _remote(networks())
    node.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw = 20
    beats = wait_until(lambda: len(frame_log.frames(0x701)) >= 4 and frame_log.frames(0x701),
                       2.0, what="heartbeats")
    assert bytes(beats[-1].data) == bytes([127])  # pre-operational
    node.nmt.state = "OPERATIONAL"
    wait_until(lambda: bytes(frame_log.frames(0x701)[-1].data) == bytes([5]), 2.0,
               what="operational heartbeat")


def test_basenode402_enables_cst_and_sets_target_torque(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    network = networks()
    node = BaseNode402(1, build_object_dictionary(1))
    network.add_node(node)
    node.nmt.state = "PRE-OPERATIONAL"
    # PDOs configured by SDO through canopen's own PDO code: the statusword on
    # every SYNC, the controlword event-driven (applied at once).
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(obj.STATUSWORD)
    node.tpdo[1].add_variable(obj.MODES_OF_OPERATION_DISPLAY)
    node.tpdo[1].trans_type = obj.PDO_TRANS_SYNC_EVERY
    node.tpdo[1].cob_id = 0x181
    node.tpdo[1].enabled = True
    node.tpdo[1].save()
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(obj.CONTROLWORD)
    node.rpdo[1].add_variable(obj.MODES_OF_OPERATION)
    node.rpdo[1].trans_type = obj.PDO_TRANS_EVENT
    node.rpdo[1].cob_id = 0x201
    node.rpdo[1].enabled = True
    node.rpdo[1].save()
    node.setup_402_state_machine(read_pdos=False)
    node.nmt.state = "OPERATIONAL"
    network.sync.start(0.01)
    try:
        _basenode402_to_torque(drive, node)
    finally:
        network.sync.stop()


def _basenode402_to_torque(drive: SimulatedEpos4, node: BaseNode402) -> None:
    wait_until(lambda: node.tpdo_values.get(obj.STATUSWORD), 2.0, what="statusword TPDO")

    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    assert drive.state == obj.State.OPERATION_ENABLED
    assert node.state == "OPERATION ENABLED"

    node.sdo[obj.TARGET_TORQUE].raw = 500  # half the rated torque = half the nominal current
    nominal_a = drive.config.nominal_current_a
    assert drive.target_current_a == pytest.approx(0.5 * nominal_a, rel=1e-3)
    wait_until(lambda: abs(drive.actual_current_a - 0.5 * nominal_a) < 1e-3, 2.0,
               what="current settled")
    averaged_ma = node.sdo[obj.CURRENT_ACTUAL_VALUES][obj.CURRENT_ACTUAL_AVERAGED_SUB].raw
    assert averaged_ma == pytest.approx(500 * nominal_a, abs=2)
    assert node.sdo[obj.TORQUE_ACTUAL_VALUE].raw == pytest.approx(500, abs=1)

    node.state = "SWITCH ON DISABLED"
    assert drive.target_current_a == 0.0


def _enable(node: canopen.RemoteNode) -> None:
    node.sdo[obj.MODES_OF_OPERATION].raw = obj.Mode.CYCLIC_SYNC_TORQUE
    for controlword in (obj.CW_SHUTDOWN, obj.CW_SWITCH_ON, obj.CW_ENABLE_OPERATION):
        node.sdo[obj.CONTROLWORD].raw = controlword


def test_state_machine_step_by_step(drive: SimulatedEpos4,
                                    networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    steps = [
        (obj.CW_SHUTDOWN, obj.State.READY_TO_SWITCH_ON),
        (obj.CW_SWITCH_ON, obj.State.SWITCHED_ON),
        (obj.CW_ENABLE_OPERATION, obj.State.OPERATION_ENABLED),
        (obj.CW_SWITCH_ON, obj.State.SWITCHED_ON),  # disable operation
        (obj.CW_SHUTDOWN, obj.State.READY_TO_SWITCH_ON),
        (obj.CW_ENABLE_OPERATION, obj.State.OPERATION_ENABLED),  # 3 and 4 at once
        (obj.CW_DISABLE_VOLTAGE, obj.State.SWITCH_ON_DISABLED),
        (obj.CW_SWITCH_ON, obj.State.SWITCH_ON_DISABLED),  # no transition from there
    ]
    for controlword, state in steps:
        node.sdo[obj.CONTROLWORD].raw = controlword
        assert drive.state == state, f"after controlword 0x{controlword:04X}"
        assert obj.state_of_statusword(node.sdo[obj.STATUSWORD].raw) == state


def test_torque_ignored_outside_mode_10_and_clamped_to_limits(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    node.sdo[obj.MODES_OF_OPERATION].raw = obj.Mode.CYCLIC_SYNC_VELOCITY
    for controlword in (obj.CW_SHUTDOWN, obj.CW_SWITCH_ON, obj.CW_ENABLE_OPERATION):
        node.sdo[obj.CONTROLWORD].raw = controlword
    node.sdo[obj.TARGET_TORQUE].raw = 500
    assert drive.target_current_a == 0.0
    node.sdo[obj.MODES_OF_OPERATION].raw = obj.Mode.CYCLIC_SYNC_TORQUE
    assert drive.target_current_a > 0
    node.sdo[obj.TARGET_TORQUE].raw = 30000  # far beyond max torque and current limit
    assert drive.target_current_a == pytest.approx(drive.config.output_current_limit_a)
    node.sdo[obj.TARGET_TORQUE].raw = -30000
    assert drive.target_current_a == pytest.approx(-drive.config.output_current_limit_a)


def test_first_order_current_loop(networks: Callable[[], canopen.Network]) -> None:
    tau_s = 0.05
    sim = SimulatedEpos4(networks(), SimulatedDriveConfig(current_time_constant_s=tau_s))
    sim.start()
    try:
        node = _remote(networks())
        _enable(node)
        node.sdo[obj.TARGET_TORQUE].raw = 1000
        target = sim.target_current_a
        samples = []
        t_end = time.monotonic() + 10 * tau_s
        while time.monotonic() < t_end:
            samples.append(sim.actual_current_a)
            time.sleep(tau_s / 10)  # sampling interval of the measurement, not a wait on a peer
        assert samples[0] < 0.9 * target
        assert all(b >= a for a, b in zip(samples, samples[1:], strict=False))
        assert samples[-1] == pytest.approx(target, rel=1e-3)
    finally:
        sim.stop()


def test_injected_fault_sends_emcy_and_resets_on_a_rising_edge(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    _enable(node)
    node.sdo[obj.TARGET_TORQUE].raw = 500
    drive.inject_fault(obj.EMCY_OVERVOLTAGE)
    active = wait_until(lambda: node.emcy.active, 2.0, what="EMCY")
    assert active[0].code == obj.EMCY_OVERVOLTAGE
    assert active[0].register & obj.ERR_REG_VOLTAGE
    assert drive.target_current_a == 0.0
    wait_until(lambda: drive.state == obj.State.FAULT, 2.0, what="fault state")
    assert node.sdo[obj.STATUSWORD].raw & obj.Sw.FAULT
    assert node.sdo[obj.ERROR_CODE].raw == obj.EMCY_OVERVOLTAGE
    node.sdo[obj.CONTROLWORD].raw = obj.CW_ENABLE_OPERATION  # ignored in fault
    assert drive.state == obj.State.FAULT
    node.sdo[obj.CONTROLWORD].raw = obj.CW_FAULT_RESET
    assert drive.state == obj.State.SWITCH_ON_DISABLED
    assert node.sdo[obj.ERROR_CODE].raw == 0
    wait_until(lambda: node.emcy.log[-1].code == obj.EMCY_NO_ERROR, 2.0, what="EMCY reset")
    assert node.emcy.active == []


def test_persistent_fault_refuses_reset_until_cleared(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    drive.inject_fault(obj.EMCY_OVERTEMPERATURE, persistent=True)
    wait_until(lambda: drive.state == obj.State.FAULT, 2.0, what="fault state")
    node.sdo[obj.CONTROLWORD].raw = 0
    node.sdo[obj.CONTROLWORD].raw = obj.CW_FAULT_RESET
    assert drive.state == obj.State.FAULT
    drive.clear_fault()
    node.sdo[obj.CONTROLWORD].raw = 0
    node.sdo[obj.CONTROLWORD].raw = obj.CW_FAULT_RESET
    assert drive.state == obj.State.SWITCH_ON_DISABLED


@pytest.mark.parametrize(("option", "final"), [
    (2, obj.State.SWITCH_ON_DISABLED), (6, obj.State.QUICK_STOP_ACTIVE)])
def test_quick_stop_follows_the_option_code(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
        option: int, final: obj.State) -> None:
    node = _remote(networks())
    node.sdo[obj.QUICK_STOP_OPTION_CODE].raw = option
    _enable(node)
    node.sdo[obj.TARGET_TORQUE].raw = 500
    node.sdo[obj.CONTROLWORD].raw = obj.CW_QUICK_STOP
    assert drive.target_current_a == 0.0
    wait_until(lambda: drive.state == final and abs(drive.actual_current_a) < 1e-3, 2.0,
               what=f"{final.name} at 0 A")
    if final == obj.State.QUICK_STOP_ACTIVE:
        assert not node.sdo[obj.STATUSWORD].raw & obj.Sw.QUICK_STOP  # active low
        node.sdo[obj.CONTROLWORD].raw = obj.CW_ENABLE_OPERATION  # transition 16
        assert drive.state == obj.State.OPERATION_ENABLED


def test_sync_pdos_apply_on_sync(drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
                                 frame_log: FrameLog) -> None:
    network = networks()
    node = _remote(network)
    _enable(node)
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(obj.CONTROLWORD)
    node.rpdo[1].add_variable(obj.TARGET_TORQUE)
    node.rpdo[1].trans_type = 1
    node.rpdo[1].cob_id = 0x201
    node.rpdo[1].enabled = True
    node.rpdo[1].save()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(obj.STATUSWORD)
    node.tpdo[1].trans_type = 2  # every second SYNC
    node.tpdo[1].cob_id = 0x181
    node.tpdo[1].enabled = True
    node.tpdo[1].save()
    node.nmt.state = "OPERATIONAL"
    node.rpdo[1][obj.CONTROLWORD].raw = obj.CW_ENABLE_OPERATION
    node.rpdo[1][obj.TARGET_TORQUE].raw = 250
    node.rpdo[1].transmit()
    wait_until(lambda: drive.rpdo_count == 1, 2.0, what="RPDO received")
    assert drive.target_current_a == 0.0  # not before the SYNC
    frame_log.clear()
    for _ in range(4):
        network.sync.transmit()
    wait_until(lambda: drive.sync_count == 4, 2.0, what="4 SYNCs")
    assert drive.target_current_a == pytest.approx(0.25 * drive.config.nominal_current_a, rel=1e-3)
    wait_until(lambda: len(frame_log.frames(0x181)) == 2, 2.0, what="2 TPDOs for 4 SYNCs")


def test_nmt_reset_node_reboots_to_switch_on_disabled(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
        frame_log: FrameLog) -> None:
    node = _remote(networks())
    _enable(node)
    node.sdo[obj.TARGET_TORQUE].raw = 500
    frame_log.clear()
    node.nmt.state = "RESET"
    wait_until(lambda: frame_log.frames(0x701), 2.0, what="boot-up after reset")
    assert drive.state == obj.State.SWITCH_ON_DISABLED
    assert drive.target_current_a == 0.0
    assert node.sdo[obj.MODES_OF_OPERATION].raw == 0


def test_rig_inputs_show_in_the_objects(drive: SimulatedEpos4,
                                        networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    drive.set_shaft_motion(angle_rad=2 * 3.141592653589793, velocity_rad_s=2 * 3.141592653589793)
    assert node.sdo[obj.POSITION_ACTUAL_VALUE].raw == drive.config.counts_per_rev
    assert node.sdo[obj.VELOCITY_ACTUAL_VALUE].raw == 60
    drive.position_counts = -12
    assert node.sdo[obj.POSITION_ACTUAL_VALUE].raw == -12


def _lose_the_master(node: canopen.RemoteNode, network: canopen.Network, option: int) -> None:
    """Enable the drive at 500 per mille watching node 100's heartbeat (50 ms),
    with abort connection option ``option``; beat a few times, then fall silent."""
    node.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw = option
    node.sdo[obj.CONSUMER_HEARTBEAT_TIME][1].raw = (100 << 16) | 50  # node 100, 50 ms
    _enable(node)
    node.sdo[obj.TARGET_TORQUE].raw = 500
    for _ in range(5):  # a live producer (20 ms period) keeps the drive as it is
        network.send_message(0x700 + 100, bytes([5]))
        time.sleep(0.02)


def test_no_heartbeat_seen_yet_means_no_watch(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    node.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw = obj.AbortConnectionOption.FAULT
    node.sdo[obj.CONSUMER_HEARTBEAT_TIME][1].raw = (100 << 16) | 50
    _enable(node)
    time.sleep(0.1)  # longer than the consumer time: nothing to watch yet (CiA 301)
    assert drive.state == obj.State.OPERATION_ENABLED and drive.master_losses == 0


def test_master_lost_with_no_action_holds_the_current(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
        frame_log: FrameLog) -> None:
    network = networks()
    node = _remote(network)
    _lose_the_master(node, network, obj.AbortConnectionOption.NO_ACTION)
    target = drive.target_current_a
    assert target > 0
    wait_until(lambda: drive.master_losses == 1, 2.0, what="heartbeat loss")
    emcy = wait_until(lambda: frame_log.frames(0x81), 2.0, what="EMCY")
    assert int.from_bytes(bytes(emcy[-1].data[:2]), "little") == obj.EMCY_CAN_HEARTBEAT
    assert drive.state == obj.State.OPERATION_ENABLED
    assert drive.target_current_a == target
    assert drive.actual_current_a == pytest.approx(target, rel=1e-3)


def test_master_lost_with_fault_needs_a_reset_communication(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
        frame_log: FrameLog) -> None:
    network = networks()
    node = _remote(network)
    _lose_the_master(node, network, obj.AbortConnectionOption.FAULT)
    wait_until(lambda: drive.state == obj.State.FAULT, 2.0, what="fault on heartbeat loss")
    assert node.sdo[obj.ERROR_CODE].raw == obj.EMCY_CAN_HEARTBEAT
    assert drive.actual_current_a == 0.0
    node.sdo[obj.CONTROLWORD].raw = 0
    node.sdo[obj.CONTROLWORD].raw = obj.CW_FAULT_RESET
    assert drive.state == obj.State.FAULT  # the manual: reset communication first
    frame_log.clear()
    node.nmt.send_command(0x82)  # NMT reset communication
    wait_until(lambda: frame_log.frames(0x701), 2.0, what="boot-up after reset communication")
    node.sdo[obj.CONTROLWORD].raw = 0
    node.sdo[obj.CONTROLWORD].raw = obj.CW_FAULT_RESET
    assert drive.state == obj.State.SWITCH_ON_DISABLED


def test_master_lost_with_disable_voltage_switches_off_at_once(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    network = networks()
    node = _remote(network)
    _lose_the_master(node, network, obj.AbortConnectionOption.DISABLE_VOLTAGE)
    wait_until(lambda: drive.state == obj.State.SWITCH_ON_DISABLED, 2.0, what="disabled")
    assert drive.actual_current_a == 0.0
    assert node.sdo[obj.ERROR_CODE].raw == 0  # not a fault


@pytest.mark.parametrize(("quick_stop_option", "end_state"), [
    (2, obj.State.SWITCH_ON_DISABLED), (6, obj.State.QUICK_STOP_ACTIVE)])
def test_master_lost_with_quick_stop_follows_0x605a(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network],
        quick_stop_option: int, end_state: obj.State) -> None:
    network = networks()
    node = _remote(network)
    node.sdo[obj.QUICK_STOP_OPTION_CODE].raw = quick_stop_option
    _lose_the_master(node, network, obj.AbortConnectionOption.QUICK_STOP)
    wait_until(lambda: drive.master_losses == 1, 2.0, what="heartbeat loss")
    wait_until(lambda: drive.state == end_state and drive.actual_current_a < 1e-6, 2.0,
               what=f"{end_state.name} at 0 A")
    assert node.sdo[obj.ERROR_CODE].raw == 0


def test_abort_connection_option_outside_0_to_3_is_refused(
        drive: SimulatedEpos4, networks: Callable[[], canopen.Network]) -> None:
    node = _remote(networks())
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw = 4
    assert err.value.code == 0x06090030
    assert node.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw == obj.DEFAULT_ABORT_CONNECTION_OPTION


def test_current_loop_on_an_injected_clock_is_exactly_first_order(
        networks: Callable[[], canopen.Network]) -> None:
    now = [100.0]
    tau_s = 0.004
    sim = SimulatedEpos4(networks(), SimulatedDriveConfig(current_time_constant_s=tau_s),
                         clock=lambda: now[0])
    sim.start()
    try:
        node = _remote(networks())
        _enable(node)
        node.sdo[obj.TARGET_TORQUE].raw = 1000
        target = sim.target_current_a
        assert target == pytest.approx(sim.config.nominal_current_a)
        assert sim.actual_current_a == 0.0
        for k in (1, 2, 3):
            now[0] += tau_s
            assert sim.actual_current_a == pytest.approx(target * (1 - math.exp(-k)))
        node.sdo[obj.TARGET_TORQUE].raw = 0  # from 1 - e^-3 of the target down to 0
        start = sim.actual_current_a
        now[0] += tau_s
        assert sim.actual_current_a == pytest.approx(start * math.exp(-1))
    finally:
        sim.stop()


def _variables(od: canopen.ObjectDictionary) -> list[tuple[int, int]]:
    out = []
    for item in od.values():
        for var in [item] if isinstance(item, canopen.objectdictionary.ODVariable) else item.values():
            out.append((var.index, var.subindex))
    return out


def _outcome(fn: Callable[..., object], *args: object) -> object:
    try:
        return fn(*args)
    except Exception as err:  # the same failure, if any, from both paths
        return type(err), str(err)


def _decoded(sim: SimulatedEpos4, index: int, subindex: int) -> object:
    return sim._var(index, subindex).decode_raw(sim.node.get_data(index, subindex))


def test_the_drive_reads_its_objects_as_local_node_get_data_does() -> None:
    # the drive's own reads (its stored settings each SYNC, the TPDOs' process values)
    # skip LocalNode.get_data's walk; they must give what it gives, written or not
    sim = SimulatedEpos4(canopen.Network())
    node = sim.node
    live = {obj.STATUSWORD, obj.MODES_OF_OPERATION_DISPLAY, obj.POSITION_ACTUAL_VALUE,
            obj.VELOCITY_ACTUAL_VALUE, obj.CURRENT_ACTUAL_VALUES, obj.TORQUE_ACTUAL_VALUE,
            obj.TORQUE_ACTUAL_VALUES, obj.ERROR_CODE, obj.ERROR_REGISTER}
    sim.set_shaft_motion(1.5, -20.0)
    variables = _variables(node.object_dictionary)
    for written in (False, True):
        if written:
            node.set_data(obj.MAX_TORQUE, 0, (700).to_bytes(2, "little"))
            node.set_data(obj.QUICK_STOP_OPTION_CODE, 0, (6).to_bytes(2, "little", signed=True))
        for index, subindex in variables:
            assert _outcome(sim._read, index, subindex) == _outcome(
                node.get_data, index, subindex), (hex(index), subindex)
            if index not in live:
                assert _outcome(sim._raw, index, subindex) == _outcome(
                    _decoded, sim, index, subindex), (hex(index), subindex)
    assert sim._raw(obj.MAX_TORQUE, 0) == 700 and sim._raw(obj.QUICK_STOP_OPTION_CODE, 0) == 6
