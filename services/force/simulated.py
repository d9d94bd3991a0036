"""A simulated ATI Net CAN OEM board that answers the protocol on any python-can bus.

It is a first-class backend: the real driver (:mod:`services.force.device`)
talks to it exactly as to the board, over ``virtual``, ``remote`` (the
loopback server) or SocketCAN. Its wrench comes from a *force source*, a
callable ``source(time_s) -> [fx, fy, fz, tx, ty, tz]`` (N, N*m; three values
mean zero torque) called once per strain-gauge request with the CLOCK_REALTIME
time in seconds; the simulated rig passes one that reads its state, a test a
:func:`constant` or :func:`scripted` one.

The gauges it reports are ``offset + inverse(matrix) @ (wrench / SI per count)``
plus Gaussian noise, rounded and saturated to signed 16 bits, so the driver's
``matrix @ (gauges - bias) / counts`` recovers the wrench within one count.

It behaves as the ATI manual says a board does (docs/devices.md),
and is at least as lenient as a real one:

- it answers on the factory base ID 0x20 (IDs 0x200..0x20F) unless told otherwise;
- it dispatches on the identifier: data bytes past a request's layout (the one
  zero byte a public python-can Mini45 driver sends) are ignored and counted
  (``extra_byte_requests``), and the reply is the same as without them;
- it answers only the commands its firmware has: before 3.7 no counts per unit
  and no unit codes, before 3.8 no diagnostic ADC. A request it does not
  implement (or an opcode it does not know) gets no reply, as the manual implies
  for an old board ("it would wait for a reply that never comes"), and is
  counted (``unsupported_requests``).

Standalone::

    python -m services.force.simulated --can-interface remote \\
        --can-channel ws://127.0.0.1:PORT/ [--force-n fx,fy,fz] [--torque-nm tx,ty,tz]
"""

from __future__ import annotations

import argparse
import logging
import operator
import signal
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import FrameType

import can
import numpy as np

from common.canbus import add_can_args, open_bus
from common.settings import Flag, add_args, from_args, int_auto, nested, setting
from services.force import netcanoem as table
from services.force import protocol
from services.force.netcanoem import Opcode
from services.force.protocol import Calibration, FirmwareVersion, ProtocolError

log = logging.getLogger(__name__)

ForceSource = Callable[[float], Sequence[float]]
#: Opcodes on which the board only replies (second and third frames of READ_SG
#: and READ_MATRIX): a frame there is not a request.
_REPLY_ONLY_OPCODES = frozenset({Opcode.READ_SG_B, Opcode.READ_MATRIX_B, Opcode.READ_MATRIX_C})
#: Standard normals of the gauge noise drawn from the generator at a time (1,000
#: requests' worth at 6 a request).
_NORMAL_BATCH = 6000
#: A hook that may drop, alter or add reply frames (tests: missing replies,
#: wrong lengths, stray IDs); gets the request and the replies, returns what to send.
ReplyFilter = Callable[[can.Message, list[can.Message]], list[can.Message]]

#: A realistic, non-diagonal Nano-class calibration matrix (rows Fx Fy Fz Tx Ty
#: Tz, columns SG0..SG5), scaled for 1,000,000 counts per N and per N*m: the
#: force rows combine gauge pairs with cross-talk, the torque rows are smaller.
DEFAULT_MATRIX: tuple[tuple[float, ...], ...] = (
    (12.4, -35.7, -6.1, 1641.3, -21.8, -1622.9),
    (-27.5, 1889.2, 14.3, -948.6, 8.9, -957.1),
    (2231.8, -18.6, 2254.2, -29.4, 2219.7, -33.8),
    (-1.9, 26.4, -41.7, -12.6, 43.5, -11.8),
    (48.9, -1.2, -24.6, 21.3, -25.8, -20.7),
    (0.8, 26.1, 1.3, 25.4, 0.6, 26.3),
)
#: Unloaded gauge readings (counts): what a tare removes.
DEFAULT_OFFSET_COUNTS: tuple[int, ...] = (118, -342, 57, 83, -209, 16)


def constant(wrench: Sequence[float]) -> ForceSource:
    """A source that always returns ``wrench`` (3 or 6 values, N and N*m)."""
    fixed = _six(wrench)
    return lambda _time_s: fixed


def scripted(segments: Sequence[tuple[int, Sequence[float]]]) -> ForceSource:
    """A source that plays ``(n_requests, wrench)`` segments in order, one call per
    strain-gauge request; the last wrench holds for ever. ``n_requests`` of the
    last segment is ignored."""
    if not segments:
        raise ValueError("scripted() needs at least one segment")
    plan = [(int(n), _six(w)) for n, w in segments]
    calls = 0
    lock = threading.Lock()

    def source(_time_s: float) -> Sequence[float]:
        nonlocal calls
        with lock:
            index = calls
            calls += 1
        for n, wrench in plan[:-1]:
            if index < n:
                return wrench
            index -= n
        return plan[-1][1]

    return source


def _six(wrench: Sequence[float]) -> tuple[float, ...]:
    values = tuple(float(v) for v in wrench)
    if len(values) == 3:
        values += (0.0, 0.0, 0.0)
    if len(values) != 6:
        raise ValueError(f"a wrench has 3 (force) or 6 values, got {len(values)}")
    return values


@dataclass
class SimulatedBoardConfig:
    """What the simulated board reports; defaults are a Nano-class sensor in SI units.

    ``firmware`` 3.7 or later reports ``counts_per_force`` / ``counts_per_torque``
    and the unit codes; an older board ignores the counts (its matrix is scaled
    for 1,000,000 counts per unit) and does not report the units (a driver must
    know them from the calibration certificate). The default, 3.8.0, is our
    choice of a firmware that has every command.
    """

    base_id: int = table.DEFAULT_BASE_ID
    matrix: Sequence[Sequence[float]] = DEFAULT_MATRIX
    counts_per_force: int = table.DEFAULT_COUNTS_PER_UNIT
    counts_per_torque: int = table.DEFAULT_COUNTS_PER_UNIT
    force_unit: int = table.FORCE_UNIT_N
    torque_unit: int = table.TORQUE_UNIT_NM
    serial: str = "FT24117"
    firmware: FirmwareVersion = field(default_factory=lambda: FirmwareVersion(3, 8, 0))
    #: Calibration indices the board holds (SET_CALIBRATION echoes only these).
    calibrations: tuple[int, ...] = (0,)
    offset_counts: Sequence[int] = DEFAULT_OFFSET_COUNTS
    noise_counts: float = 0.0
    seed: int | None = None


class SimulatedNetCanOem:
    """The simulated board: answers requests on ``bus`` from its own thread.

    ``status`` (the status word of every strain-gauge reply) and ``source`` may
    be set at any time; ``reply_filter`` lets a test drop or alter replies.
    Requests are gated by firmware as in the module docstring; :meth:`stats`
    counts what came in.
    """

    def __init__(
        self,
        bus: can.BusABC,
        config: SimulatedBoardConfig | None = None,
        source: ForceSource | None = None,
        *,
        reply_filter: ReplyFilter | None = None,
    ) -> None:
        self.config = config or SimulatedBoardConfig()
        cfg = self.config
        self._bus = bus
        self._ids = protocol.sensor_ids(cfg.base_id)
        sg = table.READ_SG
        self._sg_layout = tuple(
            (protocol.can_id(cfg.base_id, opcode), struct.Struct(fmt), operator.itemgetter(*order))
            for opcode, fmt, order in zip(
                sg.reply_opcodes, sg.reply_formats, (table.SG_ORDER_REPLY_1, table.SG_ORDER_REPLY_2),
                strict=True,
            )
        )
        self._counts_supported = cfg.firmware.reports_counts_per_unit
        counts_force = (
            cfg.counts_per_force if self._counts_supported else table.DEFAULT_COUNTS_PER_UNIT
        )
        counts_torque = (
            cfg.counts_per_torque if self._counts_supported else table.DEFAULT_COUNTS_PER_UNIT
        )
        # The board sends float32; compute with exactly what the driver will read.
        matrix32 = np.asarray(cfg.matrix, dtype=np.float32).astype(np.float64)
        self.calibration = Calibration(
            matrix32, counts_force, counts_torque, cfg.force_unit, cfg.torque_unit
        )
        self._offset = np.asarray(cfg.offset_counts, dtype=np.float64)
        if self._offset.shape != (6,):
            raise ValueError(f"offset_counts needs 6 values, got {len(cfg.offset_counts)}")
        self._offset_list: list[float] = self._offset.tolist()
        self._rng = np.random.default_rng(cfg.seed)
        self._normal_batch: list[float] = []
        self._normal_next = 0
        self.source: ForceSource = source or constant((0.0,) * 6)
        self.reply_filter = reply_filter
        self.status = 0
        self.active_calibration = cfg.calibrations[0]
        #: requests answered (or, for RESET, acted on)
        self.requests = 0
        self.sg_requests = 0
        #: frames on the board's IDs that are no request: a reply opcode
        #: (1, 3, 4), or a request with fewer data bytes than its layout
        self.ignored_frames = 0
        #: requests of an opcode this firmware does not implement (no reply)
        self.unsupported_requests = 0
        #: requests with data bytes past their layout (answered as without them)
        self.extra_byte_requests = 0
        self.resets = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- answering ----------------------------------------------------------------

    def gauges_for(self, wrench_si: Sequence[float]) -> tuple[int, ...]:
        """The gauge counts the board reports for a wrench (N, N*m), noise included:
        ``offset + inverse map + N(0, noise)``, rounded half to even and saturated to
        signed 16 bits."""
        # Six values in Python floats, not numpy calls on 6-vectors (a few us each):
        # the same IEEE operations in the same order as the array expression
        # ``offset + gauges + (0.0 + noise * z)`` with z the generator's standard
        # normals (what ``normal(0.0, noise, 6)`` draws), hence the same counts.
        if len(wrench_si) != 6:
            wrench_si = _six(wrench_si)
        deltas = self.calibration.gauges_for(wrench_si).tolist()
        noise = self.config.noise_counts
        if noise > 0:
            z = self._normals(6)
            raw = [o + d + (0.0 + noise * n) for o, d, n in zip(self._offset_list, deltas, z, strict=True)]
        else:
            raw = [o + d for o, d in zip(self._offset_list, deltas, strict=True)]
        # round() as numpy's rint (half to even); a NaN raises ValueError as int() did
        return tuple([-32768 if v < -32768.0 else 32767 if v > 32767.0 else round(v) for v in raw])

    def _normals(self, n: int) -> list[float]:
        """The next ``n`` standard normals of the board's generator, drawn in batches
        (one call a batch): the same stream as ``n`` at a time."""
        start = self._normal_next
        if start + n > len(self._normal_batch):
            self._normal_batch = self._normal_batch[start:] + self._rng.standard_normal(
                _NORMAL_BATCH
            ).tolist()
            start = 0
        self._normal_next = start + n
        return self._normal_batch[start : start + n]

    def _encode_sg(self, status: int, gauges: tuple[int, ...]) -> list[can.Message]:
        """:func:`protocol.encode_sg` of this board's base ID, its IDs, formats and
        gauge orders taken once (500 requests a second: its per-call ID checks and
        format lookups were a fifth of the request's CPU)."""
        (id_1, layout_1, order_1), (id_2, layout_2, order_2) = self._sg_layout
        return [
            can.Message(arbitration_id=id_1, data=layout_1.pack(status, *order_1(gauges)),
                        is_extended_id=False),
            can.Message(arbitration_id=id_2, data=layout_2.pack(*order_2(gauges)),
                        is_extended_id=False),
        ]

    def handle(self, msg: can.Message) -> list[can.Message]:
        """The reply frames to one received frame (empty for frames not for us)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return []
        if msg.arbitration_id not in self._ids:
            return []
        _, opcode = protocol.split_id(msg.arbitration_id)
        if opcode in _REPLY_ONLY_OPCODES:
            self.ignored_frames += 1
            return []
        command = table.COMMANDS.get(opcode)
        if command is None or not self.config.firmware.supports(opcode):
            self.unsupported_requests += 1
            log.debug(
                "simulated board (firmware %s): no reply to opcode %s", self.config.firmware, opcode
            )
            return []
        try:
            values, extra = protocol.decode_request_lenient(command, bytes(msg.data))
        except ProtocolError as err:
            self.ignored_frames += 1
            log.debug("simulated board ignores frame: %s", err)
            return []
        if extra:
            self.extra_byte_requests += 1
        self.requests += 1
        replies = self._answer(command.opcode, values)
        if self.reply_filter is not None:
            replies = self.reply_filter(msg, replies)
        return replies

    def _answer(self, opcode: Opcode, values: tuple[int, ...]) -> list[can.Message]:
        cfg, base = self.config, self.config.base_id
        if opcode == Opcode.READ_SG:
            self.sg_requests += 1
            wrench = self.source(time.time())
            return self._encode_sg(self.status, self.gauges_for(wrench))
        if opcode == Opcode.READ_MATRIX:
            (axis,) = values
            if axis > 5:
                return []
            return protocol.encode_matrix_row(base, self.calibration.matrix[axis])
        if opcode == Opcode.READ_SERIAL:
            return [protocol.encode_serial(base, cfg.serial)]
        if opcode == Opcode.SET_CALIBRATION:
            (index,) = values
            if index in cfg.calibrations:
                self.active_calibration = index
            return [protocol.encode_reply(base, table.SET_CALIBRATION, 0, self.active_calibration)]
        if opcode == Opcode.READ_COUNTS_PER_UNIT:
            cal = self.calibration
            return [
                protocol.encode_reply(
                    base,
                    table.READ_COUNTS_PER_UNIT,
                    0,
                    cal.counts_per_force,
                    cal.counts_per_torque,
                )
            ]
        if opcode == Opcode.READ_UNIT_CODES:
            return [
                protocol.encode_reply(
                    base, table.READ_UNIT_CODES, 0, cfg.force_unit, cfg.torque_unit
                )
            ]
        if opcode == Opcode.READ_DIAGNOSTIC_ADC:
            return [protocol.encode_reply(base, table.READ_DIAGNOSTIC_ADC, 0, 2048)]
        if opcode == Opcode.RESET:
            self.resets += 1
            self.active_calibration = cfg.calibrations[0]
            return []
        if opcode == Opcode.READ_FIRMWARE:
            return [protocol.encode_firmware(base, cfg.firmware)]
        return []

    def stats(self) -> dict[str, int]:
        """The board's counters (see ``__init__``) as a dict."""
        return {
            "requests": self.requests,
            "sg_requests": self.sg_requests,
            "ignored_frames": self.ignored_frames,
            "unsupported_requests": self.unsupported_requests,
            "extra_byte_requests": self.extra_byte_requests,
            "resets": self.resets,
        }

    # --- the thread ----------------------------------------------------------------

    def start(self) -> SimulatedNetCanOem:
        """Start answering on the bus (a daemon thread); returns self."""
        if self._thread is not None:
            raise RuntimeError("simulated board already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-netcanoem", daemon=True)
        self._thread.start()
        return self

    def run_forever(self) -> None:
        """Answer on the bus in the calling thread until :meth:`stop`."""
        self._run()

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(0.1)
            except Exception as err:  # any backend's failure (CanError, OSError, WebsocketClosed)
                failures += 1
                level = logging.WARNING if failures == 1 else logging.DEBUG
                log.log(level, "simulated board: receive failed (%s so far): %s", failures, err)
                if self._stop.wait(0.1):
                    break
                continue
            if msg is None:
                continue
            for reply in self.handle(msg):
                try:
                    self._bus.send(reply)
                except Exception as err:  # as above
                    log.warning("simulated board: send failed: %r", err)

    def stop(self) -> None:
        """Stop answering and join the thread (the bus stays open: the caller owns it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> SimulatedNetCanOem:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --- standalone ------------------------------------------------------------------------


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected three numbers a,b,c, got {text!r}") from err
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers a,b,c, got {text!r}")
    return values


def _firmware(text: str) -> FirmwareVersion:
    try:
        major, minor, build = (int(v) for v in text.split("."))
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected a firmware version MAJOR.MINOR.BUILD such as 3.2.7, got {text!r}"
        ) from err
    if not (0 <= major <= 255 and 0 <= minor <= 255 and 0 <= build <= 0xFFFF):
        raise argparse.ArgumentTypeError(
            f"firmware {text!r}: major and minor 0..255, build 0..65535"
        )
    return FirmwareVersion(major, minor, build)


@dataclass(frozen=True)
class _StandaloneBoard:
    """The standalone board's settings: SimulatedBoardConfig's fields (their help
    here) and the constant load it reports."""

    board: SimulatedBoardConfig = nested(SimulatedBoardConfig, flags={
        "base_id": Flag("board base ID, 0x00..0x7f (0x20 is the factory setting: IDs "
                        "0x200..0x20f)", parse=int_auto, show="0x20"),
        "firmware": Flag("firmware version MAJOR.MINOR.BUILD the board reports and behaves as "
                         "(before 3.7: no counts per unit, no unit codes)", parse=_firmware),
        "noise_counts": Flag("Gaussian gauge noise, standard deviation in counts"),
        "serial": Flag("serial number (8 ASCII max)"),
    })
    force_n: tuple[float, ...] = setting((0.0, 0.0, 0.0), "constant force fx,fy,fz in N",
                                         parse=_floats, show="0,0,0")
    torque_nm: tuple[float, ...] = setting((0.0, 0.0, 0.0), "constant torque tx,ty,tz in N*m",
                                           parse=_floats, show="0,0,0")
    load_after: int = setting(0, "report zero load for the first N gauge requests, then "
                              "--force-n/--torque-nm (lets a tare see the unloaded sensor)",
                              metavar="N")
    status: int = setting(0, "status word to report, e.g. 0x8040", parse=int_auto)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.force.simulated",
        description="A simulated ATI Net CAN OEM F/T board answering on a python-can bus.",
    )
    add_can_args(parser)
    add_args(parser, _StandaloneBoard)
    parser.add_argument("--log-level", default="INFO")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the simulated board until SIGINT/SIGTERM; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    standalone = from_args(_StandaloneBoard, args)
    config = standalone.board
    bus = open_bus(args)
    try:
        load = tuple(standalone.force_n) + tuple(standalone.torque_nm)
        source = (
            scripted([(standalone.load_after, (0.0,) * 6), (1, load)])
            if standalone.load_after > 0
            else constant(load)
        )
        board = SimulatedNetCanOem(bus, config, source)
        board.status = standalone.status

        def _on_signal(signum: int, _frame: FrameType | None) -> None:
            log.info("signal %s: stopping", signum)
            board.stop()

        signal.signal(signal.SIGINT, _on_signal)
        signal.signal(signal.SIGTERM, _on_signal)
        log.info(
            "simulated Net CAN OEM board, base ID %#x, firmware %s, on %s",
            config.base_id,
            config.firmware,
            bus.channel_info,
        )
        board.run_forever()
    finally:
        try:
            bus.shutdown()
        except Exception as err:  # a dead connection cannot be closed cleanly
            log.warning("closing the CAN bus failed: %r", err)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
