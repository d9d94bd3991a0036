"""The ATI Net CAN OEM F/T sensor driver over a python-can bus.

One request at a time: send the request frame, then collect its reply frames
in order until ``timeout_s``. While waiting, error frames, frames of other
devices and out-of-sequence frames of the sensor (a late reply to an earlier
request) are counted in :attr:`NetCanOemSensor.counters` and skipped; they are
never fatal. A missing reply raises :class:`~common.errors.DeviceTimeoutError`,
a reply of the wrong length :class:`~services.force.protocol.ProtocolError`.

The same driver runs against the board and against
:class:`~services.force.simulated.SimulatedNetCanOem`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, TypeVar

import can

from common.errors import DeviceError, DeviceFaultError, DeviceTimeoutError
from services.force import netcanoem as table
from services.force import protocol
from services.force.netcanoem import Command
from services.force.protocol import Calibration, FirmwareVersion, ProtocolError

T = TypeVar("T")

#: frames already queued that a request still reads after its deadline
LATE_READS = 64

log = logging.getLogger(__name__)

#: A frame timestamp further than this in the past (s) is not CLOCK_REALTIME-based.
REALTIME_PAST_TOLERANCE_S = 60.0
#: ... or further than this in the future (s).
REALTIME_FUTURE_TOLERANCE_S = 1.0


def realtime_stamp_ns(timestamp_s: float, now_ns: int) -> int | None:
    """A python-can ``msg.timestamp`` (s) as CLOCK_REALTIME ns, or None when it is
    not on that clock (0, boot-relative or device clocks of some interfaces).

    SocketCAN, ``virtual`` and ``remote`` stamp with ``time.time()``-like
    seconds; a stamp within the tolerances of ``now_ns`` is taken as such.
    """
    if timestamp_s <= 0.0:
        return None
    stamp_ns = round(timestamp_s * 1e9)
    if not (
        now_ns - REALTIME_PAST_TOLERANCE_S * 1e9
        <= stamp_ns
        <= now_ns + REALTIME_FUTURE_TOLERANCE_S * 1e9
    ):
        return None
    return stamp_ns


@dataclass
class DriverCounters:
    """What went wrong on the bus, cumulative since the driver was made."""

    requests: int = 0
    #: requests whose replies did not all arrive within the timeout
    timeouts: int = 0
    #: replies of the right opcode but the wrong length
    bad_replies: int = 0
    error_frames: int = 0
    #: frames with IDs outside the sensor's 16 (other devices on the bus)
    foreign_frames: int = 0
    #: the sensor's IDs out of sequence: late replies, other masters' requests
    unexpected_frames: int = 0
    #: replies whose timestamp was not CLOCK_REALTIME; stamped on receipt instead
    clock_fallbacks: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True)
class GaugeSample:
    """One strain-gauge reading: the status word, SG0..SG5 (counts) and the
    CLOCK_REALTIME ns at which the second reply was received."""

    status: int
    gauges: tuple[int, ...]
    stamp_ns: int


@dataclass(frozen=True)
class SensorInfo:
    """What :meth:`NetCanOemSensor.connect` read from the board."""

    serial: str
    firmware: FirmwareVersion
    calibration_index: int
    calibration: Calibration
    #: True when counts per unit were read, False when the firmware is too old
    #: (before 3.7) and the default 1,000,000 was assumed.
    counts_reported: bool
    #: True when the unit codes were read, False when the firmware is too old
    #: (before 3.7) and the units given to :meth:`NetCanOemSensor.connect` were assumed.
    units_reported: bool = True


class NetCanOemSensor:
    """The Net CAN OEM board with base ID ``base_id`` on ``bus``.

    ``connect()`` reads the identity and the active calibration;
    ``read_gauges()`` polls the strain gauges. The bus belongs to the caller
    (``close()`` does not shut it down). Not thread-safe: one thread polls.
    """

    def __init__(
        self,
        bus: can.BusABC,
        base_id: int = table.DEFAULT_BASE_ID,
        *,
        timeout_s: float = 0.010,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self._bus = bus
        self.base_id = base_id
        self._ids = protocol.sensor_ids(base_id)
        self.timeout_s = timeout_s
        self.counters = DriverCounters()
        self.info: SensorInfo | None = None
        #: The firmware read by :meth:`read_firmware` (None before): requests it
        #: does not implement are refused here instead of waiting for no reply.
        self.firmware: FirmwareVersion | None = None
        self._warned_clock = False
        #: per command: its request frame when it takes no values (the same frame each
        #: poll: python-can's buses do not change what they send), and its replies' IDs
        self._frames: dict[Command, tuple[can.Message | None, tuple[int, ...]]] = {}

    @property
    def is_connected(self) -> bool:
        return self.info is not None

    # --- transactions -------------------------------------------------------------

    def _classify_stray(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.counters.error_frames += 1
        elif msg.is_extended_id or msg.arbitration_id not in self._ids:
            self.counters.foreign_frames += 1
        else:
            self.counters.unexpected_frames += 1
            log.debug("unexpected frame from the sensor: %s", msg)

    def _drain(self) -> None:
        # Frames already queued belong to no request of ours (late replies, other
        # devices): count them so they cannot pass for the next reply.
        try:
            while (msg := self._bus.recv(0.0)) is not None:
                self._classify_stray(msg)
        except Exception as err:  # any backend's failure (CanError, OSError, WebsocketClosed)
            raise DeviceError(f"F/T sensor: receive failed: {err!r}") from err

    def _transact(
        self, command: Command, *values: int, timeout_s: float | None = None
    ) -> list[can.Message]:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        if self.firmware is not None and not self.firmware.supports(command.opcode):
            low = table.MIN_FIRMWARE[command.opcode]
            raise DeviceError(
                f"F/T sensor (base ID {self.base_id:#x}): {command.name} needs firmware "
                f"{low[0]}.{low[1]} or later, the board has {self.firmware}; it would not answer"
            )
        self._drain()
        frames = self._frames.get(command)
        if frames is None:
            fixed = protocol.request_length(command) == 0
            constant = protocol.encode_request(self.base_id, command) if fixed else None
            ids = tuple(protocol.can_id(self.base_id, opcode) for opcode in command.reply_opcodes)
            frames = self._frames[command] = (constant, ids)
        request, reply_ids = frames
        if request is None or values:
            request = protocol.encode_request(self.base_id, command, *values)
        self.counters.requests += 1
        try:
            self._bus.send(request)
        except Exception as err:  # any backend's failure (CanError, OSError, WebsocketClosed)
            raise DeviceError(f"F/T sensor: cannot send {command.name}: {err!r}") from err
        replies: list[can.Message] = []
        deadline = time.monotonic() + timeout
        late_reads = 0
        while len(replies) < len(reply_ids):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                late_reads += 1
            try:
                # past the deadline, still take a reply that is already queued: one that
                # came in time to a process descheduled meanwhile is not a miss (at most
                # LATE_READS frames, so a busy bus cannot hold the poll past it)
                msg = self._bus.recv(max(remaining, 0.0)) if late_reads <= LATE_READS else None
            except Exception as err:  # any backend's failure (CanError, OSError, WebsocketClosed)
                raise DeviceError(f"F/T sensor: receive failed: {err!r}") from err
            if msg is None:
                if remaining > 0:
                    continue
                self.counters.timeouts += 1
                raise DeviceTimeoutError(
                    f"F/T sensor (base ID {self.base_id:#x}): {command.name}: "
                    f"{len(replies)} of {len(reply_ids)} replies within {timeout * 1e3:.1f} ms; "
                    "check the base ID (--base-id; factory 0x20), the bus bit rate "
                    "(factory 250 kbit/s) and the wiring"
                )
            if (
                msg.is_error_frame
                or msg.is_extended_id
                or msg.arbitration_id != reply_ids[len(replies)]
            ):
                self._classify_stray(msg)
                continue
            replies.append(msg)
        return replies

    def _decode(self, fn: Callable[..., T], *args: Any) -> T:
        try:
            return fn(*args)
        except ProtocolError:
            self.counters.bad_replies += 1
            raise

    # --- commands -----------------------------------------------------------------

    def read_serial(self) -> str:
        (reply,) = self._transact(table.READ_SERIAL)
        result: str = self._decode(protocol.decode_serial, bytes(reply.data))
        return result

    def read_firmware(self) -> FirmwareVersion:
        """Read the firmware version and remember it (:attr:`firmware`): later
        requests the firmware does not implement raise ``DeviceError`` at once."""
        (reply,) = self._transact(table.READ_FIRMWARE)
        result: FirmwareVersion = self._decode(protocol.decode_firmware, bytes(reply.data))
        self.firmware = result
        return result

    def set_calibration(self, index: int) -> None:
        """Select the active calibration and check the echo.

        Raises ``ValueError`` for an index outside 0..15 and
        :class:`~common.errors.DeviceFaultError` when the board echoes another.
        """
        if not 0 <= index <= table.CALIBRATION_MAX:
            raise ValueError(f"calibration index {index} out of range 0..{table.CALIBRATION_MAX}")
        (reply,) = self._transact(table.SET_CALIBRATION, index)
        echo: int = self._decode(protocol.decode_calibration_echo, bytes(reply.data))
        if echo != index:
            raise DeviceFaultError(
                f"F/T sensor: set active calibration {index}, the board echoed {echo}; "
                "the board may not hold that calibration (try --calibration 0)"
            )

    def read_matrix(self) -> list[tuple[float, ...]]:
        """The active 6x6 calibration matrix, row by row (Fx Fy Fz Tx Ty Tz)."""
        rows = []
        for axis in range(6):
            replies = self._transact(table.READ_MATRIX, axis)
            rows.append(self._decode(protocol.decode_matrix_row, [bytes(r.data) for r in replies]))
        return rows

    def read_counts_per_unit(self) -> tuple[int, int]:
        (reply,) = self._transact(table.READ_COUNTS_PER_UNIT)
        result: tuple[int, int] = self._decode(protocol.decode_counts_per_unit, bytes(reply.data))
        return result

    def read_unit_codes(self) -> tuple[int, int]:
        (reply,) = self._transact(table.READ_UNIT_CODES)
        result: tuple[int, int] = self._decode(protocol.decode_unit_codes, bytes(reply.data))
        return result

    def reset(self) -> None:
        """Reset the board (no reply; the calibration must be set again)."""
        self._transact(table.RESET)
        self.info = None

    def connect(
        self,
        calibration_index: int = 0,
        *,
        timeout_s: float | None = None,
        units_if_unreported: tuple[int, int] = (table.FORCE_UNIT_N, table.TORQUE_UNIT_NM),
    ) -> SensorInfo:
        """Read the firmware version first, then the serial, set the calibration
        (echo checked), read the matrix, and, from firmware 3.7, the counts per
        unit and the unit codes. A board before 3.7 has neither command (ATI
        manual 9610-05-1030-04, docs/devices.md): it is not asked; 1,000,000 counts
        per unit and ``units_if_unreported`` (force, torque unit codes: those of
        the calibration certificate; default N and N*m) are used. Each request
        waits ``timeout_s`` (default: the poll timeout, at least 0.2 s; start-up
        is not paced).

        Raises :class:`~common.errors.DeviceTimeoutError` (naming the request)
        when the board does not answer, :class:`~common.errors.DeviceFaultError`
        on a bad echo and :class:`~services.force.protocol.ProtocolError` on a
        malformed reply or an unknown unit code.
        """
        protocol.unit_scale(*units_if_unreported)  # validates before the bus is used
        saved = self.timeout_s
        self.timeout_s = max(saved, 0.2) if timeout_s is None else timeout_s
        try:
            firmware = self.read_firmware()
            serial = self.read_serial()
            self.set_calibration(calibration_index)
            matrix = self.read_matrix()
            if firmware.reports_counts_per_unit:
                counts_force, counts_torque = self.read_counts_per_unit()
            else:
                counts_force = counts_torque = table.DEFAULT_COUNTS_PER_UNIT
            if firmware.reports_unit_codes:
                force_unit, torque_unit = self.read_unit_codes()
            else:
                force_unit, torque_unit = units_if_unreported
            calibration = self._decode(
                Calibration, matrix, counts_force, counts_torque, force_unit, torque_unit
            )
        finally:
            self.timeout_s = saved
        self.info = SensorInfo(
            serial=serial,
            firmware=firmware,
            calibration_index=calibration_index,
            calibration=calibration,
            counts_reported=firmware.reports_counts_per_unit,
            units_reported=firmware.reports_unit_codes,
        )
        if not firmware.reports_unit_codes:
            log.warning(
                "F/T sensor firmware %s does not report unit codes (3.7 and later do): "
                "assuming %s and %s",
                firmware,
                table.FORCE_UNITS[force_unit][0],
                table.TORQUE_UNITS[torque_unit][0],
            )
        log.info(
            "F/T sensor %s, firmware %s, calibration %s, %s counts/%s, %s counts/%s",
            serial,
            firmware,
            calibration_index,
            counts_force,
            table.FORCE_UNITS[force_unit][0],
            counts_torque,
            table.TORQUE_UNITS[torque_unit][0],
        )
        return self.info

    def read_gauges(self) -> GaugeSample:
        """Poll the six strain gauges once.

        The stamp is the receive time of the second reply (python-can's
        ``msg.timestamp``) as CLOCK_REALTIME ns; when the interface's stamps are
        not on that clock, the local receive time is used and counted. Raises
        :class:`~common.errors.DeviceTimeoutError` or
        :class:`~services.force.protocol.ProtocolError`.
        """
        first, second = self._transact(table.READ_SG)
        now_ns = time.time_ns()
        status, gauges = self._decode(protocol.decode_sg, bytes(first.data), bytes(second.data))
        stamp_ns = realtime_stamp_ns(second.timestamp, now_ns)
        if stamp_ns is None:
            self.counters.clock_fallbacks += 1
            if not self._warned_clock:
                self._warned_clock = True
                log.warning(
                    "CAN timestamps are not CLOCK_REALTIME (got %s s); stamping on receipt",
                    second.timestamp,
                )
            stamp_ns = now_ns
        return GaugeSample(status=status, gauges=gauges, stamp_ns=stamp_ns)

    def close(self) -> None:
        """Forget the connection (the sensor is passive; nothing to make safe)."""
        self.info = None
        self.firmware = None
