"""Names of the CANopen objects of a Maxon EPOS4 and the CiA 402 constants, as data.

Nothing here talks to a bus. The objects themselves (types, access, power-up
values) are in ``epos4.eds``, which ``od.py`` loads into a
``canopen.ObjectDictionary`` for the master and for the simulated drive; this
module names their indices for ``master.py`` / ``simulated.py``, and holds the
CiA 402 state machine tables: canopen's (``canopen.profiles.p402.State402``)
where they are the same as CiA 402's and ours, ours where a drive needs more than
a master's table (see the comments at each).

Object numbers and types follow the EPOS4 Firmware Specification (maxon document
rel8234) and CiA 402. Where a source was not at hand the assumption is marked
``ASSUMPTION`` and repeated in README.md:

- 0x3001 Motor data: 01 nominal current [mA] UNSIGNED32, 02 output current limit
  [mA] UNSIGNED32, 03 number of pole pairs UNSIGNED8, 04 thermal time constant
  winding [0.1 s] UNSIGNED16, 05 torque constant [uNm/A] UNSIGNED32.
- 0x30D1 Current actual values: 01 averaged [mA] INTEGER32, 02 actual [mA]
  INTEGER32 (0x30D1:01 seen mapped as 0x30D10120 in EPOS4 PDO set-ups).
- 0x30D2:01 Torque actual value averaged [per mille of 0x6076] INTEGER16.
- 0x6076 Motor rated torque UNSIGNED32, uNm or mNm (CiA 402's): the master tells
  which from 0x3001:01 x 0x3001:05 (master.rated_torque_nm); the simulator uses uNm
  unless told otherwise.
- 0x6007 Abort connection option code INTEGER16 (CiA 402): what the drive does
  when it loses its master. The EPOS4 Firmware Specification's error table
  names it as the reaction to its communication errors, 0x8130 CAN heartbeat
  error among them (recovery: NMT reset communication, then a fault reset).
  ASSUMPTION: the EPOS4 takes the CiA 402 values 0..3 (see
  ``AbortConnectionOption``) and powers up with 3 (quick stop), as one public
  EPOS4 simulator states; the master writes it at start-up, so the power-up
  value only matters for a drive no master configured.
- ASSUMPTION: 0x606C Velocity actual value in rpm of the motor shaft (EPOS4
  default of 0x60A9 SI unit velocity), 0x6064 Position actual value in
  increments (quadcounts for an incremental encoder).
"""

from __future__ import annotations

from enum import IntEnum

from canopen.profiles.p402 import State402

# CiA 402 device type: bits 0..15 profile 402, bits 16..23 "servo drive" (2); the
# value of 0x1000 in epos4.eds.
DEVICE_TYPE_SERVO_402 = 0x00020192

# --- named indices -----------------------------------------------------------------------
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
COMMUNICATION_CYCLE_PERIOD = 0x1006
DEVICE_NAME = 0x1008
COB_ID_EMCY = 0x1014
CONSUMER_HEARTBEAT_TIME = 0x1016
PRODUCER_HEARTBEAT_TIME = 0x1017
IDENTITY = 0x1018
RPDO_COMM = 0x1400  # + n - 1, n = 1..4
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
MOTOR_DATA = 0x3001
MOTOR_NOMINAL_CURRENT_SUB = 0x01  # mA
MOTOR_OUTPUT_CURRENT_LIMIT_SUB = 0x02  # mA
MOTOR_POLE_PAIRS_SUB = 0x03
MOTOR_THERMAL_TIME_CONSTANT_SUB = 0x04  # 0.1 s
MOTOR_TORQUE_CONSTANT_SUB = 0x05  # uNm/A
CURRENT_ACTUAL_VALUES = 0x30D1
CURRENT_ACTUAL_AVERAGED_SUB = 0x01  # mA
CURRENT_ACTUAL_SUB = 0x02  # mA
TORQUE_ACTUAL_VALUES = 0x30D2
TORQUE_ACTUAL_AVERAGED_SUB = 0x01  # per mille
ABORT_CONNECTION_OPTION_CODE = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION_CODE = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL_VALUE = 0x6064  # inc
VELOCITY_ACTUAL_VALUE = 0x606C  # rpm (motor shaft)
TARGET_TORQUE = 0x6071  # per mille of 0x6076
MAX_TORQUE = 0x6072  # per mille of 0x6076
MOTOR_RATED_TORQUE = 0x6076  # uNm or mNm (see module docstring)
TORQUE_ACTUAL_VALUE = 0x6077  # per mille of 0x6076
SUPPORTED_DRIVE_MODES = 0x6502
INTERPOLATION_TIME_PERIOD = 0x60C2  # 01 value, 02 index: period = value * 10^index s
INTERPOLATION_TIME_VALUE_SUB = 0x01
INTERPOLATION_TIME_INDEX_SUB = 0x02

PDO_COUNT = 4
PDO_DISABLED = 1 << 31  # COB-ID bit 31: PDO not valid
PDO_RTR_NOT_ALLOWED = 1 << 30
PDO_TRANS_SYNC_ACYCLIC = 0
PDO_TRANS_SYNC_EVERY = 1  # 1..240: every n-th SYNC
PDO_TRANS_SYNC_MAX = 240
PDO_TRANS_EVENT_VENDOR = 254
PDO_TRANS_EVENT = 255


class Mode(IntEnum):
    """Modes of operation (0x6060 / 0x6061) the EPOS4 supports."""

    NO_MODE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


# 0x6502 bits (CiA 402): PP 0, PV 2, HM 5, CSP 7, CSV 8, CST 9.
SUPPORTED_MODES_BITS = (1 << 0) | (1 << 2) | (1 << 5) | (1 << 7) | (1 << 8) | (1 << 9)


# --- controlword (0x6040) ----------------------------------------------------------------
class Cw(IntEnum):
    """Controlword bits (CiA 402)."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2  # active low: 0 requests a quick stop
    ENABLE_OPERATION = 1 << 3
    FAULT_RESET = 1 << 7  # rising edge
    HALT = 1 << 8


# Device control commands (the value the master writes): canopen's p402 words, the
# same as CiA 402's.
CW_DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE  # 0x0000
CW_QUICK_STOP = State402.CW_QUICK_STOP  # 0x0002
CW_SHUTDOWN = State402.CW_SHUTDOWN  # 0x0006
CW_SWITCH_ON = State402.CW_SWITCH_ON  # 0x0007
CW_ENABLE_OPERATION = State402.CW_OPERATION_ENABLED  # 0x000F
# p402 names 0x0080 after the state it leads to from fault (CW_SWITCH_ON_DISABLED,
# transition 15); it is the fault reset bit 7, which acts on its rising edge only
CW_FAULT_RESET = State402.CW_SWITCH_ON_DISABLED  # 0x0080


class Command(IntEnum):
    """Device control command decoded from a controlword (CiA 402 table)."""

    NONE = 0
    SHUTDOWN = 1
    SWITCH_ON = 2
    ENABLE_OPERATION = 3  # switch on + enable operation
    DISABLE_VOLTAGE = 4
    QUICK_STOP = 5
    DISABLE_OPERATION = 6  # same bits as SWITCH_ON when coming from operation enabled


# (mask, value, command), checked in this order; fault reset (bit 7) is an edge, apart.
# Ours, not p402's: a drive decodes a controlword by CiA 402's masks (bits 4-6, 8 and
# up are "don't care": 0x010F with halt is still enable operation), while p402's
# CW_CODE_COMMANDS is a master's table of the exact words it writes.
CONTROLWORD_COMMANDS: tuple[tuple[int, int, Command], ...] = (
    (0x0082, 0x0000, Command.DISABLE_VOLTAGE),
    (0x0086, 0x0002, Command.QUICK_STOP),
    (0x0087, 0x0006, Command.SHUTDOWN),
    (0x008F, 0x0007, Command.SWITCH_ON),
    (0x008F, 0x000F, Command.ENABLE_OPERATION),
)


# --- statusword (0x6041) -----------------------------------------------------------------
class Sw(IntEnum):
    """Statusword bits (CiA 402, EPOS4)."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # active low: 0 while a quick stop is active
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    DRIVE_FOLLOWS_COMMAND = 1 << 12  # CST/CSV/CSP: target value is followed


class State(IntEnum):
    """CiA 402 power state machine states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


def p402_name(state: State) -> str:
    """The name canopen's p402 gives ``state`` ('OPERATION ENABLED')."""
    return state.name.replace("_", " ")


# (mask, value) of the statusword for each state: canopen's p402 table (CiA 402's;
# ours was the same, entry for entry).
STATE_MASKS: dict[State, tuple[int, int]] = {
    state: State402.SW_MASK[p402_name(state)] for state in State}
# The statusword bits the simulated drive sets in each state (voltage enabled when the
# power stage may be on). Ours: p402 only reads statuswords, it has no drive to be.
STATE_BITS: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021 | 0x0010,
    State.SWITCHED_ON: 0x0023 | 0x0010,
    State.OPERATION_ENABLED: 0x0027 | 0x0010,
    State.QUICK_STOP_ACTIVE: 0x0007 | 0x0010,
    State.FAULT_REACTION_ACTIVE: 0x000F | 0x0010,
    State.FAULT: 0x0008,
}


def state_of_statusword(statusword: int) -> State | None:
    """The CiA 402 state a statusword reports, or None if it matches none."""
    for state, (mask, value) in STATE_MASKS.items():
        if statusword & mask == value:
            return state
    return None


def controlword_toward_enabled(state: State) -> int | None:
    """The controlword that takes a drive in ``state`` one step toward operation
    enabled, from p402's tables (``next_state_indirect`` and ``TRANSITIONTABLE``);
    None where the master does more than one word: fault (p402's 0x0080 alone is no
    rising edge when bit 7 is still set, so the master writes 0x0000 first), fault
    reaction active (automatic: the master waits) and operation enabled (there)."""
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE, State.OPERATION_ENABLED):
        return None
    name = p402_name(state)
    return int(State402.TRANSITIONTABLE[(name, State402.next_state_indirect(name))])


# States in which the power stage may drive current.
POWERED_STATES = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                            State.FAULT_REACTION_ACTIVE})

# 0x605A quick stop option code (CiA 402): 0 disable drive function; 1/2/3/4 stop
# (slow-down ramp / quick-stop ramp / current limit / voltage limit) then
# switch on disabled; 5/6/7/8 the same but stay in quick stop active.
QUICK_STOP_TO_SWITCH_ON_DISABLED = frozenset({0, 1, 2, 3, 4})
# ASSUMPTION: the EPOS4 default of 0x605A is 2 (quick-stop ramp, then switch on
# disabled); epos4.eds carries it.


class AbortConnectionOption(IntEnum):
    """0x6007 abort connection option code (CiA 402): the drive's reaction to a
    lost master (on the EPOS4: heartbeat consumer 0x1016 timeout, EMCY 0x8130)."""

    NO_ACTION = 0  # stay in operation enabled at the last target torque
    FAULT = 1  # fault reaction active -> fault: power stage off, 0 A
    DISABLE_VOLTAGE = 2  # device control command disable voltage: 0 A at once
    QUICK_STOP = 3  # device control command quick stop, then as 0x605A says


# ASSUMPTION (see the module docstring): the EPOS4's power-up value.
DEFAULT_ABORT_CONNECTION_OPTION = AbortConnectionOption.QUICK_STOP

# --- EMCY / error codes (CiA 301 / 402, EPOS4) -------------------------------------------
EMCY_NO_ERROR = 0x0000
EMCY_GENERIC = 0x1000
EMCY_OVERCURRENT = 0x2310
EMCY_OVERVOLTAGE = 0x3210
EMCY_UNDERVOLTAGE = 0x3220
EMCY_OVERTEMPERATURE = 0x4210
EMCY_CAN_PASSIVE = 0x8120
EMCY_CAN_HEARTBEAT = 0x8130  # life guard / heartbeat error
# Faults whose recovery is "NMT reset communication, then reset fault with the
# controlword" in the EPOS4 Firmware Specification's error table.
COMM_RESET_FAULTS = frozenset({EMCY_CAN_PASSIVE, EMCY_CAN_HEARTBEAT})
EMCY_PDO_LENGTH = 0x8210

# Error register (0x1001) bits.
ERR_REG_GENERIC = 1 << 0
ERR_REG_CURRENT = 1 << 1
ERR_REG_VOLTAGE = 1 << 2
ERR_REG_TEMPERATURE = 1 << 3
ERR_REG_COMMUNICATION = 1 << 4


def error_register_for(code: int) -> int:
    """The error register bits (0x1001) that go with an EMCY error code."""
    if code == EMCY_NO_ERROR:
        return 0
    family = code & 0xF000
    bits = ERR_REG_GENERIC
    if family == 0x2000:
        bits |= ERR_REG_CURRENT
    elif family == 0x3000:
        bits |= ERR_REG_VOLTAGE
    elif family == 0x4000:
        bits |= ERR_REG_TEMPERATURE
    elif family == 0x8000:
        bits |= ERR_REG_COMMUNICATION
    return bits
