"""The CANopen master for one Maxon EPOS4 in cyclic synchronous torque mode.

``Epos4Master`` drives the EPOS4 through the ``canopen`` package:

0. the master's heartbeat (0x700 + ``master_node_id``, every ``heartbeat_ms``)
   starts at once, so a drive whose previous master died hears a master again
   before its heartbeat consumer (0x1016) runs out;
1. the device type (0x1000) must say CiA 402; statusword 0x6041 and modes
   display 0x6061 by SDO. A drive found in *operation enabled* in CST is **taken
   over** (see below). Otherwise: a drive in fault 0x8120/0x8130 (recovery per
   the EPOS4 Firmware Specification: NMT reset communication, then a fault
   reset) gets an NMT reset communication; then NMT pre-operational;
2. motor data by SDO: rated torque 0x6076, nominal current 0x3001:01, output
   current limit 0x3001:02, torque constant 0x3001:05;
3. target torque 0x6071 = 0 (taken over: the value read from it), modes of
   operation 0x6060 = 10 (CST), communication cycle period 0x1006 and
   interpolation time period 0x60C2 (the SYNC period), producer heartbeat
   0x1017, abort connection option code 0x6007 (``abort_connection_option``),
   heartbeat consumer 0x1016:01 on the master's own heartbeat
   (``watchdog_ms``): if the master dies the drive keeps its last target torque
   that long, then reacts as 0x6007 says;
4. PDOs by SDO: RPDO1 = controlword 0x6040 + target torque 0x6071 (sync),
   TPDO1 = statusword 0x6041 + modes display 0x6061 + current actual averaged
   0x30D1:01 (sync), TPDO2 = position 0x6064 + velocity 0x606C (sync), the rest
   not valid (taken over: read back, and rewritten only if they differ);
5. NMT operational, then RPDO1 and SYNC every ``1 / rate_hz``;
6. the CiA 402 state machine to operation enabled, with a fault reset first when
   the drive is in fault (our sequence, not ``BaseNode402``'s: see ``enable``).

Take-over: a restarted master finds the drive enabled at the current its
predecessor left (the drive held it, see 0x6007). It sends no NMT state change
(a CiA 402 drive may treat leaving NMT operational as a lost connection), reads
0x6071 and writes the same value back, fills RPDO1 with controlword *enable
operation* and that set-point before its first transmission, and never runs the
start-up sequence: the current does not step.

Current set-points go to target torque in per mille of the rated torque:
``permille = 1000 * current_a * kt / rated_torque``, with ``kt`` the torque
constant (flag, else 0x3001:05). Every set-point is clamped to ``max_current_a``
(and to the drive's output current limit).

Safety: ``close()`` sends 0 A and disables the drive (switch on disabled) unless
told to hold; ``set_current(..., valid_for_s=T)`` makes the master itself fall
back to 0 A when no new set-point comes within T, so a stalled caller cannot
leave a current on.

Cyclic traffic is canopen's: ``network.sync.start(period)`` for SYNC,
``rpdo[1].start(period)`` for RPDO1 (a controlword or set-point change writes the
PDO's variables, which call ``pdo.update()``: the running task sends the new data
from its next frame on, at the same period; the change also goes out at once by
``pdo.transmit()``, at most once a SYNC period, so that it is applied at the next
SYNC whatever the phase of the two tasks) and ``network.send_periodic`` for the
heartbeat. All three are python-can ``send_periodic`` tasks: the kernel's
broadcast manager on SocketCAN, a python-can thread per task in this process
elsewhere (``virtual``, the loopback UDP bus, python-can-remote: see below).
SYNC and RPDO1 are two tasks of one period, RPDO1 started first: it normally
reaches the drive just before the SYNC that applies it; where scheduling swaps
the two, the drive applies the set-point one SYNC later. What stays hand-written,
and why:

- the set-point's validity deadline: a thread (``epos4-setpoint-deadline``) that
  sleeps until the deadline and then puts 0 A into RPDO1. A periodic task sends
  what it was given; nothing in canopen or python-can expires it. The thread
  wakes only when a deadline is set or shortened, and at its expiry;
- errors counted when the bus fails: python-can's thread-based task stops for
  good at its first failed send unless it has an ``on_error`` handler, which
  canopen does not give it; the master sets ours on each task (the private
  ``_task`` of canopen's ``PeriodicMessageTask``), which counts the failure
  (``send_errors``, ``last_error``) and keeps the task sending, so SYNC resumes
  when the bus does. The kernel's and the server's tasks report no send errors to
  us: there a failing bus shows as stale feedback;
- python-can-remote (0.3.0) runs a periodic task in its server, not in the client,
  and there it outlives a killed client: the server's thread that relays frames
  to the client dies on the dead socket before it shuts that client's bus down,
  which is what would stop its tasks. Our heartbeat would go on after the master
  died and the drive's watchdog would never act (``test_processes.py`` saw no
  heartbeat loss in 10 s after a SIGKILL). On a python-can-remote bus the master
  therefore gives its bus instance back python-can's default
  ``_send_periodic_internal`` (a thread in this process, gone with it). Its
  ``modify_data`` is broken besides (it stops the task, then raises TypeError on
  ``super(self)``).

What changed with it: on SocketCAN the heartbeat and SYNC no longer stop when
the master's Python stalls (the kernel sends them): a drive keeps its last
set-point as long as the master's process and socket live, and its watchdog
(0x1016) acts when the process dies or closes the bus, not when it is merely
descheduled. A thread-based task
that overran catches up in a burst of frames (python-can keeps its schedule),
where the old cycle thread skipped.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
from can.broadcastmanager import ThreadBasedCyclicSendTask
from can_remote.client import RemoteBus
from canopen.emcy import EmcyError
from canopen.network import PeriodicMessageTask
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from common.errors import ConfigError, DeviceError, DeviceFaultError, DeviceTimeoutError
from services.motor import objects as obj
from services.motor.od import build_object_dictionary

logger = logging.getLogger(__name__)

INT16_MAX = 32767
NMT_OPERATIONAL = 5  # state byte of our heartbeat


#: SDO requests resent after a timeout before the drive counts as not answering
SDO_RETRIES = 3


class _FirstAndEveryThousandth(logging.Filter):
    """python-can logs every failed periodic send with its traceback (logger
    ``can.bcm``), three tasks at ``rate_hz`` while a bus is down; pass the first and
    every 1000th (the master counts them all in ``send_errors``)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen = 0

    def filter(self, record: logging.LogRecord) -> bool:
        self.seen += 1
        return self.seen == 1 or self.seen % 1000 == 0


_SEND_ERROR_LOG_FILTER = _FirstAndEveryThousandth()


@dataclass(frozen=True)
class MasterConfig:
    """Settings of the EPOS4 master; SI units.

    ``torque_constant_nm_per_a``: None reads 0x3001:05 from the drive.
    ``counts_per_rev``: encoder increments per motor revolution (quadcounts for
    an incremental encoder: 4 x lines). ``gear_ratio``: motor revolutions per
    pinion revolution. ``pinion_radius_m``: pitch radius of the pinion that moves
    the finger; position_m = counts / counts_per_rev / gear_ratio * 2 pi r.
    ``feedback_timeout_s``: TPDO silence after which the feedback is stale (motor/state
    says ``enabled`` false, ``fault`` "no feedback from the drive": a report; the
    drive's own watch of the master is 0x1016). 0.5 s, 50 TPDOs at 100 Hz, as the
    motor service's command timeout: 0.2 s reported a silence once in the 30-minute
    soak at a load average of 4.7 on 2 cores (docs/faults.md, "Soak"), where the
    simulated drive and the master are Python processes that can be descheduled
    that long (which of the two it was is not known).
    ``heartbeat_ms``: heartbeat period of the drive (0x1017) and of the master,
    which sends its own as node ``master_node_id``. ``watchdog_ms``: the drive's
    heartbeat consumer time for the master (0x1016:01): how long the drive keeps
    the last target torque after the master fell silent (a held object stays
    held while a supervisor restarts the service), before it reacts as
    ``abort_connection_option`` (0x6007: 0 no action = hold for ever, 1 fault,
    2 disable voltage, 3 quick stop) says. 0 disables the watch (hold for ever).
    The default 30 s outlasts a supervised restart of the motor service on a
    loaded machine (up to 13.4 s measured at load average 25-28 on 2 cores, where
    5 s dropped the object; figures in README.md); after it the drive quick-stops
    to 0 A, because without the service no estop reaches it.
    """

    node_id: int = 1
    rate_hz: float = 100.0
    max_current_a: float = 1.0
    torque_constant_nm_per_a: float | None = None
    counts_per_rev: int = 4096
    gear_ratio: float = 1.0
    pinion_radius_m: float = 0.01
    sdo_timeout_s: float = 0.5
    state_timeout_s: float = 2.0
    heartbeat_ms: int = 100
    feedback_timeout_s: float = 0.5
    master_node_id: int = 127
    watchdog_ms: int = 30000
    abort_connection_option: int = int(obj.AbortConnectionOption.QUICK_STOP)

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, accepted: str) -> None:
            if not ok:
                raise ConfigError(f"{name}={getattr(self, name)!r} out of range: {accepted}")

        check("node_id", 1 <= self.node_id <= 127, "1..127")
        check("rate_hz", 1.0 <= self.rate_hz <= 1000.0, "1..1000 Hz")
        check("max_current_a", 0.0 <= self.max_current_a <= 100.0, "0..100 A")
        check("torque_constant_nm_per_a", self.torque_constant_nm_per_a is None
              or 0.0 < self.torque_constant_nm_per_a < 10.0, "None or (0, 10) Nm/A")
        check("counts_per_rev", self.counts_per_rev > 0, "> 0")
        check("gear_ratio", self.gear_ratio > 0, "> 0")
        check("pinion_radius_m", self.pinion_radius_m > 0, "> 0 m")
        check("sdo_timeout_s", self.sdo_timeout_s > 0, "> 0 s")
        check("state_timeout_s", self.state_timeout_s > 0, "> 0 s")
        check("heartbeat_ms", 0 <= self.heartbeat_ms <= 65535, "0..65535 ms")
        check("feedback_timeout_s", self.feedback_timeout_s > 0, "> 0 s")
        check("master_node_id", 1 <= self.master_node_id <= 127
              and self.master_node_id != self.node_id, "1..127, not the drive's node_id")
        check("watchdog_ms", self.watchdog_ms == 0 or (
            self.heartbeat_ms > 0 and 3 * self.heartbeat_ms <= self.watchdog_ms <= 65535),
            "0 (off) or 3 x heartbeat_ms..65535 ms")
        check("abort_connection_option", self.abort_connection_option in tuple(
            obj.AbortConnectionOption), "0 no action, 1 fault, 2 disable voltage, 3 quick stop")

    @property
    def period_s(self) -> float:
        """The SYNC period [s]."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class DriveFeedback:
    """What the drive last reported, in SI units.

    ``stamp_ns``: CLOCK_REALTIME of the reception of TPDO1 (0: nothing yet).
    ``fault_code``: the EMCY / 0x603F code while the drive is in fault, else None.
    ``stale``: no TPDO within ``feedback_timeout_s``.
    """

    stamp_ns: int = 0
    statusword: int = 0
    state: obj.State | None = None
    mode: int = 0
    current_a: float = 0.0
    position_m: float = 0.0
    velocity_m_s: float = 0.0
    fault_code: int | None = None
    stale: bool = True

    @property
    def enabled(self) -> bool:
        """Operation enabled: the drive follows the target torque."""
        return self.state == obj.State.OPERATION_ENABLED and not self.stale

    @property
    def fault(self) -> str | None:
        """A short fault text, or None when the drive is healthy."""
        if self.stale:
            return "no feedback from the drive"
        if self.state in (obj.State.FAULT, obj.State.FAULT_REACTION_ACTIVE) or \
                self.statusword & obj.Sw.FAULT:
            code = self.fault_code or 0
            return f"drive fault 0x{code:04X}"
        return None


def rated_torque_nm(raw: int, expected_nm: float) -> tuple[float, str]:
    """0x6076 in Nm and the unit it was read in: the EPOS4 computes it from its motor
    data (0x3001:01 nominal current x 0x3001:05 torque constant, ``expected_nm``), so
    of uNm (maxon's reading) and mNm (CiA 402's) the one that agrees with them within
    a factor of 3 is taken; a 1000-fold error in every current is not left to a
    guess. 0 falls back to ``expected_nm``.

    Raises:
        DeviceError: neither unit agrees, or there is no rated torque at all.
    """
    if raw <= 0:
        if expected_nm > 0:
            return expected_nm, "0: nominal current x torque constant"
        raise DeviceError("neither 0x6076 nor 0x3001:01 x 0x3001:05 gives a rated torque")
    if not expected_nm > 0:
        raise DeviceError(f"0x6076 = {raw} and no 0x3001:01 x 0x3001:05 to tell its unit "
                          "(uNm or mNm) from")
    unit, value = min((("uNm", raw * 1e-6), ("mNm", raw * 1e-3)),
                      key=lambda u: abs(math.log(u[1] / expected_nm)))
    if abs(math.log(value / expected_nm)) > math.log(3.0):
        raise DeviceError(f"0x6076 = {raw} agrees with nominal current x torque constant "
                          f"({expected_nm:.6f} Nm) neither in uNm nor in mNm")
    return value, unit


class Epos4Master:
    """The master of one EPOS4 on ``network`` (a connected ``canopen.Network``).

    Call ``start()`` (raises DeviceTimeoutError when the drive does not answer,
    DeviceFaultError when it stays in fault, DeviceError otherwise), then
    ``set_current()`` at will; ``close()`` leaves the drive at 0 A and disabled.
    """

    def __init__(self, network: canopen.Network, config: MasterConfig | None = None):
        self.config = config or MasterConfig()
        self._network = network
        self.node = canopen.RemoteNode(self.config.node_id,
                                       build_object_dictionary(self.config.node_id))
        self.node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout_s
        # a late reply on a busy bus (the loopback server is pure Python) is retried,
        # not taken for a dead drive: start-up is only SDO
        self.node.sdo.MAX_RETRIES = SDO_RETRIES
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._controlword = obj.CW_DISABLE_VOLTAGE
        self._setpoint_a = 0.0
        self._deadline: float | None = None  # monotonic s after which 0 A applies
        self._sent_permille = 0
        self._rpdo_lock = threading.Lock()  # one writer of RPDO1 at a time: the last wins
        self._rpdo_content: tuple[int, int] | None = None  # (controlword, per mille) in RPDO1
        self._cyclic = False  # the SYNC and RPDO1 tasks run
        self._sent_at_once_in = -1  # the TPDO1 count when a change last went out at once
        self._heartbeat: PeriodicMessageTask | None = None
        self._deadline_changed = threading.Condition(self._lock)
        self._raw: dict[str, int] = {}
        self._stamp_ns = 0
        self._rx_monotonic = 0.0
        self._tpdo1_count = 0
        self._emcy_code: int | None = None
        self._stop = threading.Event()
        self._deadline_thread: threading.Thread | None = None
        self._started = False
        self.send_errors = 0
        self.last_error: str | None = None
        # Filled from the drive in start().
        self.rated_torque_nm = 0.0
        self.torque_constant_nm_per_a = 0.0
        self.nominal_current_a = 0.0
        self.current_limit_a = self.config.max_current_a
        self._emcy_callbacks: list[Callable[[int], None]] = []
        #: the current [A] the drive held when this master took it over (None:
        #: it was not enabled, the start-up sequence ran)
        self.took_over_current_a: float | None = None

    # --- start-up ----------------------------------------------------------------------
    def start(self, enable: bool = True) -> None:
        """Configure the drive and start SYNC; with ``enable``, bring it to operation
        enabled (on failure the master is closed again: 0 A, disabled).

        Raises DeviceTimeoutError (no SDO answer), DeviceFaultError (fault that
        does not clear) or DeviceError (anything else the drive refuses)."""
        bus = self._network.bus
        if isinstance(bus, RemoteBus):  # its periodic tasks would outlive us (module docstring)
            bus._send_periodic_internal = functools.partial(  # python-can's default
                can.BusABC._send_periodic_internal, bus)
        self._network.add_node(self.node)
        self.node.emcy.add_callback(self._on_emcy)
        self.node.tpdo[1].add_callback(self._on_tpdo1)
        self.node.tpdo[2].add_callback(self._on_tpdo2)
        self._stop.clear()
        self._deadline_thread = threading.Thread(target=self._expire_setpoints,
                                                 name="epos4-setpoint-deadline", daemon=True)
        self._deadline_thread.start()
        try:
            self._start_heartbeat()  # heartbeat only until the PDOs are set up
            taken_permille = self._set_up_drive()
            with self._lock:
                if taken_permille is not None:
                    # The first RPDO carries what the drive already does: no step.
                    self._controlword = obj.CW_ENABLE_OPERATION
                    self._setpoint_a = self._current_for_permille(taken_permille)
            self._start_cyclic()
        except DeviceError:
            self._stop_periodic()
            self._detach()
            raise
        self._started = True
        if taken_permille is not None:
            self._confirm_take_over(taken_permille)
            return
        if not enable:
            return
        try:
            self.enable()
        except DeviceError:
            self.close()
            raise

    def _current_for_permille(self, permille: int) -> float:
        """The current [A] whose ``permille_for`` is ``permille`` (the inverse scaling)."""
        return permille * self.rated_torque_nm / (1000.0 * self.torque_constant_nm_per_a)

    def _confirm_take_over(self, permille: int) -> None:
        """After a take-over: a statusword from our own SYNC must still say
        operation enabled; else the ordinary ``enable()`` (at 0 A) follows."""
        with self._lock:
            seen = self._tpdo1_count
        deadline = time.monotonic() + self.config.state_timeout_s
        fb = self.feedback
        if self._wait(lambda: self._tpdo1_count > seen, deadline):
            fb = self.feedback
        if fb.state == obj.State.OPERATION_ENABLED and fb.mode == obj.Mode.CYCLIC_SYNC_TORQUE:
            self.took_over_current_a = self._current_for_permille(permille)
            logger.info("EPOS4 node %d taken over enabled at %.3f A (target torque %d per "
                        "mille, actual %.3f A): no start-up sequence", self.config.node_id,
                        self.took_over_current_a, permille, fb.current_a)
            return
        logger.warning("EPOS4 node %d left operation enabled during the take-over (%s): "
                       "enabling at 0 A", self.config.node_id, fb.state)
        try:
            self.enable()
        except DeviceError:
            self.close()
            raise

    def _set_up_drive(self) -> int | None:
        """Steps 1 to 4 of the module docstring, then NMT operational.

        Returns the target torque [per mille] of a drive found enabled in CST
        (to be taken over), else None."""
        try:
            try:
                self._check_device()
            except SdoCommunicationError:
                # NMT stopped answers no SDO: pre-operational, and ask again.
                self.node.nmt.state = "PRE-OPERATIONAL"
                self._check_device()
            sdo = self.node.sdo
            state = obj.state_of_statusword(int(sdo[obj.STATUSWORD].raw))
            mode = int(sdo[obj.MODES_OF_OPERATION_DISPLAY].raw)
            taken: int | None = None
            if state == obj.State.OPERATION_ENABLED and mode == obj.Mode.CYCLIC_SYNC_TORQUE:
                taken = int(sdo[obj.TARGET_TORQUE].raw)
                logger.info("EPOS4 node %d is enabled in CST at target torque %d per mille: "
                            "taking it over", self.config.node_id, taken)
            else:
                if state == obj.State.FAULT:
                    code = int(sdo[obj.ERROR_CODE].raw)
                    if code in obj.COMM_RESET_FAULTS:
                        self._reset_communication(code)
                self.node.nmt.state = "PRE-OPERATIONAL"
            self._read_motor_data()
            self._configure(taken)
            self.node.nmt.state = "OPERATIONAL"
            return taken
        except SdoCommunicationError as err:
            raise DeviceTimeoutError(
                f"EPOS4 node {self.config.node_id} did not answer by SDO ({err}); check the "
                "power, --node-id, --can-interface/--can-channel and the bitrate") from err
        except SdoAbortedError as err:
            raise DeviceError(f"EPOS4 node {self.config.node_id} refused the set-up: {err}"
                              ) from err
        except can.CanError as err:
            raise DeviceError(f"CAN error during the EPOS4 set-up: {err}") from err

    def _reset_communication(self, code: int) -> None:
        """NMT reset communication, the first half of the recovery of ``code``;
        waits for the boot-up message (raises DeviceTimeoutError without one)."""
        booted = threading.Event()

        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if data and data[0] == 0:
                booted.set()

        cob_id = 0x700 + self.config.node_id
        logger.info("EPOS4 node %d in fault 0x%04X: NMT reset communication first",
                    self.config.node_id, code)
        self._network.subscribe(cob_id, on_heartbeat)
        try:
            self.node.nmt.send_command(0x82)
            if not booted.wait(self.config.state_timeout_s):
                raise DeviceTimeoutError(f"EPOS4 node {self.config.node_id}: no boot-up "
                                         "after NMT reset communication")
        finally:
            self._network.unsubscribe(cob_id, on_heartbeat)

    def _check_device(self) -> None:
        device_type = self.node.sdo[obj.DEVICE_TYPE].raw
        if device_type & 0xFFFF != 402:
            raise DeviceError(f"node {self.config.node_id} is not a CiA 402 drive "
                              f"(device type 0x{device_type:08X})")

    def _read_motor_data(self) -> None:
        sdo = self.node.sdo
        motor = sdo[obj.MOTOR_DATA]
        self.nominal_current_a = motor[obj.MOTOR_NOMINAL_CURRENT_SUB].raw / 1000.0
        limit_a = motor[obj.MOTOR_OUTPUT_CURRENT_LIMIT_SUB].raw / 1000.0
        drive_kt = motor[obj.MOTOR_TORQUE_CONSTANT_SUB].raw / 1e6
        rated_raw = sdo[obj.MOTOR_RATED_TORQUE].raw
        kt = self.config.torque_constant_nm_per_a or drive_kt
        if kt <= 0:
            raise DeviceError("the drive's torque constant 0x3001:05 is 0; give "
                              "--torque-constant-nm-per-a")
        if drive_kt > 0 and abs(kt - drive_kt) > 0.01 * drive_kt:
            logger.warning("torque constant %.6f Nm/A differs from the drive's 0x3001:05 "
                           "%.6f Nm/A; the current will scale by %.3f", kt, drive_kt,
                           drive_kt / kt)
        rated_nm, unit = rated_torque_nm(rated_raw, self.nominal_current_a * drive_kt)
        logger.info("0x6076 motor rated torque %d read as %s (nominal current x torque "
                    "constant %.6f Nm)", rated_raw, unit, self.nominal_current_a * drive_kt)
        self.rated_torque_nm = rated_nm
        self.torque_constant_nm_per_a = kt
        self.current_limit_a = min(self.config.max_current_a, limit_a) if limit_a > 0 \
            else self.config.max_current_a
        if limit_a > 0 and self.config.max_current_a > limit_a:
            logger.warning("--max-current-a %.3f A above the drive's output current limit "
                           "%.3f A; clamping to the latter", self.config.max_current_a, limit_a)
        logger.info("EPOS4 node %d: rated torque %.4f Nm, kt %.5f Nm/A, nominal %.3f A, "
                    "limit %.3f A", self.config.node_id, rated_nm, kt,
                    self.nominal_current_a, self.current_limit_a)

    def _configure(self, taken_permille: int | None) -> None:
        """Step 3 and 4; ``taken_permille``: the target torque of a drive taken
        over (written back unchanged; its PDOs are kept when they match)."""
        node, nid = self.node, self.config.node_id
        node.sdo[obj.TARGET_TORQUE].raw = taken_permille or 0
        node.sdo[obj.MODES_OF_OPERATION].raw = obj.Mode.CYCLIC_SYNC_TORQUE
        node.sdo[obj.COMMUNICATION_CYCLE_PERIOD].raw = round(self.config.period_s * 1e6)
        period_ms = self.config.period_s * 1e3
        if 1 <= period_ms <= 255 and period_ms == round(period_ms):
            ip = node.sdo[obj.INTERPOLATION_TIME_PERIOD]
            ip[obj.INTERPOLATION_TIME_VALUE_SUB].raw = round(period_ms)
            ip[obj.INTERPOLATION_TIME_INDEX_SUB].raw = -3
        else:
            logger.warning("SYNC period %.3f ms is not a whole number of ms: interpolation "
                           "time period 0x60C2 left as it is", period_ms)
        node.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw = self.config.heartbeat_ms
        node.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw = self.config.abort_connection_option
        self._set_watchdog(self.config.watchdog_ms)
        layouts: dict[tuple[str, int], list[tuple[int, int]]] = {
            ("rpdo", 1): [(obj.CONTROLWORD, 0), (obj.TARGET_TORQUE, 0)],
            ("tpdo", 1): [(obj.STATUSWORD, 0), (obj.MODES_OF_OPERATION_DISPLAY, 0),
                          (obj.CURRENT_ACTUAL_VALUES, obj.CURRENT_ACTUAL_AVERAGED_SUB)],
            ("tpdo", 2): [(obj.POSITION_ACTUAL_VALUE, 0), (obj.VELOCITY_ACTUAL_VALUE, 0)],
        }
        if taken_permille is not None and self._pdos_match(layouts):
            logger.info("EPOS4 node %d: PDOs as we map them, kept", nid)
            return
        for kind, maps, base in (("rpdo", node.rpdo, 0x200), ("tpdo", node.tpdo, 0x180)):
            for n in range(1, obj.PDO_COUNT + 1):
                pdo = maps[n]
                pdo.clear()
                pdo.cob_id = base + 0x100 * (n - 1) + nid
                pdo.trans_type = obj.PDO_TRANS_SYNC_EVERY
                layout = layouts.get((kind, n))
                pdo.enabled = layout is not None
                for index, subindex in layout or []:
                    pdo.add_variable(index, subindex)
                pdo.save()

    def _pdos_match(self, layouts: dict[tuple[str, int], list[tuple[int, int]]]) -> bool:
        """Read the drive's PDO set-up into our maps; True if it is ours."""
        node, nid = self.node, self.config.node_id
        for kind, maps, base in (("rpdo", node.rpdo, 0x200), ("tpdo", node.tpdo, 0x180)):
            for n in range(1, obj.PDO_COUNT + 1):
                pdo = maps[n]
                pdo.read()
                layout = layouts.get((kind, n))
                if layout is None:
                    if pdo.enabled:
                        return False
                    continue
                if (not pdo.enabled or pdo.cob_id != base + 0x100 * (n - 1) + nid
                        or pdo.trans_type != obj.PDO_TRANS_SYNC_EVERY
                        or [(v.index, v.subindex) for v in pdo.map] != layout):
                    return False
        return True

    def _set_watchdog(self, time_ms: int) -> None:
        value = (self.config.master_node_id << 16) | time_ms if time_ms else 0
        self.node.sdo[obj.CONSUMER_HEARTBEAT_TIME][1].raw = value

    # --- state machine -----------------------------------------------------------------
    def enable(self) -> None:
        """Bring the drive to operation enabled in CST at 0 A (fault reset if needed).

        Raises DeviceFaultError if the fault does not clear, DeviceTimeoutError if
        the drive does not follow within ``state_timeout_s``.

        Each step's controlword is p402's (``objects.controlword_toward_enabled``);
        the sequence around it is ours, not ``BaseNode402.state = 'OPERATION
        ENABLED'``, because that one (canopen 2.4.1) writes the fault reset 0x0080
        straight after the last word, so when that word had bit 7 set (a reset the
        drive refused) there is no rising edge and the drive stays in fault, and its
        ``reset_from_fault``, which writes 0x0000 first, then waits out its whole
        0.4 s (its own FIXME says so) on every reset; its timeouts are fixed class
        attributes (0.4 s a step, 0.8 s in all) where ours is ``state_timeout_s``;
        and it raises a bare RuntimeError, where ours tells a fault that does not
        clear (DeviceFaultError, with the code, 0x603F read when no EMCY came) from a
        drive that does not follow (DeviceTimeoutError, with state and statusword).
        """
        with self._lock:
            self._setpoint_a = 0.0
            self._deadline = None
        self._update_rpdo()
        deadline = time.monotonic() + self.config.state_timeout_s
        with self._lock:
            seen = self._tpdo1_count
        # A statusword from now on, not one from before (the drive may have rebooted).
        if not self._wait(lambda: self._tpdo1_count > seen, deadline):
            raise DeviceTimeoutError("no statusword TPDO from the drive; is SYNC reaching it?")
        fault_resets = 0
        while True:
            fb = self.feedback
            state = fb.state
            if state == obj.State.OPERATION_ENABLED:
                if fb.mode != obj.Mode.CYCLIC_SYNC_TORQUE:
                    raise DeviceError(f"drive enabled in mode {fb.mode}, not 10 (CST)")
                with self._lock:
                    self._emcy_code = None
                logger.info("EPOS4 node %d: operation enabled, CST", self.config.node_id)
                return
            if time.monotonic() > deadline:
                if state in (obj.State.FAULT, obj.State.FAULT_REACTION_ACTIVE):
                    raise DeviceFaultError(f"the drive stays in fault ({fb.fault}) after "
                                           f"{fault_resets} fault reset(s)")
                raise DeviceTimeoutError(
                    f"the drive did not reach operation enabled within "
                    f"{self.config.state_timeout_s} s (state {state.name if state else '?'}, "
                    f"statusword 0x{fb.statusword:04X})")
            if state == obj.State.FAULT:
                self._learn_error_code()
                logger.info("EPOS4 node %d in fault %s: fault reset", self.config.node_id,
                            fb.fault)
                fault_resets += 1
                # Rising edge of bit 7: one cycle at 0, then the reset.
                self._command(obj.CW_DISABLE_VOLTAGE)
                self._command(obj.CW_FAULT_RESET)
            elif state == obj.State.FAULT_REACTION_ACTIVE:
                self._wait_cycles(1)  # goes to fault by itself
            elif state is None:  # a statusword of no CiA 402 state
                self._command(obj.CW_SHUTDOWN)
            else:
                controlword = obj.controlword_toward_enabled(state)
                assert controlword is not None  # only fault, fault reaction and enabled lack one
                self._command(controlword)

    def _learn_error_code(self) -> None:
        """Read 0x603F when the drive is in fault and no EMCY told us why (it
        faulted before we listened)."""
        with self._lock:
            known = self._emcy_code is not None
        if known:
            return
        try:
            code = self.read_error_code()
        except (SdoCommunicationError, SdoAbortedError) as err:
            logger.warning("cannot read the error code 0x603F: %s", err)
            return
        with self._lock:
            if self._emcy_code is None and code:
                self._emcy_code = code

    def _command(self, controlword: int) -> None:
        """Send ``controlword`` and wait until a statusword sampled after it arrived."""
        with self._lock:
            self._controlword = controlword
        self._update_rpdo()
        self._wait_cycles(2)

    def _wait_cycles(self, n: int) -> None:
        with self._lock:
            target = self._tpdo1_count + n
        self._wait(lambda: self._tpdo1_count >= target,
                   time.monotonic() + n * self.config.period_s + self.config.feedback_timeout_s)

    def _wait(self, predicate: Callable[[], bool], deadline: float) -> bool:
        with self._changed:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
            return True

    def wait_for(self, predicate: Callable[[DriveFeedback], bool], timeout_s: float) -> bool:
        """Wait until ``predicate(feedback)`` holds; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate(self.feedback):
                return True
            with self._lock:
                count = self._tpdo1_count
            if not self._wait(lambda n=count: self._tpdo1_count > n, deadline):  # type: ignore[misc]  # mypy infers no lambda with a default (it binds this pass's count)
                return predicate(self.feedback)

    def quick_stop(self) -> None:
        """Quick stop: 0 A and controlword quick stop; does not wait."""
        with self._lock:
            self._setpoint_a = 0.0
            self._deadline = None
            self._controlword = obj.CW_QUICK_STOP
        self._update_rpdo()
        logger.warning("EPOS4 node %d: quick stop", self.config.node_id)

    def disable(self, timeout_s: float | None = None) -> None:
        """0 A and disable voltage (switch on disabled); waits for the drive.

        Raises DeviceTimeoutError if the drive does not confirm.
        """
        with self._lock:
            self._setpoint_a = 0.0
            self._deadline = None
            self._controlword = obj.CW_DISABLE_VOLTAGE
        self._update_rpdo()
        timeout_s = self.config.state_timeout_s if timeout_s is None else timeout_s
        ok = self.wait_for(lambda fb: fb.state in (obj.State.SWITCH_ON_DISABLED,
                                                   obj.State.FAULT) and not fb.stale, timeout_s)
        if not ok:
            raise DeviceTimeoutError("the drive did not confirm switch on disabled")
        logger.info("EPOS4 node %d: 0 A, switch on disabled", self.config.node_id)

    def fault_reset(self) -> None:
        """Clear a fault (or quick stop) and re-enable at 0 A; raises like ``enable``.

        When the drive has gone silent (it rebooted and lost its PDO set-up, or
        was power-cycled) the whole set-up is done again first."""
        with self._lock:
            self._setpoint_a = 0.0
            self._deadline = None
            self._controlword = obj.CW_DISABLE_VOLTAGE
        self._update_rpdo()
        fb = self.feedback
        if fb.stale or fb.fault_code in obj.COMM_RESET_FAULTS:
            logger.info("EPOS4 node %d silent or in a communication fault: setting it up "
                        "again", self.config.node_id)
            self._stop_cyclic()  # the PDO maps are rebuilt
            try:
                self._set_up_drive()
            finally:
                self._start_cyclic()
        self.enable()

    # --- set-points --------------------------------------------------------------------
    def set_current(self, current_a: float, valid_for_s: float | None = None) -> None:
        """Set the motor current [A], clamped to the current limit.

        ``valid_for_s``: after this long without a new set-point the master sends
        0 A (None: keep this set-point until the next). NaN counts as 0 A.
        """
        if not math.isfinite(current_a):
            current_a = 0.0
        limit = self.current_limit_a
        with self._lock:
            self._setpoint_a = max(-limit, min(limit, current_a))
            previous = self._deadline
            self._deadline = None if valid_for_s is None else time.monotonic() + valid_for_s
            if self._deadline is not None and (previous is None or self._deadline < previous):
                self._deadline_changed.notify()  # sooner than the watch sleeps until
        self._update_rpdo()

    def permille_for(self, current_a: float) -> int:
        """Target torque 0x6071 [per mille of the rated torque] for ``current_a``."""
        permille = round(1000.0 * current_a * self.torque_constant_nm_per_a
                         / self.rated_torque_nm)
        return max(-INT16_MAX, min(INT16_MAX, permille))

    @property
    def commanded_current_a(self) -> float:
        """The current the master sends now [A] (after clamp and validity)."""
        with self._lock:
            return self._effective_setpoint(time.monotonic())

    def _effective_setpoint(self, now: float) -> float:
        if self._deadline is not None and now > self._deadline:
            return 0.0
        return self._setpoint_a

    # --- cyclic traffic ----------------------------------------------------------------
    def _start_heartbeat(self) -> None:
        """Our heartbeat (NMT state operational) every ``heartbeat_ms`` (0: none)."""
        if self.config.heartbeat_ms <= 0 or self._heartbeat is not None:
            return
        try:
            self._heartbeat = self._network.send_periodic(
                0x700 + self.config.master_node_id, bytes([NMT_OPERATIONAL]),
                self.config.heartbeat_ms / 1000.0)
        except can.CanError as err:
            raise DeviceError(f"cannot start the master's heartbeat: {err}") from err
        self._keep_sending(self._heartbeat)

    def _start_cyclic(self) -> None:
        """RPDO1 then SYNC, each a periodic task of ``period_s`` (step 5)."""
        if self._cyclic:
            return
        period_s = self.config.period_s
        rpdo = self.node.rpdo[1]
        failed: can.CanError | None = None
        with self._rpdo_lock:
            self._rpdo_content = None
            self._fill_rpdo()
            try:
                rpdo.start(period_s)
                self._keep_sending(rpdo._task)  # canopen keeps the task private
                # The task's frame shares its bytearray with the PDO until the first
                # update, which gives it a copy: from then on a write to the PDO's
                # variables never reaches a frame half done.
                rpdo.update()
                self._network.sync.start(period_s)
                self._keep_sending(self._network.sync._task)  # the same
            except can.CanError as err:
                failed = err
            self._cyclic = True  # what started must be stopped
        if failed is not None:
            self._stop_cyclic()
            raise DeviceError(f"cannot start SYNC and RPDO1: {failed}") from failed

    def _stop_cyclic(self) -> None:
        """Stop SYNC and RPDO1 (once)."""
        with self._rpdo_lock:
            if not self._cyclic:
                return
            self._cyclic = False
            for stop in (self._network.sync.stop, self.node.rpdo[1].stop):
                try:
                    stop()
                except can.CanError as err:
                    self._count_send_error(err)

    def _stop_periodic(self) -> None:
        """Stop everything periodic of this master: SYNC, RPDO1, heartbeat, the deadline watch."""
        self._stop_cyclic()
        if self._heartbeat is not None:
            try:
                self._heartbeat.stop()
            except can.CanError as err:
                self._count_send_error(err)
            self._heartbeat = None
        self._stop.set()
        with self._deadline_changed:
            self._deadline_changed.notify()
        if self._deadline_thread is not None:
            self._deadline_thread.join(timeout=2.0)
            self._deadline_thread = None

    def _keep_sending(self, periodic: PeriodicMessageTask | None) -> None:
        """Make python-can's thread task under ``periodic`` outlive a failing bus
        (see the module docstring); the kernel's needs nothing."""
        task = getattr(periodic, "_task", None)
        if isinstance(task, ThreadBasedCyclicSendTask):
            task.on_error = self._on_send_error
            logging.getLogger("can.bcm").addFilter(_SEND_ERROR_LOG_FILTER)

    def _on_send_error(self, err: Exception) -> bool:
        """python-can's ``on_error`` of our tasks: count, and go on sending (True)."""
        # Without SYNC and our heartbeat the drive's watchdog takes it to 0 A; we
        # keep trying in case the bus comes back.
        self._count_send_error(err)
        return not self._stop.is_set()

    def _count_send_error(self, err: Exception) -> None:
        self.send_errors += 1
        self.last_error = f"CAN send failed: {type(err).__name__}: {err}"
        if self.send_errors in (1, 10) or self.send_errors % 1000 == 0:
            logger.warning("EPOS4 cyclic traffic (%d errors): %s", self.send_errors,
                           self.last_error)

    def _fill_rpdo(self) -> bool:
        """Write the controlword and the target torque into RPDO1's variables (each
        write calls ``pdo.update()``: a running task sends them from its next frame);
        False when they are already there. Call with ``_rpdo_lock`` held."""
        with self._lock:
            controlword = self._controlword
            current_a = self._effective_setpoint(time.monotonic()) \
                if controlword == obj.CW_ENABLE_OPERATION else 0.0
        permille = self.permille_for(current_a)
        held = self._rpdo_content
        if held == (controlword, permille):
            return False
        rpdo = self.node.rpdo[1]
        # The target torque first: a frame sent between the two writes then carries
        # the new torque with the old controlword, which is safe both ways (a
        # controlword other than enable operation always comes with 0 here). A value
        # the PDO already holds is not written again (each write encodes it and updates
        # the running task: at 500 set-points a second, the controlword's was half of
        # set_current's CPU).
        if held is None or held[1] != permille:
            rpdo[obj.TARGET_TORQUE].raw = permille
        if held is None or held[0] != controlword:
            rpdo[obj.CONTROLWORD].raw = controlword
        self._rpdo_content = (controlword, permille)
        self._sent_permille = permille
        return True

    def _update_rpdo(self) -> None:
        """Hand a changed controlword or set-point to the running RPDO1 task, and
        send it at once as well, at most once a SYNC period (counted by TPDO1)."""
        with self._rpdo_lock:
            if not self._cyclic:  # not yet started (no motor data), or being set up again
                return
            try:
                if not self._fill_rpdo():
                    return
                with self._lock:
                    period = self._tpdo1_count
                if period != self._sent_at_once_in:
                    # The periodic RPDO1 and SYNC are two tasks started together: where
                    # scheduling swaps them, a change would wait a SYNC more.
                    self.node.rpdo[1].transmit()
                    self._sent_at_once_in = period
            except Exception as err:  # noqa: BLE001 -- python-can-remote raises its own types
                self._rpdo_content = None  # written again with the next change
                self._count_send_error(err)

    def _expire_setpoints(self) -> None:
        """The deadline watch: 0 A into RPDO1 when a set-point's ``valid_for_s`` ran out."""
        while True:
            with self._deadline_changed:
                while not self._stop.is_set():
                    deadline = self._deadline
                    if deadline is None:
                        self._deadline_changed.wait()
                        continue
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        self._setpoint_a = 0.0
                        self._deadline = None
                        break
                    self._deadline_changed.wait(remaining)
                else:
                    return
            logger.debug("EPOS4 node %d: set-point expired, 0 A", self.config.node_id)
            self._update_rpdo()

    @property
    def sent_permille(self) -> int:
        """The target torque in RPDO1 now [per mille]."""
        return self._sent_permille

    # --- feedback ----------------------------------------------------------------------
    def _on_tpdo1(self, pdo: PdoMap) -> None:
        values = {
            "statusword": int(pdo[obj.STATUSWORD].raw),
            "mode": int(pdo[obj.MODES_OF_OPERATION_DISPLAY].raw),
            "current_ma": int(pdo[f"0x{obj.CURRENT_ACTUAL_VALUES:04X}"].raw),
        }
        with self._changed:
            self._raw.update(values)
            self._stamp_ns = time.time_ns()
            self._rx_monotonic = time.monotonic()
            self._tpdo1_count += 1
            self._changed.notify_all()

    def _on_tpdo2(self, pdo: PdoMap) -> None:
        values = {
            "position": int(pdo[obj.POSITION_ACTUAL_VALUE].raw),
            "velocity": int(pdo[obj.VELOCITY_ACTUAL_VALUE].raw),
        }
        with self._lock:
            self._raw.update(values)

    def _on_emcy(self, error: EmcyError) -> None:
        logger.warning("EPOS4 node %d EMCY 0x%04X (register 0x%02X)", self.config.node_id,
                       error.code, error.register)
        with self._changed:
            self._emcy_code = error.code if error.code else None
            self._changed.notify_all()
        for callback in list(self._emcy_callbacks):
            callback(error.code)

    def add_emcy_callback(self, callback: Callable[[int], None]) -> None:
        """Call ``callback(code)`` on every EMCY (from the CAN thread)."""
        self._emcy_callbacks.append(callback)

    @property
    def feedback(self) -> DriveFeedback:
        """The latest drive state in SI units (thread-safe snapshot)."""
        c = self.config
        with self._lock:
            raw = dict(self._raw)
            stamp_ns = self._stamp_ns
            age = time.monotonic() - self._rx_monotonic
            emcy = self._emcy_code
        if not raw:
            return DriveFeedback()
        statusword = raw["statusword"]
        state = obj.state_of_statusword(statusword)
        metres_per_count = 2 * math.pi * c.pinion_radius_m / (c.counts_per_rev * c.gear_ratio)
        metres_per_s_per_rpm = 2 * math.pi * c.pinion_radius_m / (60.0 * c.gear_ratio)
        faulted = bool(statusword & obj.Sw.FAULT)
        return DriveFeedback(
            stamp_ns=stamp_ns,
            statusword=statusword,
            state=state,
            mode=raw["mode"],
            current_a=raw["current_ma"] / 1000.0,
            position_m=raw.get("position", 0) * metres_per_count,
            velocity_m_s=raw.get("velocity", 0) * metres_per_s_per_rpm,
            fault_code=(emcy if emcy is not None else 0) if faulted else None,
            stale=age > c.feedback_timeout_s,
        )

    def read_error_code(self) -> int:
        """The drive's error code 0x603F, by SDO."""
        return int(self.node.sdo[obj.ERROR_CODE].raw)

    # --- shutdown ----------------------------------------------------------------------
    def close(self, hold: bool = False) -> None:
        """Stop the master. Unless ``hold``, first 0 A and switch on disabled.

        With ``hold`` the last set-point stays on the drive (no more SYNC/RPDO,
        no heartbeat).
        Never raises; a failure to disable is logged at ERROR.
        """
        if self._started and hold:
            try:  # we stop our heartbeat: the drive must not fault on it
                self._set_watchdog(0)
            except (SdoCommunicationError, SdoAbortedError, can.CanError) as err:
                logger.error("EPOS4 node %d: could not switch the watchdog off, the drive "
                             "will fault when our heartbeat stops: %s", self.config.node_id, err)
        if self._started and not hold:
            try:
                self.disable()
            except DeviceError as err:
                logger.error("EPOS4 node %d: could not confirm the disable: %s",
                             self.config.node_id, err)
        self._stop_periodic()
        if self._started and not hold:
            try:  # belt and braces: the controlword once more by SDO; watchdog off
                self.node.sdo[obj.CONTROLWORD].raw = obj.CW_DISABLE_VOLTAGE
                self._set_watchdog(0)
            except (SdoCommunicationError, SdoAbortedError, can.CanError) as err:
                logger.error("EPOS4 node %d: SDO disable failed: %s", self.config.node_id, err)
        self._started = False
        self._detach()

    def _detach(self) -> None:
        if self.config.node_id in self._network.nodes:
            for pdo in list(self.node.tpdo.values()) + list(self.node.rpdo.values()):
                if pdo.on_message in self._network.subscribers.get(pdo.cob_id, []):
                    self._network.unsubscribe(pdo.cob_id, pdo.on_message)
            del self._network[self.config.node_id]
