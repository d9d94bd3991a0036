"""The motor service: current set-points in, drive state out, an EPOS4 underneath.

Keys (relative to ``slipgrip/<rig>/``):

- in  ``motor/current_cmd`` (CurrentCommand): the current set-point, clamped to
  ``--max-current-a``;
- in  ``estop`` (Estop): quick stop, latched until a fault reset;
- out ``motor/state`` (MotorState) at ``--rate-hz``;
- queryable ``motor/fault_reset``: clear a drive fault or the estop latch and
  re-enable at 0 A; replies JSON ``{"ok": true, "state": "..."}``.

A command older than ``--command-timeout-ms`` (500 by default: see
``MotorSettings``; by its arrival time) triggers the ``--on-timeout`` policy: ``hold`` keeps the last current (a held object is not
dropped), ``release`` goes to 0 A. With ``release`` the master's cycle thread
enforces the deadline itself, so it holds even when this thread stalls.
``close()`` (SIGINT/SIGTERM) leaves 0 A and the drive disabled unless
``hold_on_exit``. A drive found enabled at start-up (the previous service died
and the drive held the current) is taken over at the current it holds, without
the start-up sequence (``Epos4Master``).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from typing import Literal

from common import keys
from common.errors import ConfigError, DeviceError, DeviceFaultError, MessageError
from common.messages import CurrentCommand, Estop, MotorState
from common.runtime import Runtime
from common.settings import setting
from services.motor.master import Epos4Master

logger = logging.getLogger(__name__)

FAULT_RESET_KEY = "motor/fault_reset"
TimeoutPolicy = Literal["hold", "release"]


@dataclass(frozen=True)
class MotorSettings:
    """Service-level settings; the drive's are in ``MasterConfig``.

    ``command_timeout_s``: age of the last command after which ``on_timeout``
    applies. It detects a controller that stopped, not latency: the controller
    commands once per slip estimate (33 ms at 30 fps) and, under the
    feed-forward law, once per wrench too, and holds its command even on bad
    estimates, so a gap means it (or the estimator before it) is stalled. On a
    loaded 2-core machine a process is descheduled for 100 ms and more (the
    100 ms default tripped 5 times under a flood), so the default is 500 ms,
    15 frames: long enough not to trip on a stall, short enough that with
    ``release`` a dead controller releases within half a second. With ``hold``
    (the default) a trip only logs and holds the last current, which is what the
    gripper needs while the controller restarts.
    ``hold_on_exit``: leave the drive enabled at its last current when the
    service stops (default: 0 A and disabled).
    """

    command_timeout_s: float = setting(
        0.5, "a command older than this triggers --on-timeout, ms (15 frames, not tripped by a "
        "loaded 2-core machine)", name="command-timeout-ms", scale=1000.0)
    on_timeout: TimeoutPolicy = setting("hold", "hold: keep the last current; release: 0 A")
    hold_on_exit: bool = setting(
        False, "on SIGINT/SIGTERM leave the drive enabled at its last current (else: 0 A and "
        "disabled)")

    def __post_init__(self) -> None:
        if not 0.001 <= self.command_timeout_s <= 60.0:
            raise ConfigError(f"command_timeout_s = {self.command_timeout_s!r}: must be in "
                              "[0.001, 60] s (--command-timeout-ms 1..60000)")
        if self.on_timeout not in ("hold", "release"):
            raise ConfigError(f"on_timeout = {self.on_timeout!r}: must be 'hold' or 'release'")


class MotorService:
    """The motor service around an ``Epos4Master`` (not yet started).

    ``attach`` starts the master (raises DeviceError when the drive cannot be
    reached; a drive stuck in fault is reported and the service keeps running
    so that a fault reset can be requested). ``close`` makes the drive safe.
    """

    name = "motor"

    def __init__(self, master: Epos4Master, settings: MotorSettings | None = None):
        self.master = master
        self.settings = settings or MotorSettings()
        self._rt: Runtime | None = None
        self._last_cmd_ns: int | None = None
        self._timed_out = False
        self._estop_reason: str | None = None
        self._last_fault: str | None = None
        self._closed = False
        self.commands = 0
        self.ignored_commands = 0

    # --- life cycle --------------------------------------------------------------------
    def attach(self, rt: Runtime) -> None:
        """Start the drive and register keys and the state timer."""
        self._rt = rt
        self.master.start(enable=False)
        if self.master.took_over_current_a is not None:
            logger.info("motor: took over the enabled drive at %.3f A; holding it until the "
                        "first command", self.master.took_over_current_a)
        else:
            try:
                self.master.enable()
            except DeviceFaultError as err:
                rt.report_error(f"drive not enabled: {err}; query {FAULT_RESET_KEY} to retry")
        self.master.add_emcy_callback(
            lambda code: rt.call_soon(lambda: self._on_emcy(code)))
        rt.subscribe(keys.CURRENT_CMD, CurrentCommand, self._on_command)
        rt.subscribe(keys.ESTOP, Estop, self._on_estop)
        rt.queryable(FAULT_RESET_KEY, self._on_fault_reset)
        rt.every(self.master.config.period_s, self._tick)

    def close(self) -> None:
        """0 A and disabled (unless ``hold_on_exit``); idempotent, never raises."""
        if self._closed:
            return
        self._closed = True
        hold = self.settings.hold_on_exit and self._estop_reason is None
        if hold:
            logger.warning("motor: exiting with the drive enabled at %.3f A (--hold-on-exit)",
                           self.master.commanded_current_a)
        self.master.close(hold=hold)

    # --- inputs ------------------------------------------------------------------------
    def _on_command(self, cmd: CurrentCommand) -> None:
        if not math.isfinite(cmd.current_a):
            raise MessageError("current_a is not finite")
        assert self._rt is not None
        self._last_cmd_ns = self._rt.now_ns()
        if self._estop_reason is not None:
            self.ignored_commands += 1
            return
        self.commands += 1
        if self._timed_out:
            logger.info("motor: commands again after a timeout")
            self._timed_out = False
        valid_for_s = self.settings.command_timeout_s \
            if self.settings.on_timeout == "release" else None
        self.master.set_current(cmd.current_a, valid_for_s=valid_for_s)

    def _on_estop(self, msg: Estop) -> None:
        self.master.quick_stop()
        if self._estop_reason is None:
            logger.warning("motor: ESTOP (%s): quick stop, latched until %s", msg.reason,
                           FAULT_RESET_KEY)
        self._estop_reason = msg.reason or "estop"
        assert self._rt is not None
        self._rt.report_error(f"estop: {self._estop_reason}")

    def _on_emcy(self, code: int) -> None:
        if code and self._rt is not None:
            self._rt.report_error(f"drive EMCY 0x{code:04X}")

    def _on_fault_reset(self, payload: bytes | None) -> bytes:
        """Clear the estop latch and drive faults, re-enable at 0 A.

        Raises DeviceError (the querier gets an error reply) if the drive does
        not come back; blocks the service thread up to ``state_timeout_s``.
        """
        logger.info("motor: fault reset requested")
        self._estop_reason = None
        self._last_cmd_ns = None
        self._timed_out = False
        try:
            self.master.fault_reset()
        except DeviceError as err:
            if self._rt is not None:
                self._rt.report_error(f"fault reset failed: {err}")
            raise
        fb = self.master.feedback
        return json.dumps({"ok": True, "state": fb.state.name if fb.state else None}).encode()

    # --- the motor-rate timer ----------------------------------------------------------
    def _tick(self) -> None:
        assert self._rt is not None
        rt = self._rt
        now_ns = rt.now_ns()
        if (self._last_cmd_ns is not None and not self._timed_out
                and now_ns - self._last_cmd_ns > self.settings.command_timeout_s * 1e9):
            self._timed_out = True
            if self.settings.on_timeout == "release":
                self.master.set_current(0.0)
            logger.warning("motor: no current command for %.0f ms: %s",
                           self.settings.command_timeout_s * 1e3,
                           "releasing (0 A)" if self.settings.on_timeout == "release"
                           else f"holding {self.master.commanded_current_a:.3f} A")
        fb = self.master.feedback
        fault = fb.fault
        if fault is None and self._estop_reason is not None:
            fault = f"estop: {self._estop_reason}"
        if fault is None and self.master.last_error is not None and fb.stale:
            fault = self.master.last_error
        if fault != self._last_fault:
            if fault is not None:
                rt.report_error(fault)
            else:
                logger.info("motor: fault cleared")
            self._last_fault = fault
        rt.publish(keys.MOTOR_STATE, MotorState(
            stamp_ns=fb.stamp_ns or now_ns,
            current_a=fb.current_a,
            position_m=fb.position_m,
            velocity_m_s=fb.velocity_m_s,
            enabled=fb.enabled,
            fault=fault,
        ))
