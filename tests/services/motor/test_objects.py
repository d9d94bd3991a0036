"""The CiA 402 tables and the object dictionary loaded from epos4.eds."""

from __future__ import annotations

import pytest
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.profiles.p402 import State402

from services.motor import objects as obj
from services.motor.od import build_object_dictionary


@pytest.mark.parametrize(("statusword", "state"), [
    (0x0000, obj.State.NOT_READY_TO_SWITCH_ON),
    (0x0240, obj.State.SWITCH_ON_DISABLED),
    (0x0231, obj.State.READY_TO_SWITCH_ON),
    (0x0233, obj.State.SWITCHED_ON),
    (0x1637, obj.State.OPERATION_ENABLED),
    (0x0217, obj.State.QUICK_STOP_ACTIVE),
    (0x021F, obj.State.FAULT_REACTION_ACTIVE),
    (0x0208, obj.State.FAULT),
])
def test_statusword_decodes_to_the_cia402_state(statusword: int, state: obj.State) -> None:
    assert obj.state_of_statusword(statusword) == state


def test_every_state_reports_bits_that_decode_back_to_it() -> None:
    for state, bits in obj.STATE_BITS.items():
        assert obj.state_of_statusword(bits) == state


@pytest.mark.parametrize(("controlword", "command"), [
    (obj.CW_SHUTDOWN, obj.Command.SHUTDOWN),
    (obj.CW_SWITCH_ON, obj.Command.SWITCH_ON),
    (obj.CW_ENABLE_OPERATION, obj.Command.ENABLE_OPERATION),
    (obj.CW_DISABLE_VOLTAGE, obj.Command.DISABLE_VOLTAGE),
    (obj.CW_QUICK_STOP, obj.Command.QUICK_STOP),
])
def test_controlword_commands(controlword: int, command: obj.Command) -> None:
    found = [cmd for mask, value, cmd in obj.CONTROLWORD_COMMANDS if controlword & mask == value]
    assert found[0] == command


def test_object_numbers_of_the_epos4() -> None:
    assert (obj.CONTROLWORD, obj.STATUSWORD) == (0x6040, 0x6041)
    assert (obj.MODES_OF_OPERATION, obj.MODES_OF_OPERATION_DISPLAY) == (0x6060, 0x6061)
    assert (obj.TARGET_TORQUE, obj.TORQUE_ACTUAL_VALUE, obj.MOTOR_RATED_TORQUE) == (
        0x6071, 0x6077, 0x6076)
    assert (obj.POSITION_ACTUAL_VALUE, obj.VELOCITY_ACTUAL_VALUE) == (0x6064, 0x606C)
    assert (obj.MOTOR_DATA, obj.MOTOR_NOMINAL_CURRENT_SUB, obj.MOTOR_TORQUE_CONSTANT_SUB) == (
        0x3001, 1, 5)
    assert (obj.CURRENT_ACTUAL_VALUES, obj.CURRENT_ACTUAL_AVERAGED_SUB) == (0x30D1, 1)
    assert obj.QUICK_STOP_OPTION_CODE == 0x605A
    assert obj.Mode.CYCLIC_SYNC_TORQUE == 10


def _default(od: ObjectDictionary, index: int, sub: int | None = None) -> int:
    """The default of an integer object (``sub`` of a record or an array)."""
    entry = od[index]
    if sub is not None:
        assert isinstance(entry, ODRecord | ODArray), hex(index)
        entry = entry[sub]
    assert isinstance(entry, ODVariable) and isinstance(entry.default, int), (hex(index), sub)
    return entry.default


def test_dictionary_from_the_eds_has_node_relative_cob_ids() -> None:
    od = build_object_dictionary(5)
    assert od.node_id == 5
    assert isinstance(od[0x1800], ODRecord)
    assert _default(od, 0x1800, 1) == 0x185
    assert _default(od, 0x1401, 1) == (0x305 | obj.PDO_DISABLED)
    assert _default(od, obj.COB_ID_EMCY) == 0x85
    assert _default(od, obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402
    assert _default(od, obj.SUPPORTED_DRIVE_MODES) & (1 << 9)  # CST
    assert _default(od, obj.INTERPOLATION_TIME_PERIOD, obj.INTERPOLATION_TIME_INDEX_SUB) == -3
    assert _default(od, obj.ABORT_CONNECTION_OPTION_CODE) == obj.DEFAULT_ABORT_CONNECTION_OPTION
    # each call parses anew: the simulator changes its own defaults
    assert build_object_dictionary(5) is not od


def test_state_tables_are_canopens_p402() -> None:
    """The statusword masks are p402's, and each enable step is p402's transition."""
    for state in obj.State:
        assert obj.STATE_MASKS[state] == State402.SW_MASK[obj.p402_name(state)]
    steps = {state: obj.controlword_toward_enabled(state) for state in obj.State}
    assert steps == {
        obj.State.NOT_READY_TO_SWITCH_ON: 0x0000,  # automatic; p402 writes 0
        obj.State.SWITCH_ON_DISABLED: obj.CW_SHUTDOWN,
        obj.State.READY_TO_SWITCH_ON: obj.CW_SWITCH_ON,
        obj.State.SWITCHED_ON: obj.CW_ENABLE_OPERATION,
        obj.State.QUICK_STOP_ACTIVE: obj.CW_DISABLE_VOLTAGE,
        obj.State.OPERATION_ENABLED: None,
        obj.State.FAULT_REACTION_ACTIVE: None,  # the master waits
        obj.State.FAULT: None,  # the master's own edge: 0x0000, then 0x0080
    }
    assert (obj.CW_SHUTDOWN, obj.CW_SWITCH_ON, obj.CW_ENABLE_OPERATION, obj.CW_QUICK_STOP,
            obj.CW_DISABLE_VOLTAGE, obj.CW_FAULT_RESET) == (0x06, 0x07, 0x0F, 0x02, 0x00, 0x80)


def test_bad_node_id_is_refused() -> None:
    with pytest.raises(ValueError, match="node id"):
        build_object_dictionary(0)


def test_error_register_bits_follow_the_code_family() -> None:
    assert obj.error_register_for(obj.EMCY_NO_ERROR) == 0
    assert obj.error_register_for(obj.EMCY_OVERCURRENT) == obj.ERR_REG_GENERIC | obj.ERR_REG_CURRENT
    assert obj.error_register_for(obj.EMCY_CAN_HEARTBEAT) & obj.ERR_REG_COMMUNICATION
