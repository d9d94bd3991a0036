"""The ATI Net CAN OEM ("NETCANOEM") protocol as data: opcodes, layouts, bits, units.

Every frame uses the 11-bit ID ``base_id << 4 | opcode``; a request and its
replies share the request's opcode, except where a command answers in several
frames (strain gauges: opcodes 0 then 1; a matrix row: 2, 3, then 4). All
multi-byte fields are big-endian. Sources and assumptions: README.md of this
service.

Nothing here does I/O; :mod:`services.force.protocol` encodes and decodes
frames from these tables.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Opcode(IntEnum):
    """The low four bits of a frame's CAN ID."""

    READ_SG = 0x0  # request; also the first reply (status, SG0, SG2, SG4)
    READ_SG_B = 0x1  # second reply of READ_SG (SG1, SG3, SG5)
    READ_MATRIX = 0x2  # request (axis); also the first reply (row[0], row[1])
    READ_MATRIX_B = 0x3  # second reply (row[2], row[3])
    READ_MATRIX_C = 0x4  # third reply (row[4], row[5])
    READ_SERIAL = 0x5
    SET_CALIBRATION = 0x6
    READ_COUNTS_PER_UNIT = 0x7
    READ_UNIT_CODES = 0x8
    READ_DIAGNOSTIC_ADC = 0x9
    RESET = 0xC
    SET_BASE_ID = 0xD
    SET_BAUD_RATE = 0xE
    READ_FIRMWARE = 0xF


@dataclass(frozen=True)
class Command:
    """One command: the request's payload layout and the replies it produces.

    ``request_format`` and each of ``reply_formats`` are ``struct`` formats
    (big-endian); the reply frames come on ``reply_opcodes``, in order.
    """

    name: str
    opcode: Opcode
    request_format: str
    reply_opcodes: tuple[Opcode, ...]
    reply_formats: tuple[str, ...]


#: Read the six strain gauges: reply 1 = status word, SG0, SG2, SG4;
#: reply 2 = SG1, SG3, SG5 (signed 16-bit counts).
READ_SG = Command(
    "read strain gauges", Opcode.READ_SG, ">", (Opcode.READ_SG, Opcode.READ_SG_B), (">Hhhh", ">hhh")
)
#: Read one row (axis 0..5 = Fx Fy Fz Tx Ty Tz) of the active calibration
#: matrix: six IEEE-754 single floats, two per reply.
READ_MATRIX = Command(
    "read matrix row",
    Opcode.READ_MATRIX,
    ">B",
    (Opcode.READ_MATRIX, Opcode.READ_MATRIX_B, Opcode.READ_MATRIX_C),
    (">ff", ">ff", ">ff"),
)
#: Serial number: eight ASCII bytes (NUL or space padded).
READ_SERIAL = Command(
    "read serial number", Opcode.READ_SERIAL, ">", (Opcode.READ_SERIAL,), (">8s",)
)
#: Select the active calibration (0..15); the board echoes the index.
SET_CALIBRATION = Command(
    "set active calibration", Opcode.SET_CALIBRATION, ">B", (Opcode.SET_CALIBRATION,), (">B",)
)
#: Counts per force unit and per torque unit (unsigned 32-bit each).
READ_COUNTS_PER_UNIT = Command(
    "read counts per unit",
    Opcode.READ_COUNTS_PER_UNIT,
    ">",
    (Opcode.READ_COUNTS_PER_UNIT,),
    (">II",),
)
#: Force unit code, torque unit code (one byte each, see FORCE_UNITS / TORQUE_UNITS).
READ_UNIT_CODES = Command(
    "read unit codes", Opcode.READ_UNIT_CODES, ">", (Opcode.READ_UNIT_CODES,), (">BB",)
)
#: One diagnostic ADC voltage (index, see DIAGNOSTIC_ADC), unsigned 16-bit.
READ_DIAGNOSTIC_ADC = Command(
    "read diagnostic ADC voltage",
    Opcode.READ_DIAGNOSTIC_ADC,
    ">B",
    (Opcode.READ_DIAGNOSTIC_ADC,),
    (">H",),
)
#: Reset the board; no reply.
RESET = Command("reset", Opcode.RESET, ">", (), ())
#: Firmware version: major, minor (one byte each), build (unsigned 16-bit).
READ_FIRMWARE = Command(
    "read firmware version", Opcode.READ_FIRMWARE, ">", (Opcode.READ_FIRMWARE,), (">BBH",)
)

#: The commands this driver and the simulated board implement, by request opcode.
#: (SET_BASE_ID and SET_BAUD_RATE change the board's configuration in EEPROM and
#: are deliberately left out.)
COMMANDS: dict[int, Command] = {
    cmd.opcode: cmd
    for cmd in (
        READ_SG,
        READ_MATRIX,
        READ_SERIAL,
        SET_CALIBRATION,
        READ_COUNTS_PER_UNIT,
        READ_UNIT_CODES,
        READ_DIAGNOSTIC_ADC,
        RESET,
        READ_FIRMWARE,
    )
}

#: Order of the gauges in the two READ_SG replies.
SG_ORDER_REPLY_1 = (0, 2, 4)
SG_ORDER_REPLY_2 = (1, 3, 5)

#: Axis indices for READ_MATRIX.
AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
#: Calibration indices the board accepts.
CALIBRATION_MAX = 15


@dataclass(frozen=True)
class StatusBit:
    """One bit of the 16-bit status word of the first READ_SG reply."""

    bit: int
    name: str
    critical: bool
    meaning: str

    @property
    def mask(self) -> int:
        return 1 << self.bit


#: The status word, bit by bit. Every set bit is an error (bit 15 is set with
#: any other); ``critical`` marks the bits the manual says stop operation.
STATUS_BITS: tuple[StatusBit, ...] = (
    StatusBit(0, "watchdog_reset", False, "watchdog reset (may follow a firmware upgrade)"),
    StatusBit(1, "dac_adc_too_high", True, "DAC/ADC check result too high"),
    StatusBit(2, "dac_adc_too_low", True, "DAC/ADC check result too low"),
    StatusBit(3, "analog_ground_out_of_range", True, "artificial analog ground out of range"),
    StatusBit(4, "supply_too_high", True, "power supply too high"),
    StatusBit(5, "supply_too_low", True, "power supply too low"),
    StatusBit(6, "bad_active_calibration", True, "bad active calibration"),
    StatusBit(7, "eeprom_failure", True, "EEPROM failure"),
    StatusBit(8, "configuration_invalid", False, "configuration invalid"),
    StatusBit(9, "reserved_9", False, "reserved"),
    StatusBit(10, "reserved_10", False, "reserved"),
    StatusBit(11, "temperature_too_high", True, "sensor temperature too high"),
    StatusBit(12, "temperature_too_low", True, "sensor temperature too low"),
    StatusBit(13, "reserved_13", False, "reserved"),
    StatusBit(14, "can_bus_error", False, "CAN bus error"),
    StatusBit(15, "any_error", False, "set with any other error bit"),
)
STATUS_BY_NAME: dict[str, StatusBit] = {b.name: b for b in STATUS_BITS}
#: A status word with any of these bits set makes a sample invalid.
STATUS_ERROR_MASK = 0xFFFF

#: Force unit code -> (name, newtons per unit).
FORCE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf", 4.4482216152605),
    2: ("N", 1.0),
    3: ("klbf", 4448.2216152605),
    4: ("kN", 1000.0),
    5: ("kgf", 9.80665),
    6: ("gf", 0.00980665),
}
#: Torque unit code -> (name, newton-metres per unit).
TORQUE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf-in", 0.1129848290276167),
    2: ("lbf-ft", 1.3558179483314004),
    3: ("N-m", 1.0),
    4: ("N-mm", 0.001),
    5: ("kgf-cm", 0.0980665),
    6: ("kN-m", 1000.0),
}
#: Unit codes of a board set to SI (what the simulated board reports by default).
FORCE_UNIT_N = 2
TORQUE_UNIT_NM = 3

#: Diagnostic ADC index -> name (READ_DIAGNOSTIC_ADC).
DIAGNOSTIC_ADC: dict[int, str] = {0: "mid_vsg", 2: "thermistor", 3: "power", 4: "dac", 5: "ground"}

#: The first firmware (major, minor) that implements each request opcode; an
#: opcode absent here is in every firmware. ATI manual 9610-05-1030-04 (2019),
#: section 8 (docs/devices.md): counts per unit and unit codes from
#: 3.7, the diagnostic ADC from 3.8. An older board does not answer them.
MIN_FIRMWARE: dict[int, tuple[int, int]] = {
    Opcode.READ_COUNTS_PER_UNIT: (3, 7),
    Opcode.READ_UNIT_CODES: (3, 7),
    Opcode.READ_DIAGNOSTIC_ADC: (3, 8),
}
#: Boards older than this (major, minor) report neither counts per unit nor unit
#: codes: their matrices are scaled for DEFAULT_COUNTS_PER_UNIT counts per unit,
#: and the units are those of the calibration certificate.
COUNTS_PER_UNIT_MIN_FIRMWARE = MIN_FIRMWARE[Opcode.READ_COUNTS_PER_UNIT]
DEFAULT_COUNTS_PER_UNIT = 1_000_000

#: Factory default base ID (DIP switch SW2 position 1 ON, or a board reset to
#: defaults): the board answers on 0x200..0x20F. These IDs are RPDO1 of CANopen
#: nodes 1..15, so a drive of node 1..15 cannot share the bus with a factory
#: board (the force service's --drive-node-id check refuses it).
DEFAULT_BASE_ID = 0x20
#: Factory default bit rate, bit/s (the same DIP switch).
DEFAULT_BITRATE = 250_000
