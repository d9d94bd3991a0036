"""Pure encode/decode of ATI Net CAN OEM frames, and the calibration arithmetic.

No I/O: frames are ``can.Message`` values built and read here; the driver
(:mod:`services.force.device`) and the simulated board
(:mod:`services.force.simulated`) do the sending. Every decoder checks the
payload length and raises :class:`ProtocolError` on a mismatch.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from common.canbus import NETCANOEM_BASE_ID_MAX
from common.errors import DeviceError
from services.force import netcanoem as table
from services.force.netcanoem import Command, Opcode


class ProtocolError(DeviceError):
    """A frame does not have the layout its opcode requires (length, unit code)."""


# --- IDs -------------------------------------------------------------------------------


def can_id(base_id: int, opcode: int) -> int:
    """The 11-bit CAN ID ``base_id << 4 | opcode``; ``ValueError`` out of range."""
    if not 0 <= base_id <= NETCANOEM_BASE_ID_MAX:
        raise ValueError(f"base ID {base_id:#x} out of range 0x00..{NETCANOEM_BASE_ID_MAX:#x}")
    if not 0 <= opcode <= 0xF:
        raise ValueError(f"opcode {opcode} out of range 0..15")
    return (base_id << 4) | opcode


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(base_id, opcode)`` of an 11-bit CAN ID."""
    return (arbitration_id >> 4) & 0x7F, arbitration_id & 0xF


def sensor_ids(base_id: int) -> frozenset[int]:
    """The 16 CAN IDs of the board with this base ID."""
    return frozenset(can_id(base_id, op) for op in range(16))


# --- generic layouts -------------------------------------------------------------------


def _frame(base_id: int, opcode: Opcode, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id(base_id, opcode), data=data, is_extended_id=False)


def encode_request(base_id: int, command: Command, *values: int) -> can.Message:
    """The request frame of ``command`` with its payload ``values``.

    Raises ``ValueError`` when the values do not fit the request layout.
    """
    try:
        data = struct.pack(command.request_format, *values)
    except struct.error as err:
        raise ValueError(f"{command.name}: bad request values {values!r}: {err}") from err
    return _frame(base_id, command.opcode, data)


def request_length(command: Command) -> int:
    """Payload length in bytes of ``command``'s request."""
    return struct.calcsize(command.request_format)


def decode_request(command: Command, data: bytes) -> tuple[int, ...]:
    """The values of a request payload; :class:`ProtocolError` on a wrong length."""
    expected = request_length(command)
    if len(data) != expected:
        raise ProtocolError(f"{command.name} request: {len(data)} data bytes, expected {expected}")
    return tuple(struct.unpack(command.request_format, bytes(data)))


def decode_request_lenient(command: Command, data: bytes) -> tuple[tuple[int, ...], int]:
    """``(values, extra bytes)`` of a request payload, read as a board reads it.

    The manual gives each request's data but does not say that a board refuses
    more; a public python-can driver for a real Mini45 sends the data-less
    requests with one zero byte (docs/devices.md), so the bytes past the layout are
    ignored and only counted. Fewer bytes than the layout needs (an axis missing)
    raise :class:`ProtocolError`.
    """
    expected = request_length(command)
    if len(data) < expected:
        raise ProtocolError(
            f"{command.name} request: {len(data)} data bytes, expected at least {expected}"
        )
    values = tuple(struct.unpack(command.request_format, bytes(data[:expected])))
    return values, len(data) - expected


def encode_reply(base_id: int, command: Command, index: int, *values: object) -> can.Message:
    """Reply frame number ``index`` of ``command`` (used by the simulated board)."""
    data = struct.pack(command.reply_formats[index], *values)
    return _frame(base_id, command.reply_opcodes[index], data)


def decode_reply(command: Command, index: int, data: bytes) -> tuple[Any, ...]:
    """The values of reply number ``index`` of ``command``.

    Raises :class:`ProtocolError` when ``data`` has the wrong length.
    """
    fmt = command.reply_formats[index]
    expected = struct.calcsize(fmt)
    if len(data) != expected:
        raise ProtocolError(
            f"{command.name} reply {index + 1} (opcode {int(command.reply_opcodes[index])}): "
            f"{len(data)} data bytes, expected {expected}"
        )
    return tuple(struct.unpack(fmt, bytes(data)))


# --- typed decoders --------------------------------------------------------------------


def decode_sg(data_1: bytes, data_2: bytes) -> tuple[int, tuple[int, ...]]:
    """``(status word, (SG0..SG5))`` from the two READ_SG replies (8 and 6 bytes)."""
    status, *first = decode_reply(table.READ_SG, 0, data_1)
    second = decode_reply(table.READ_SG, 1, data_2)
    gauges = [0] * 6
    for i, value in zip(table.SG_ORDER_REPLY_1, first, strict=True):
        gauges[i] = int(value)
    for i, value in zip(table.SG_ORDER_REPLY_2, second, strict=True):
        gauges[i] = int(value)
    return int(status), tuple(gauges)


def encode_sg(base_id: int, status: int, gauges: Sequence[int]) -> list[can.Message]:
    """The two READ_SG reply frames for a status word and six gauge counts."""
    if len(gauges) != 6:
        raise ValueError(f"need 6 gauge values, got {len(gauges)}")
    g = [int(v) for v in gauges]
    return [
        encode_reply(base_id, table.READ_SG, 0, status, *(g[i] for i in table.SG_ORDER_REPLY_1)),
        encode_reply(base_id, table.READ_SG, 1, *(g[i] for i in table.SG_ORDER_REPLY_2)),
    ]


def decode_matrix_row(data: Sequence[bytes]) -> tuple[float, ...]:
    """The six floats of one matrix row from its three replies (8 bytes each)."""
    if len(data) != 3:
        raise ValueError(f"a matrix row comes in 3 replies, got {len(data)}")
    row: list[float] = []
    for index, payload in enumerate(data):
        row.extend(float(v) for v in decode_reply(table.READ_MATRIX, index, payload))
    return tuple(row)


def encode_matrix_row(base_id: int, row: Sequence[float]) -> list[can.Message]:
    """The three READ_MATRIX reply frames of one row."""
    if len(row) != 6:
        raise ValueError(f"a matrix row has 6 values, got {len(row)}")
    return [
        encode_reply(base_id, table.READ_MATRIX, i, float(row[2 * i]), float(row[2 * i + 1]))
        for i in range(3)
    ]


def decode_serial(data: bytes) -> str:
    """The serial number: eight ASCII bytes, NUL and space padding stripped."""
    (raw,) = decode_reply(table.READ_SERIAL, 0, data)
    assert isinstance(raw, bytes)
    return raw.rstrip(b"\x00 ").decode("ascii", errors="replace")


def encode_serial(base_id: int, serial: str) -> can.Message:
    raw = serial.encode("ascii")
    if len(raw) > 8:
        raise ValueError(f"serial number {serial!r} longer than 8 ASCII bytes")
    return encode_reply(base_id, table.READ_SERIAL, 0, raw.ljust(8, b"\x00"))


@dataclass(frozen=True, order=True)
class FirmwareVersion:
    major: int
    minor: int
    build: int

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}"

    def supports(self, opcode: int) -> bool:
        """Whether this firmware answers requests of ``opcode``
        (:data:`~services.force.netcanoem.MIN_FIRMWARE`)."""
        return (self.major, self.minor) >= table.MIN_FIRMWARE.get(opcode, (0, 0))

    @property
    def reports_counts_per_unit(self) -> bool:
        """Whether this firmware implements READ_COUNTS_PER_UNIT (opcode 7, from 3.7)."""
        return self.supports(Opcode.READ_COUNTS_PER_UNIT)

    @property
    def reports_unit_codes(self) -> bool:
        """Whether this firmware implements READ_UNIT_CODES (opcode 8, from 3.7)."""
        return self.supports(Opcode.READ_UNIT_CODES)


def decode_firmware(data: bytes) -> FirmwareVersion:
    """Firmware version from its 4-byte reply (major, minor, build big-endian)."""
    major, minor, build = decode_reply(table.READ_FIRMWARE, 0, data)
    return FirmwareVersion(int(major), int(minor), int(build))


def encode_firmware(base_id: int, version: FirmwareVersion) -> can.Message:
    return encode_reply(
        base_id, table.READ_FIRMWARE, 0, version.major, version.minor, version.build
    )


def decode_calibration_echo(data: bytes) -> int:
    (index,) = decode_reply(table.SET_CALIBRATION, 0, data)
    return int(index)


def decode_counts_per_unit(data: bytes) -> tuple[int, int]:
    """``(counts per force unit, counts per torque unit)``."""
    force, torque = decode_reply(table.READ_COUNTS_PER_UNIT, 0, data)
    return int(force), int(torque)


def decode_unit_codes(data: bytes) -> tuple[int, int]:
    """``(force unit code, torque unit code)``; ProtocolError for an unknown code."""
    force, torque = (int(v) for v in decode_reply(table.READ_UNIT_CODES, 0, data))
    unit_scale(force, torque)  # validates
    return force, torque


def unit_scale(force_code: int, torque_code: int) -> tuple[float, float]:
    """``(newtons per force unit, newton-metres per torque unit)`` of two unit codes.

    Raises :class:`ProtocolError` for a code not in the table.
    """
    if force_code not in table.FORCE_UNITS:
        raise ProtocolError(f"unknown force unit code {force_code} (known: 1..6)")
    if torque_code not in table.TORQUE_UNITS:
        raise ProtocolError(f"unknown torque unit code {torque_code} (known: 1..6)")
    return table.FORCE_UNITS[force_code][1], table.TORQUE_UNITS[torque_code][1]


def status_names(status: int) -> tuple[str, ...]:
    """Names of the bits set in a status word, lowest bit first."""
    return tuple(b.name for b in table.STATUS_BITS if status & b.mask)


def status_ok(status: int) -> bool:
    """True when no error bit is set."""
    return status & table.STATUS_ERROR_MASK == 0


def status_word(*names: str) -> int:
    """The status word with the named bits set (``KeyError`` for an unknown name)."""
    word = 0
    for name in names:
        word |= table.STATUS_BY_NAME[name].mask
    return word


# --- calibration arithmetic ------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # holds numpy arrays: compared by identity
class Calibration:
    """What the board reports about its active calibration, and the conversion.

    ``matrix`` is 6x6 (rows Fx Fy Fz Tx Ty Tz, columns SG0..SG5), in counts per
    gauge count; dividing ``matrix @ gauges`` by the counts per unit gives the
    board's units, which ``force_unit`` / ``torque_unit`` codes convert to SI.
    """

    matrix: np.ndarray
    counts_per_force: int
    counts_per_torque: int
    force_unit: int = table.FORCE_UNIT_N
    torque_unit: int = table.TORQUE_UNIT_NM
    _si_per_count: np.ndarray = field(init=False, repr=False, compare=False)
    #: ``inv(matrix)``, made by the first :meth:`gauges_for` (a singular matrix is a
    #: valid readout until then): one matrix-vector product a call instead of a solve
    _inverse: np.ndarray | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        matrix = np.asarray(self.matrix, dtype=np.float64)
        if matrix.shape != (6, 6) or not np.all(np.isfinite(matrix)):
            raise ProtocolError(
                f"calibration matrix must be 6x6 and finite, got shape {matrix.shape}"
            )
        if self.counts_per_force <= 0 or self.counts_per_torque <= 0:
            raise ProtocolError(
                f"counts per unit must be > 0, got force {self.counts_per_force}, "
                f"torque {self.counts_per_torque}"
            )
        n_per_unit, nm_per_unit = unit_scale(self.force_unit, self.torque_unit)
        scale = np.array(
            [n_per_unit / self.counts_per_force] * 3 + [nm_per_unit / self.counts_per_torque] * 3
        )
        object.__setattr__(self, "matrix", matrix)
        object.__setattr__(self, "_si_per_count", scale)

    @property
    def si_per_count(self) -> np.ndarray:
        """Per axis, N (or N*m) per count of ``matrix @ gauges``."""
        return self._si_per_count

    def wrench_si(
        self, gauges: Sequence[float] | np.ndarray, bias: Sequence[float] | np.ndarray
    ) -> np.ndarray:
        """``[fx, fy, fz, tx, ty, tz]`` in N and N*m: matrix x (gauges - bias) / counts."""
        delta = np.asarray(gauges, dtype=np.float64) - np.asarray(bias, dtype=np.float64)
        result: np.ndarray = (self.matrix @ delta) * self._si_per_count
        return result

    def gauges_for(self, wrench_si: Sequence[float] | np.ndarray) -> np.ndarray:
        """The (unrounded) gauge deltas that produce ``wrench_si``: the inverse map.

        Raises ``numpy.linalg.LinAlgError`` for a singular matrix.
        """
        counts = np.asarray(wrench_si, dtype=np.float64) / self._si_per_count
        inverse = self._inverse
        if inverse is None:
            inverse = np.linalg.inv(self.matrix)
            object.__setattr__(self, "_inverse", inverse)
        result: np.ndarray = inverse @ counts
        return result

    def one_count_si(self) -> np.ndarray:
        """Per axis, the largest change in N (N*m) that half a count of rounding on
        every gauge can cause: ``sum_j |matrix[i, j]| * 0.5 * si_per_count[i]``."""
        result: np.ndarray = np.abs(self.matrix).sum(axis=1) * 0.5 * self._si_per_count
        return result
