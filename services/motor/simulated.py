"""A simulated Maxon EPOS4: a CiA 402 drive on a real CAN bus.

``SimulatedEpos4`` is a ``canopen.LocalNode`` with the objects of ``epos4.eds``
(loaded by ``od.py``, the same file as the master's) and the behaviour a master sees
on the bus:

- NMT: boot-up message, pre-operational, operational, stop, reset node and
  reset communication; heartbeat from 0x1017;
- SDO server for every object; writes to the PDO parameters (0x1400.., 0x1600..,
  0x1800.., 0x1A00..) reconfigure the PDOs at once;
- RPDOs of transmission type 0..240 take effect on the next SYNC, 254/255 at once;
  TPDOs of type 1..240 go out on every n-th SYNC, type 0 on SYNC when changed,
  254/255 when a mapped value changed (checked on each event and SYNC; the
  event timer is not simulated);
- the CiA 402 power state machine (not ready to switch on -> switch on disabled ->
  ready to switch on -> switched on -> operation enabled; quick stop active;
  fault reaction active -> fault; fault reset on a rising edge of controlword
  bit 7), with the quick stop option code 0x605A;
- cyclic synchronous torque (mode 10): target torque 0x6071 in per mille of the
  rated torque 0x6076, limited by 0x6072 and the output current limit 0x3001:02,
  through a first-order current loop (time constant ``current_time_constant_s``)
  evaluated exactly at any instant, so it needs no thread;
- heartbeat consumer 0x1016:01 (producer id << 16 | ms): once the producer's
  heartbeat was seen, its loss is a CAN heartbeat error (EMCY 0x8130) whose
  reaction is the abort connection option code 0x6007, as in the EPOS4
  Firmware Specification's error table: 0 no action (operation enabled at the
  last target torque: a held object stays held), 1 fault (0 A; the fault reset
  is refused until an NMT reset communication, the manual's recovery for
  0x8130), 2 disable voltage (switch on disabled, 0 A at once), 3 quick stop
  (quick stop active, then as 0x605A says); values outside 0..3 are refused
  (SDO abort 0x06090030);
- EMCY on an injected fault (``inject_fault``) and on its reset.

The simulated rig reads ``actual_current_a`` and feeds ``position_counts`` /
``velocity_rpm`` (or ``set_shaft_motion``); all of these are thread-safe.

Run standalone (a drive on a loopback bus server)::

    python -m services.motor.simulated --can-interface remote --can-channel ws://127.0.0.1:PORT/
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from types import FrameType
from typing import Any

import can
import canopen
from canopen.objectdictionary import ODVariable

from common.canbus import add_can_args, open_bus
from common.children import StopRequest
from common.settings import Flag, add_args, from_args, nested
from services.motor import objects as obj
from services.motor.od import build_object_dictionary

logger = logging.getLogger(__name__)

NMT_RESET_NODE = 129
NMT_RESET_COMMUNICATION = 130
SDO_ABORT_VALUE_RANGE = 0x06090030  # CiA 301: value range of parameter exceeded
NMT_STATE_CODES = {"INITIALISING": 0, "STOPPED": 4, "OPERATIONAL": 5, "PRE-OPERATIONAL": 127}


def _od_var(od: canopen.ObjectDictionary, index: int, subindex: int) -> ODVariable:
    item = od[index]
    if isinstance(item, ODVariable):
        return item
    var = item[subindex]
    assert isinstance(var, ODVariable)
    return var


_POWER_UP_OD = build_object_dictionary(1)


def _power_up_value(index: int, subindex: int) -> int:
    """The power-up value (``DefaultValue``) of an object in epos4.eds."""
    default = _od_var(_POWER_UP_OD, index, subindex).default
    if not isinstance(default, int):
        raise ValueError(f"epos4.eds: 0x{index:04X}:{subindex:02X} has no integer DefaultValue")
    return default


@dataclass(frozen=True)
class SimulatedDriveConfig:
    """Settings of the simulated drive.

    ``current_time_constant_s``: first-order time constant of the current loop
    (a real EPOS4 current loop settles in well under a millisecond; the default
    1 ms is slower so that tests through Python see the dynamics).
    ``counts_per_rev``: encoder increments per motor revolution, used only by
    ``set_shaft_motion``. ``nominal_current_a``, ``output_current_limit_a`` and
    ``torque_constant_nm_per_a`` are the power-up values of 0x3001 (and 0x6076);
    their defaults are epos4.eds's (a maxon EC 45 flat-like motor: 3.21 A nominal,
    36.9 mNm/A).
    """

    node_id: int = 1
    current_time_constant_s: float = 0.001
    counts_per_rev: int = 4096
    nominal_current_a: float = _power_up_value(
        obj.MOTOR_DATA, obj.MOTOR_NOMINAL_CURRENT_SUB) / 1000.0
    output_current_limit_a: float = _power_up_value(
        obj.MOTOR_DATA, obj.MOTOR_OUTPUT_CURRENT_LIMIT_SUB) / 1000.0
    torque_constant_nm_per_a: float = _power_up_value(
        obj.MOTOR_DATA, obj.MOTOR_TORQUE_CONSTANT_SUB) / 1e6
    #: the unit of 0x6076, Nm: 1e-6 (uNm) or 1e-3 (mNm, CiA 402's), for the master's
    #: check of which one a drive uses
    rated_torque_unit_nm: float = 1e-6

    def __post_init__(self) -> None:
        if self.rated_torque_unit_nm not in (1e-6, 1e-3):
            raise ValueError(f"rated_torque_unit_nm {self.rated_torque_unit_nm} must be 1e-6 or 1e-3")
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node_id {self.node_id} outside 1..127")
        if not 0 < self.current_time_constant_s <= 1.0:
            raise ValueError(
                f"current_time_constant_s {self.current_time_constant_s} outside (0, 1] s")
        if self.counts_per_rev <= 0:
            raise ValueError(f"counts_per_rev {self.counts_per_rev} must be > 0")
        for name in ("nominal_current_a", "output_current_limit_a", "torque_constant_nm_per_a"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} {getattr(self, name)} must be > 0")


@dataclass
class _PdoConfig:
    cob_id: int
    valid: bool
    trans_type: int
    mapping: list[tuple[int, int, int]]  # (index, subindex, bits)
    sync_count: int = 0
    last_data: bytes | None = None


class SimulatedEpos4:
    """A simulated EPOS4 on ``network`` (a connected ``canopen.Network``).

    ``start()`` boots it (boot-up message, pre-operational); ``stop()`` takes it
    off the bus. Raises ValueError for bad settings.
    """

    def __init__(self, network: canopen.Network, config: SimulatedDriveConfig | None = None,
                 clock: Callable[[], float] = time.monotonic):
        # ``clock`` [s] drives the current loop and the state timers (a simulated
        # rig on a simulated clock may pass its own); the heartbeats stay in real time.
        self._clock = clock
        self.config = config or SimulatedDriveConfig()
        self._network = network
        self._lock = threading.RLock()
        od = build_object_dictionary(self.config.node_id)
        self._vars: dict[tuple[int, int], ODVariable] = {}
        # the value of an object never written, from the dictionary (fixed once built)
        self._unwritten: dict[tuple[int, int], Any] = {}
        self._set_motor_defaults(od)
        self.node = canopen.LocalNode(self.config.node_id, od)
        self.node.add_read_callback(self._on_read)
        # The heartbeat is ours (a thread sending frames), not canopen's NmtSlave's
        # (the bus's send_periodic): the same thread runs the consumer watch of 0x1016,
        # and on python-can-remote a periodic task runs in the server, where it outlives
        # a killed drive process (see master.py's docstring).
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_write)
        self._heartbeat_period_s = 0.0
        self._heartbeat_wake = threading.Event()
        self._heartbeat_thread: threading.Thread | None = None
        self._consumer: tuple[int, float] | None = None  # (producer node id, timeout s)
        self._consumer_seen: float | None = None
        self._tau_s = self.config.current_time_constant_s
        self._state = obj.State.NOT_READY_TO_SWITCH_ON
        self._controlword = 0
        self._error_code = 0
        self._fault_persistent = False
        self._comm_reset_pending = False  # 0x8130 fault: NMT reset communication first
        self.master_losses = 0  # heartbeat consumer timeouts seen
        self._state_since = self._clock()
        # current loop: i(t) = target + (i0 - target) * exp(-(t - t0) / tau)
        self._i0_a = 0.0
        self._t0 = self._clock()
        self._target_a = 0.0
        self._position_counts = 0
        self._velocity_rpm = 0.0
        self._rpdos: dict[int, _PdoConfig] = {}
        self._tpdos: dict[int, _PdoConfig] = {}
        self._pending_rpdo: dict[int, bytes] = {}
        self._subscribed: dict[int, Callable[[int, bytearray, float], None]] = {}
        self._started = False
        self.sync_count = 0
        self.rpdo_count = 0

    def _set_motor_defaults(self, od: canopen.ObjectDictionary) -> None:
        c = self.config
        nominal_ma = round(c.nominal_current_a * 1000)
        kt_unm = round(c.torque_constant_nm_per_a * 1e6)
        _od_var(od, obj.MOTOR_DATA, obj.MOTOR_NOMINAL_CURRENT_SUB).default = nominal_ma
        _od_var(od, obj.MOTOR_DATA, obj.MOTOR_OUTPUT_CURRENT_LIMIT_SUB).default = round(
            c.output_current_limit_a * 1000)
        _od_var(od, obj.MOTOR_DATA, obj.MOTOR_TORQUE_CONSTANT_SUB).default = kt_unm
        _od_var(od, obj.MOTOR_RATED_TORQUE, 0).default = round(
            nominal_ma * kt_unm * 1e-9 / c.rated_torque_unit_nm)

    # --- life cycle --------------------------------------------------------------------
    def start(self) -> None:
        """Put the drive on the bus: boot-up message, NMT pre-operational,
        CiA 402 switch on disabled."""
        with self._lock:
            if self._started:
                return
            self._network.add_node(self.node)
            self._network.subscribe(0x000, self._on_nmt)
            self._network.subscribe(self._sync_cob_id(), self._on_sync)
            self._started = True
            self._boot()
        self._heartbeat_thread = threading.Thread(
            target=self._heartbeat, name=f"epos4-sim-{self.config.node_id}-heartbeat",
            daemon=True)
        self._heartbeat_thread.start()

    def stop(self) -> None:
        """Take the drive off the bus (heartbeat stopped, no more replies)."""
        with self._lock:
            if not self._started:
                return
            self._started = False
            self._heartbeat_wake.set()
            if self._consumer is not None:
                self._network.unsubscribe(0x700 + self._consumer[0], self._on_consumer_heartbeat)
                self._consumer = None
            for cob_id in list(self._subscribed):
                self._unsubscribe(cob_id)
            self._network.unsubscribe(0x000, self._on_nmt)
            self._network.unsubscribe(self._sync_cob_id(), self._on_sync)
            self.node.remove_network()
            del self._network.nodes[self.config.node_id]
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(timeout=2.0)
            self._heartbeat_thread = None

    def __enter__(self) -> SimulatedEpos4:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _boot(self) -> None:
        self._reset_application()
        self._reconfigure_pdos()
        self.node.nmt.send_command(NMT_RESET_NODE)  # sends the boot-up message
        self.node.nmt.send_command(0x80)  # pre-operational; starts the heartbeat
        self._set_state(obj.State.SWITCH_ON_DISABLED)  # self-test passed

    def _heartbeat(self) -> None:
        """Housekeeping thread: our heartbeat, and the consumer watch of 0x1016."""
        next_beat = time.monotonic()
        while True:
            with self._lock:
                if not self._started:
                    return
                now = time.monotonic()
                period_s = self._heartbeat_period_s
                if period_s > 0 and now >= next_beat:
                    state = NMT_STATE_CODES.get(self.node.nmt.state, 0)
                    try:
                        self._network.send_message(0x700 + self.config.node_id, bytes([state]))
                    except (can.CanError, RuntimeError) as err:
                        logger.warning("drive %d: heartbeat not sent: %s", self.node.id, err)
                    next_beat = max(next_beat + period_s, now)
                self._check_consumer(now)
                waits = []
                if period_s > 0:
                    waits.append(next_beat - now)
                if self._consumer is not None and self._consumer_seen is not None:
                    waits.append(self._consumer_seen + self._consumer[1] - now)
            self._heartbeat_wake.wait(max(0.0, min(waits)) if waits else None)
            self._heartbeat_wake.clear()

    def _set_heartbeat(self, period_ms: int) -> None:
        self._heartbeat_period_s = period_ms / 1000.0
        self._heartbeat_wake.set()

    def _set_consumer(self, value: int) -> None:
        """0x1016:01 = producer node id << 16 | time in ms (0: off). The watch
        starts with the first heartbeat received (CiA 301)."""
        if self._consumer is not None:
            self._network.unsubscribe(0x700 + self._consumer[0], self._on_consumer_heartbeat)
        producer, time_ms = (value >> 16) & 0x7F, value & 0xFFFF
        self._consumer = (producer, time_ms / 1000.0) if producer and time_ms else None
        self._consumer_seen = None
        if self._consumer is not None and self._started:
            self._network.subscribe(0x700 + producer, self._on_consumer_heartbeat)
        self._heartbeat_wake.set()

    def _on_consumer_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            self._consumer_seen = time.monotonic()
            self._heartbeat_wake.set()

    def _check_consumer(self, now: float) -> None:
        if self._consumer is None or self._consumer_seen is None:
            return
        if now - self._consumer_seen > self._consumer[1]:
            self._consumer_seen = None  # one event per loss; re-armed by the next heartbeat
            self._on_master_lost()

    def _on_master_lost(self) -> None:
        """CAN heartbeat error 0x8130: the reaction of 0x6007 (see the module docstring)."""
        self.master_losses += 1
        option = int(self._raw(obj.ABORT_CONNECTION_OPTION_CODE, 0))
        logger.warning("drive %d: heartbeat of node %d lost; abort connection option %d",
                       self.node.id, self._consumer[0] if self._consumer else 0, option)
        s, o = obj.State, obj.AbortConnectionOption
        state = self._state
        if state in (s.FAULT, s.FAULT_REACTION_ACTIVE):
            return
        if option == o.FAULT:
            self._comm_reset_pending = True
            self._enter_fault(obj.EMCY_CAN_HEARTBEAT)
            return
        # Not a fault: the error is signalled (EMCY), the state follows the option.
        if self._started:
            self.node.emcy.send(obj.EMCY_CAN_HEARTBEAT,
                                obj.error_register_for(obj.EMCY_CAN_HEARTBEAT))
        if option == o.DISABLE_VOLTAGE and state in (
                s.READY_TO_SWITCH_ON, s.SWITCHED_ON, s.OPERATION_ENABLED, s.QUICK_STOP_ACTIVE):
            self._set_state(s.SWITCH_ON_DISABLED)
        elif option == o.QUICK_STOP:
            if state == s.OPERATION_ENABLED:
                self._set_state(s.QUICK_STOP_ACTIVE if self._quick_stop_option() != 0
                                else s.SWITCH_ON_DISABLED)
            elif state in (s.READY_TO_SWITCH_ON, s.SWITCHED_ON):
                self._set_state(s.SWITCH_ON_DISABLED)
        # NO_ACTION: operation enabled at the last target torque, until a master
        # comes back (its heartbeat re-arms the watch) or the drive is powered off.

    def _reset_application(self) -> None:
        self.node.data_store.clear()
        self._set_heartbeat(0)
        self._set_consumer(0)
        self._state = obj.State.NOT_READY_TO_SWITCH_ON
        self._controlword = 0
        self._error_code = 0
        self._fault_persistent = False
        self._comm_reset_pending = False
        self._retarget(0.0)

    # --- rig inputs and outputs (thread-safe) -------------------------------------------
    @property
    def actual_current_a(self) -> float:
        """The motor current now [A], from the first-order current loop."""
        with self._lock:
            return self._current_at(self._clock())

    @property
    def target_current_a(self) -> float:
        """The current the loop is converging to [A] (0 unless operation enabled)."""
        with self._lock:
            return self._target_a

    @property
    def state(self) -> obj.State:
        """The CiA 402 state."""
        with self._lock:
            self._advance()
            return self._state

    @property
    def nmt_state(self) -> str:
        """The NMT state, e.g. 'PRE-OPERATIONAL', 'OPERATIONAL'."""
        return self.node.nmt.state

    @property
    def mode(self) -> int:
        """Modes of operation display (0x6061)."""
        with self._lock:
            return self._mode()

    @property
    def position_counts(self) -> int:
        """Position actual value 0x6064 [inc]; the rig sets it."""
        with self._lock:
            return self._position_counts

    @position_counts.setter
    def position_counts(self, counts: int) -> None:
        with self._lock:
            self._position_counts = int(counts)

    @property
    def velocity_rpm(self) -> float:
        """Velocity actual value 0x606C [rpm of the motor shaft]; the rig sets it."""
        with self._lock:
            return self._velocity_rpm

    @velocity_rpm.setter
    def velocity_rpm(self, rpm: float) -> None:
        with self._lock:
            self._velocity_rpm = float(rpm)

    def set_shaft_motion(self, angle_rad: float, velocity_rad_s: float) -> None:
        """Set position and velocity of the motor shaft in SI [rad, rad/s]."""
        counts = round(angle_rad / (2 * math.pi) * self.config.counts_per_rev)
        with self._lock:
            self._position_counts = counts
            self._velocity_rpm = velocity_rad_s * 60.0 / (2 * math.pi)

    def inject_fault(self, code: int = obj.EMCY_OVERCURRENT, persistent: bool = False) -> None:
        """Make the drive fault with EMCY ``code`` (fault reaction, then fault).

        A ``persistent`` fault survives fault resets until ``clear_fault()``.
        """
        with self._lock:
            self._fault_persistent = persistent
            self._enter_fault(code)

    def clear_fault(self) -> None:
        """Remove the cause of a persistent fault (a reset is still needed)."""
        with self._lock:
            self._fault_persistent = False

    # --- state machine -----------------------------------------------------------------
    def _mode(self) -> int:
        raw = self.node.data_store.get(obj.MODES_OF_OPERATION, {}).get(0)
        return struct.unpack("b", raw)[0] if raw else 0

    def _set_state(self, state: obj.State) -> None:
        if state != self._state:
            logger.debug("drive %d: %s -> %s", self.node.id, self._state.name, state.name)
        self._state = state
        self._state_since = self._clock()
        if state not in obj.POWERED_STATES:
            # Power stage off: the winding current dies within microseconds (and
            # stays 0: no target for the loop to converge to).
            self._i0_a = 0.0
            self._t0 = self._state_since
            self._target_a = 0.0
        self._update_target()
        self._send_event_tpdos()

    def _enter_fault(self, code: int) -> None:
        self._error_code = code
        register = obj.error_register_for(code)
        logger.info("drive %d: fault 0x%04X", self.node.id, code)
        if self._started:
            self.node.emcy.send(code, register)
        self._set_state(obj.State.FAULT_REACTION_ACTIVE)

    def _settled(self) -> bool:
        """The fault reaction or quick stop is over: the current has decayed."""
        return self._clock() - self._state_since >= 5 * self._tau_s

    def _advance(self) -> None:
        """Automatic transitions that depend on time (fault reaction, quick stop)."""
        if self._state == obj.State.FAULT_REACTION_ACTIVE and self._settled():
            self._set_state(obj.State.FAULT)
        elif (self._state == obj.State.QUICK_STOP_ACTIVE and self._settled()
              and self._quick_stop_option() in obj.QUICK_STOP_TO_SWITCH_ON_DISABLED):
            self._set_state(obj.State.SWITCH_ON_DISABLED)

    def _quick_stop_option(self) -> int:
        return int(self._raw(obj.QUICK_STOP_OPTION_CODE, 0))

    def _on_controlword(self, cw: int) -> None:
        previous, self._controlword = self._controlword, cw
        self._advance()
        s = obj.State
        state = self._state
        if state == s.FAULT_REACTION_ACTIVE:
            return
        if state == s.FAULT:
            if cw & obj.Cw.FAULT_RESET and not previous & obj.Cw.FAULT_RESET:
                if self._fault_persistent:
                    logger.info("drive %d: fault reset refused, cause persists", self.node.id)
                    return
                if self._comm_reset_pending:
                    logger.info("drive %d: fault reset refused, CAN heartbeat error: NMT "
                                "reset communication first", self.node.id)
                    return
                self._error_code = 0
                if self._started:
                    self.node.emcy.reset()
                self._set_state(s.SWITCH_ON_DISABLED)
            return
        if cw & obj.Cw.FAULT_RESET:
            return  # fault reset outside fault: no command
        command = obj.Command.NONE
        for mask, value, cmd in obj.CONTROLWORD_COMMANDS:
            if cw & mask == value:
                command = cmd
                break
        c = obj.Command
        new = state
        if state == s.SWITCH_ON_DISABLED:
            if command == c.SHUTDOWN:
                new = s.READY_TO_SWITCH_ON
        elif state == s.READY_TO_SWITCH_ON:
            if command == c.SWITCH_ON:
                new = s.SWITCHED_ON
            elif command == c.ENABLE_OPERATION:
                new = s.OPERATION_ENABLED  # transitions 3 and 4 at once
            elif command in (c.DISABLE_VOLTAGE, c.QUICK_STOP):
                new = s.SWITCH_ON_DISABLED
        elif state == s.SWITCHED_ON:
            if command == c.ENABLE_OPERATION:
                new = s.OPERATION_ENABLED
            elif command == c.SHUTDOWN:
                new = s.READY_TO_SWITCH_ON
            elif command in (c.DISABLE_VOLTAGE, c.QUICK_STOP):
                new = s.SWITCH_ON_DISABLED
        elif state == s.OPERATION_ENABLED:
            if command == c.SWITCH_ON:
                new = s.SWITCHED_ON
            elif command == c.SHUTDOWN:
                new = s.READY_TO_SWITCH_ON
            elif command == c.DISABLE_VOLTAGE:
                new = s.SWITCH_ON_DISABLED
            elif command == c.QUICK_STOP:
                new = s.QUICK_STOP_ACTIVE if self._quick_stop_option() != 0 \
                    else s.SWITCH_ON_DISABLED
        elif state == s.QUICK_STOP_ACTIVE:
            if command == c.DISABLE_VOLTAGE:
                new = s.SWITCH_ON_DISABLED
            elif command == c.ENABLE_OPERATION and \
                    self._quick_stop_option() not in obj.QUICK_STOP_TO_SWITCH_ON_DISABLED:
                new = s.OPERATION_ENABLED
        if new != state:
            self._set_state(new)
        else:
            self._update_target()

    # --- current loop ------------------------------------------------------------------
    def _current_at(self, t: float) -> float:
        dt = max(0.0, t - self._t0)
        return self._target_a + (self._i0_a - self._target_a) * math.exp(-dt / self._tau_s)

    def _retarget(self, target_a: float) -> None:
        now = self._clock()
        if target_a == self._target_a:
            return
        self._i0_a = self._current_at(now)
        self._t0 = now
        self._target_a = target_a

    def _update_target(self) -> None:
        target_a = 0.0
        controlword_halt = self._controlword & obj.Cw.HALT
        if (self._state == obj.State.OPERATION_ENABLED
                and self._mode() == obj.Mode.CYCLIC_SYNC_TORQUE and not controlword_halt):
            permille = int(self._raw(obj.TARGET_TORQUE, 0))
            max_permille = int(self._raw(obj.MAX_TORQUE, 0))
            permille = max(-max_permille, min(max_permille, permille))
            rated_unm = self._raw(obj.MOTOR_RATED_TORQUE, 0) * self.config.rated_torque_unit_nm * 1e6
            kt_unm = self._raw(obj.MOTOR_DATA, obj.MOTOR_TORQUE_CONSTANT_SUB) or 1
            limit_a = self._raw(obj.MOTOR_DATA, obj.MOTOR_OUTPUT_CURRENT_LIMIT_SUB) / 1000.0
            target_a = permille / 1000.0 * rated_unm / kt_unm
            target_a = max(-limit_a, min(limit_a, target_a))
        self._retarget(target_a)

    # --- object access -----------------------------------------------------------------
    def _var(self, index: int, subindex: int) -> ODVariable:
        # the dictionary's layout is fixed once the node exists: looked up once
        key = (index, subindex)
        var = self._vars.get(key)
        if var is None:
            var = self._vars[key] = _od_var(self.node.object_dictionary, index, subindex)
        return var

    def _raw(self, index: int, subindex: int, override: tuple[int, int, bytes] | None = None
             ) -> Any:
        """The stored value of an object, ``override`` = (index, subindex, data)
        standing for a write not yet stored. Only for stored objects (no process
        value of :meth:`_live`): what ``LocalNode.get_data`` gives for them, its
        written value, else the EDS's, without its walk through the read callbacks
        (a SYNC period reads a dozen objects)."""
        data: bytes | None
        if override is not None and override[:2] == (index, subindex):
            data = override[2]
        else:
            data = self.node.data_store.get(index, {}).get(subindex)
            if data is None:  # never written: the EDS's ParameterValue or DefaultValue
                key = (index, subindex)
                if key not in self._unwritten:
                    self._unwritten[key] = self._var(index, subindex).decode_raw(
                        self.node.get_data(index, subindex))
                return self._unwritten[key]
        return self._var(index, subindex).decode_raw(data)

    def _read(self, index: int, subindex: int) -> bytes:
        """``LocalNode.get_data`` of any object (``_on_read`` is its one read callback),
        with the variable looked up once."""
        with self._lock:
            live = self._live(index, subindex)
            if live is not None:
                return self._var(index, subindex).encode_raw(live)
            return self.node.get_data(index, subindex)

    def _live(self, index: int, subindex: int) -> int | None:
        """Process values computed on read; None for stored objects."""
        if index == obj.STATUSWORD:
            self._advance()
            word = obj.STATE_BITS[self._state] | obj.Sw.REMOTE
            if self._state == obj.State.OPERATION_ENABLED and \
                    self._mode() == obj.Mode.CYCLIC_SYNC_TORQUE:
                word |= obj.Sw.DRIVE_FOLLOWS_COMMAND | obj.Sw.TARGET_REACHED
            return int(word)
        if index == obj.MODES_OF_OPERATION_DISPLAY:
            return self._mode()
        if index == obj.POSITION_ACTUAL_VALUE:
            return self._position_counts
        if index == obj.VELOCITY_ACTUAL_VALUE:
            return round(self._velocity_rpm)
        if index == obj.CURRENT_ACTUAL_VALUES and subindex in (
                obj.CURRENT_ACTUAL_AVERAGED_SUB, obj.CURRENT_ACTUAL_SUB):
            return round(self._current_at(self._clock()) * 1000)
        if index in (obj.TORQUE_ACTUAL_VALUE, obj.TORQUE_ACTUAL_VALUES):
            now = self._clock()
            nominal_ma = self._raw(obj.MOTOR_DATA, obj.MOTOR_NOMINAL_CURRENT_SUB) or 1
            permille = round(self._current_at(now) * 1000 / nominal_ma * 1000)
            return max(-32768, min(32767, permille))
        if index == obj.ERROR_CODE:
            return self._error_code
        if index == obj.ERROR_REGISTER:
            return obj.error_register_for(self._error_code)
        return None

    def _on_read(self, index: int, subindex: int, od: ODVariable, **_: Any) -> int | None:
        with self._lock:
            return self._live(index, subindex)

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes,
                  **_: Any) -> None:
        # Called before LocalNode stores the data; ``override`` makes the new value
        # visible to what we compute here.
        with self._lock:
            override = (index, subindex, bytes(data))
            if index == obj.CONTROLWORD:
                self._store(index, subindex, data)
                self._on_controlword(int(od.decode_raw(data)))
            elif index in (obj.TARGET_TORQUE, obj.MODES_OF_OPERATION, obj.MAX_TORQUE,
                           obj.MOTOR_RATED_TORQUE, obj.MOTOR_DATA):
                self._store(index, subindex, data)
                self._update_target()
                self._send_event_tpdos()
            elif obj.RPDO_COMM <= index < obj.RPDO_MAP + obj.PDO_COUNT or \
                    obj.TPDO_COMM <= index < obj.TPDO_MAP + obj.PDO_COUNT:
                self._reconfigure_pdos(override)
            elif index == obj.PRODUCER_HEARTBEAT_TIME:
                self._set_heartbeat(int(od.decode_raw(data)))
            elif index == obj.ABORT_CONNECTION_OPTION_CODE:
                value = int(od.decode_raw(data))
                if value not in tuple(obj.AbortConnectionOption):
                    raise canopen.SdoAbortedError(SDO_ABORT_VALUE_RANGE)
            elif index == obj.CONSUMER_HEARTBEAT_TIME and subindex == 1:
                self._set_consumer(int(od.decode_raw(data)))
            elif index == obj.COB_ID_SYNC:
                self._network.unsubscribe(self._sync_cob_id(), self._on_sync)
                self._network.subscribe(int(od.decode_raw(data)) & 0x7FF, self._on_sync)

    def _store(self, index: int, subindex: int, data: bytes) -> None:
        self.node.data_store.setdefault(index, {})[subindex] = bytes(data)

    def _sync_cob_id(self) -> int:
        return int(self._raw(obj.COB_ID_SYNC, 0)) & 0x7FF

    # --- PDOs --------------------------------------------------------------------------
    def _read_pdo(self, comm: int, mapping: int,
                  override: tuple[int, int, bytes] | None) -> _PdoConfig:
        cob = int(self._raw(comm, 1, override))
        trans = int(self._raw(comm, 2, override))
        count = int(self._raw(mapping, 0, override))
        entries = []
        for sub in range(1, min(count, 8) + 1):
            value = int(self._raw(mapping, sub, override))
            entries.append((value >> 16, (value >> 8) & 0xFF, value & 0xFF))
        return _PdoConfig(cob & 0x7FF, not cob & obj.PDO_DISABLED, trans, entries)

    def _reconfigure_pdos(self, override: tuple[int, int, bytes] | None = None) -> None:
        for cob_id in list(self._subscribed):
            self._unsubscribe(cob_id)
        self._rpdos.clear()
        self._tpdos.clear()
        self._pending_rpdo.clear()
        for n in range(obj.PDO_COUNT):
            rpdo = self._read_pdo(obj.RPDO_COMM + n, obj.RPDO_MAP + n, override)
            if rpdo.valid:
                self._rpdos[rpdo.cob_id] = rpdo
                if self._started:
                    self._subscribe(rpdo.cob_id, self._on_rpdo)
            tpdo = self._read_pdo(obj.TPDO_COMM + n, obj.TPDO_MAP + n, override)
            if tpdo.valid:
                self._tpdos[tpdo.cob_id] = tpdo

    def _subscribe(self, cob_id: int, callback: Callable[[int, bytearray, float], None]
                   ) -> None:
        self._network.subscribe(cob_id, callback)
        self._subscribed[cob_id] = callback

    def _unsubscribe(self, cob_id: int) -> None:
        callback = self._subscribed.pop(cob_id)
        self._network.unsubscribe(cob_id, callback)

    def _operational(self) -> bool:
        return self._started and self.node.nmt.state == "OPERATIONAL"

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            rpdo = self._rpdos.get(can_id)
            if rpdo is None or not self._operational():
                return
            self.rpdo_count += 1
            if rpdo.trans_type <= obj.PDO_TRANS_SYNC_MAX:
                self._pending_rpdo[can_id] = bytes(data)
            else:
                self._apply_rpdo(rpdo, bytes(data))

    def _apply_rpdo(self, rpdo: _PdoConfig, data: bytes) -> None:
        needed_bits = sum(bits for _, _, bits in rpdo.mapping)
        if len(data) * 8 < needed_bits:
            logger.warning("drive %d: RPDO 0x%03X too short (%d bytes)", self.node.id,
                           rpdo.cob_id, len(data))
            self.node.emcy.send(obj.EMCY_PDO_LENGTH, obj.error_register_for(obj.EMCY_PDO_LENGTH))
            return
        offset = 0
        # Controlword last, so that it acts on the target values of the same frame.
        writes = []
        for index, subindex, bits in rpdo.mapping:
            chunk = data[offset // 8:(offset + bits) // 8]
            offset += bits
            writes.append((index, subindex, chunk))
        writes.sort(key=lambda w: w[0] == obj.CONTROLWORD)
        for index, subindex, chunk in writes:
            try:
                self.node.set_data(index, subindex, chunk)
            except canopen.SdoAbortedError as err:
                logger.warning("drive %d: RPDO write 0x%04X:%02X refused: %s",
                               self.node.id, index, subindex, err)

    def _pack_tpdo(self, tpdo: _PdoConfig) -> bytes:
        out = b""
        for index, subindex, bits in tpdo.mapping:
            out += self._read(index, subindex)[: bits // 8]
        return out

    def _send_tpdo(self, tpdo: _PdoConfig, data: bytes) -> None:
        tpdo.last_data = data
        self._network.send_message(tpdo.cob_id, data)

    def _send_event_tpdos(self) -> None:
        if not self._operational():
            return
        for tpdo in self._tpdos.values():
            if tpdo.trans_type >= obj.PDO_TRANS_EVENT_VENDOR:
                data = self._pack_tpdo(tpdo)
                if data != tpdo.last_data:
                    self._send_tpdo(tpdo, data)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if not self._operational():
                return
            self.sync_count += 1
            pending, self._pending_rpdo = self._pending_rpdo, {}
            for cob_id, frame in pending.items():
                rpdo = self._rpdos.get(cob_id)
                if rpdo is not None:
                    self._apply_rpdo(rpdo, frame)
            self._advance()
            for tpdo in self._tpdos.values():
                if tpdo.trans_type == obj.PDO_TRANS_SYNC_ACYCLIC:
                    frame = self._pack_tpdo(tpdo)
                    if frame != tpdo.last_data:
                        self._send_tpdo(tpdo, frame)
                elif tpdo.trans_type <= obj.PDO_TRANS_SYNC_MAX:
                    tpdo.sync_count += 1
                    if tpdo.sync_count >= tpdo.trans_type:
                        tpdo.sync_count = 0
                        self._send_tpdo(tpdo, self._pack_tpdo(tpdo))
            self._send_event_tpdos()

    # --- NMT ---------------------------------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # canopen's NmtSlave has already changed its state; we add what a drive does.
        if len(data) < 2:
            return
        command, node_id = data[0], data[1]
        if node_id not in (0, self.node.id):
            return
        with self._lock:
            if command == NMT_RESET_NODE:
                logger.info("drive %d: NMT reset node", self.node.id)
                self._boot()
            elif command == NMT_RESET_COMMUNICATION:
                for index in list(self.node.data_store):
                    if 0x1000 <= index <= 0x1FFF:
                        del self.node.data_store[index]
                self._set_heartbeat(0)
                self._set_consumer(0)
                self._comm_reset_pending = False
                self._reconfigure_pdos()
                self.node.nmt.send_command(NMT_RESET_NODE)
                self.node.nmt.send_command(0x80)
            elif self.node.nmt.state == "OPERATIONAL":
                self._send_event_tpdos()


# --- standalone ------------------------------------------------------------------------
def _open_network(args: argparse.Namespace) -> canopen.Network:
    network = canopen.Network(open_bus(args))
    network.connect()
    return network


@dataclass(frozen=True)
class _StandaloneDrive:
    """The standalone drive's settings: SimulatedDriveConfig's fields, their help here."""

    drive: SimulatedDriveConfig = nested(SimulatedDriveConfig, flags={
        "node_id": Flag("CANopen node id, 1..127"),
        "current_time_constant_s": Flag("first-order time constant of the current loop, ms",
                                        name="current-time-constant-ms", scale=1000.0),
        "counts_per_rev": Flag("encoder increments per motor revolution"),
        "nominal_current_a": Flag("the motor's nominal current (0x3001), A; the output current "
                                  "limit is twice it"),
        "torque_constant_nm_per_a": Flag("the motor's torque constant (0x3001), N*m/A"),
    })


def main(argv: list[str] | None = None) -> int:
    """Run a simulated EPOS4 until SIGINT/SIGTERM; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m services.motor.simulated",
                                     description="A simulated Maxon EPOS4 (CiA 402) on CAN.")
    add_can_args(parser)
    add_args(parser, _StandaloneDrive)
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.log_level.upper() != "DEBUG":
        logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        flags = from_args(_StandaloneDrive, args).drive
        config = replace(flags, output_current_limit_a=2 * flags.nominal_current_a)
    except ValueError as err:
        parser.error(str(err))
    stop = StopRequest()  # set by the signal handler: no lock (see StopRequest)

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    network = _open_network(args)
    drive = SimulatedEpos4(network, config)
    try:
        drive.start()
        logger.info("simulated EPOS4 node %d on %s %s", config.node_id, args.can_interface,
                    args.can_channel)
        while not stop.wait(1.0):
            logger.debug("state %s, current %.3f A", drive.state.name, drive.actual_current_a)
    finally:
        drive.stop()
        network.disconnect()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
