"""The controller service: slip estimates in, grip and current commands out.

Keys in: ``estimator/slip`` (SlipEstimate), ``force/wrench`` (Wrench),
``motor/state`` (MotorState, read at start-up only).
Keys out: ``controller/grip`` (GripCommand), ``motor/current_cmd`` (CurrentCommand),
one of each per slip estimate; the start-up grip every ``startup_period_s`` until
the first estimate arrives. Under the feed-forward law every valid wrench is a
``CurrentCommand`` too (the force-rate path), and a ``GripCommand`` (a report: the
``CurrentCommand`` carries the grip as well) at most once per ``GRIP_REPORT_PERIOD_NS``
of the wrenches' stamps.

Resuming: a controller that starts while the drive holds an object (it was
restarted) must not command less than the drive holds. So it first waits for a
``motor/state``, up to ``resume_wait_ms`` after the first wrench or estimate it hears
(``RESUME_WAIT_UNHEARD_FACTOR`` times that after its start while it hears nothing),
and starts from the larger of the grip the
drive holds (its actual current through the transmission) and the start-up grip;
without a ``motor/state`` in time (or from a drive not enabled) it starts from the
start-up grip. It commands nothing while it waits (the motor service holds the
last current) and acts on no estimate: an estimate that arrives first does not
end the wait, except one of gross slip (the reflex acts at once). The log says
which grip it used.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from common import keys
from common.clock import StampCheck
from common.config import config_of
from common.control import ControlSettings
from common.errors import ConfigError
from common.messages import CurrentCommand, GripCommand, MotorState, SlipEstimate, Wrench
from common.runtime import Runtime
from common.settings import (
    Flag,
    add_args,
    from_args,
    nested,
    on_off,
    setting,
    settings_given,
    table_of,
)
from common.transmission import Transmission
from services.controller.core import Decision, GripController

log = logging.getLogger(__name__)

#: a drive holding no more than the start-up grip plus this (the round trip
#: force -> current -> force) starts from the start-up grip, N
RESUME_TOLERANCE_N = 1e-6
#: with nothing heard on the bus, the wait for motor/state ends this many resume waits
#: after start-up (see ControllerService._resume_deadline)
RESUME_WAIT_UNHEARD_FACTOR = 5
#: a wrench-driven step (the feed-forward law, at the force rate: 500 Hz) reports its
#: GripCommand at most once this often, on the wrenches' stamps; its CurrentCommand
#: always goes out, so the force-rate path's latency and the loop are unchanged. The
#: GripCommand is a report (recorder, plot, view): its grip is in the CurrentCommand
#: too, and mu_hat, phi and phi_target change only on estimates, which are all reported.
#: 10 ms: the drive takes a set-point once a SYNC (the motor's 100 Hz)
GRIP_REPORT_PERIOD_NS = 10_000_000
#: the controller's table in rig.toml
SECTION = "controller"
_LAW_GROUP = "control law"
_TRANSMISSION_GROUP = "transmission (grip force -> motor current)"


@dataclass(frozen=True)
class ControllerSettings:
    """Everything the controller service needs; validated by the parts it builds."""

    control: ControlSettings = nested(ControlSettings, title=_LAW_GROUP, flags={
        "law": Flag("grip law"),
        "phi_target": Flag("Phi_d"),
        "gain": Flag("k_d: N per unit phi for 'paper' (0.3); 1/unit phi for 'normalized' (2.5, a "
                     "loop gain k_d phi_d of 0.5) and 'feedforward' (0.5: mu_hat filter weight 0.1)",
                     show="per law"),
        "min_grip_force_n": Flag("lowest grip commanded, N"),
        "max_grip_force_n": Flag("highest grip commanded, N"),
        "max_rate_n_per_s": Flag("fastest rise of the grip, N/s"),
    })
    transmission: Transmission = nested(Transmission, title=_TRANSMISSION_GROUP, flags={
        "torque_constant_nm_per_a": Flag("motor torque constant, N m/A"),
        "gear_ratio": Flag("gearbox ratio"),
        "pinion_radius_m": Flag("pinion radius, m"),
        "efficiency": Flag("transmission efficiency"),
    })
    initial_grip_force_n: float = setting(1.0, "start-up grip before the first valid estimate, N")
    max_current_a: float = setting(1.0, "current clamp, A")
    stale_after_ms: float = setting(
        100.0, "an estimate older than this holds the grip, ms (3 frames at 30 fps)")
    late_friction_ms: float = setting(
        1000.0, "feedforward: an estimate older than --stale-after-ms but not this still "
        "teaches mu (its phi, load and grip are the frame's own), ms; 0: none")
    startup_period_s: float = 0.05
    mu_prior: float | None = setting(
        0.3, "feedforward: the lowest friction expected, used until mu is estimated "
        "(a safe bound, not knowledge of mu)")
    load_lead_ms: float = setting(
        0.0, "feedforward: grip ahead of a rising load by this much (set it to the actuator's "
        "lag, about 30 ms on the simulated rig), ms")
    reflex_gain: float = setting(
        0.5, "on gross slip (the dot moved) grip (1 + gain) times harder at once; 0: off")
    resume_wait_ms: float = setting(
        1000.0, "at start-up, wait this long after the first wrench or estimate (5 times this "
        "after start-up if none comes) for motor/state, and start from the grip the drive "
        "holds if it is more than the start-up grip, ms")
    own_grip_guard: bool = setting(
        False, "at a steady load, bound a phi that rose only because the grip rose to what "
        "physics allows, so the grip never rises because it rose; for --slip-method inversion",
        parse=on_off, metavar="{on,off}")

    def __post_init__(self) -> None:
        if not 0 <= self.resume_wait_ms <= 60_000:
            raise ConfigError(f"resume_wait_ms = {self.resume_wait_ms!r}: must be in "
                              "[0, 60000] ms (--resume-wait-ms)")


class ControllerService:
    """Steps the grip law on each slip estimate; holds on invalid or stale ones."""

    name = "controller"

    def __init__(self, settings: ControllerSettings) -> None:
        self.settings = settings
        self.core = GripController(
            settings.control,
            settings.transmission,
            initial_grip_force_n=settings.initial_grip_force_n,
            max_current_a=settings.max_current_a,
            stale_after_ns=int(settings.stale_after_ms * 1e6),
            late_friction_ns=int(settings.late_friction_ms * 1e6),
            mu_prior=settings.mu_prior,
            load_lead_s=settings.load_lead_ms * 1e-3,
            reflex_gain=settings.reflex_gain,
            own_grip_guard=settings.own_grip_guard,
        )
        self.rt: Runtime | None = None
        self.estimates_seen = 0
        self.stamps = StampCheck()  # estimates and wrenches from the wrong clock (common.clock)
        #: where the first grip came from: None while waiting, then "motor/state"
        #: or "start-up grip" (see the module docstring)
        self.resumed_from: str | None = None
        self._started_ns = 0
        self._first_heard_ns: int | None = None  # the first wrench or estimate
        #: the cause stamp of the last wrench-driven GripCommand (GRIP_REPORT_PERIOD_NS)
        self._last_load_report_ns: int | None = None

    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        self._started_ns = rt.now_ns()
        rt.subscribe(keys.SLIP, SlipEstimate, self.on_slip)
        rt.subscribe(keys.WRENCH, Wrench, self.on_wrench)
        rt.subscribe(keys.MOTOR_STATE, MotorState, self.on_motor_state)
        rt.every(self.settings.startup_period_s, self.on_startup_tick)

    def _resume_deadline(self, now_ns: int) -> int:
        """When the wait for ``motor/state`` ends: ``resume_wait_ms`` after the first
        wrench or estimate heard (the subscriptions are live by then: on a loaded
        machine a restarted controller heard nothing for over 1 s after its start,
        and commanded its start-up grip against the 27 N held), or, hearing nothing,
        ``RESUME_WAIT_UNHEARD_FACTOR`` times that after start-up."""
        wait_ns = int(self.settings.resume_wait_ms * 1e6)
        if self._first_heard_ns is None:
            return self._started_ns + RESUME_WAIT_UNHEARD_FACTOR * wait_ns
        return self._first_heard_ns + wait_ns

    def _heard(self, now_ns: int) -> None:
        if self._first_heard_ns is None:
            self._first_heard_ns = now_ns

    def on_motor_state(self, msg: MotorState) -> None:
        """The first ``motor/state`` sets the grip to resume from; later ones are ignored."""
        if self.resumed_from is not None:
            return
        initial = self.settings.initial_grip_force_n
        if not msg.enabled or msg.fault is not None:
            self._resume("start-up grip", initial,
                         f"the drive holds nothing (enabled {msg.enabled}, fault {msg.fault})")
            return
        held_n = self.settings.transmission.force_for_current_n(msg.current_a)
        c = self.settings.control
        held_n = min(max(held_n, c.min_grip_force_n), c.max_grip_force_n)
        if held_n > initial + RESUME_TOLERANCE_N:
            self._resume("motor/state", held_n,
                         f"the drive holds {msg.current_a:.3f} A, {held_n:.2f} N")
        else:
            self._resume("start-up grip", initial, f"the drive holds {held_n:.2f} N, no more")

    def _resume(self, source: str, grip_force_n: float, why: str) -> None:
        self.resumed_from = source
        self.core.grip_force_n = grip_force_n
        log.info("starting from %.2f N (%s): %s", grip_force_n, source, why)

    def _no_motor_state(self) -> str:
        if self._first_heard_ns is None:
            return (f"no motor/state, wrench or estimate within "
                    f"{RESUME_WAIT_UNHEARD_FACTOR * self.settings.resume_wait_ms:.0f} ms")
        return f"no motor/state within {self.settings.resume_wait_ms:.0f} ms of the first wrench or estimate"

    def _resume_by_default(self, why: str) -> None:
        if self.resumed_from is None:
            self._resume("start-up grip", self.settings.initial_grip_force_n, why)

    def close(self) -> None:
        """Nothing to make safe here: the motor service owns the drive."""

    def _bad_stamp(self, what: str, stamp_ns: int) -> bool:
        """A stamp beyond common.clock's bound from now: counted, reported, never used."""
        assert self.rt is not None
        return self.stamps.reject(what, stamp_ns, self.rt.now_ns(), self.rt.report_error)

    def on_wrench(self, msg: Wrench) -> None:
        assert self.rt is not None
        self._heard(self.rt.now_ns())
        if not msg.valid or self._bad_stamp("wrench", msg.stamp_ns):
            return
        decision = self.core.on_load(math.hypot(msg.force_n[0], msg.force_n[1]), msg.stamp_ns)
        if decision is not None and self.estimates_seen > 0:
            last = self._last_load_report_ns
            report = last is None or not 0 <= msg.stamp_ns - last < GRIP_REPORT_PERIOD_NS
            if report:
                self._last_load_report_ns = msg.stamp_ns
            self._publish(decision, math.nan, msg.stamp_ns, report=report)

    def on_startup_tick(self) -> None:
        """Command the start-up grip until the estimator speaks (nothing while
        waiting for ``motor/state``, see the module docstring)."""
        if self.estimates_seen == 0 and self.rt is not None:
            now = self.rt.now_ns()
            if self.resumed_from is None:
                if now < self._resume_deadline(now):
                    return
                self._resume_by_default(self._no_motor_state())
            self._publish(Decision(self.core.grip_force_n, self.core.current_a(), False, "startup", None),
                          math.nan, now)

    def on_slip(self, msg: SlipEstimate) -> None:
        assert self.rt is not None
        self._heard(self.rt.now_ns())
        if self._bad_stamp("estimate", msg.stamp_ns):
            return
        gross_slip = not msg.valid and msg.reason == "gross_slip"
        if self.resumed_from is None and not gross_slip:
            if self.rt.now_ns() < self._resume_deadline(self.rt.now_ns()):
                # still waiting for motor/state (the motor holds the last current): an
                # estimate that comes first does not end the wait (issue 14: a restart
                # under slipgrip up heard the estimator 0.3 s before the motor and
                # commanded the 5 N start-up grip against 28 N held)
                return
            self._resume_by_default(self._no_motor_state())
        self._resume_by_default("gross slip before any motor/state")
        self.estimates_seen += 1
        if gross_slip:
            decision = self.core.on_gross_slip(msg.stamp_ns)
            log.warning("gross slip at frame %s: reflex, grip %.2f N", msg.frame_seq, decision.grip_force_n)
            self._publish(decision, msg.phi, msg.stamp_ns)
            return
        decision = self.core.on_estimate(
            msg.phi, msg.valid, msg.stamp_ns, msg.tangential_force_n, self.rt.now_ns(), msg.normal_force_n,
            msg.phi_std,
        )
        if decision.hold_reason:
            log.debug("holding %.3f N: %s", decision.grip_force_n, decision.hold_reason)
        self._publish(decision, msg.phi, msg.stamp_ns)

    def _publish(self, decision: Decision, phi: float, cause_stamp_ns: int, *, report: bool = True) -> None:
        """The CurrentCommand of ``decision``, and its GripCommand if ``report``."""
        assert self.rt is not None
        s = self.settings.control
        # A command is "measured" when its cause was: stamp = the cause's stamp. The
        # current goes first: it is what the motor waits for.
        self.rt.publish(
            keys.CURRENT_CMD,
            CurrentCommand(
                stamp_ns=cause_stamp_ns,
                current_a=decision.current_a,
                grip_force_n=decision.grip_force_n,
                cause_stamp_ns=cause_stamp_ns,
            ),
        )
        if not report:
            return
        self.rt.publish(
            keys.GRIP,
            GripCommand(
                stamp_ns=cause_stamp_ns,
                grip_force_n=decision.grip_force_n,
                phi_target=s.phi_target,
                phi=phi,
                law=s.law,
                mu_hat=decision.mu_hat,
            ),
        )


def add_controller_args(parser: argparse.ArgumentParser) -> None:
    """The controller's own flags (defaults: the paper's experiment; ``--gain``'s
    depends on the law)."""
    add_args(parser, ControllerSettings, title=_LAW_GROUP, defaults={"gain": None})


DEFAULT_GAIN = {"paper": 0.3, "normalized": 2.5, "feedforward": 0.5}


def controller_settings(args: argparse.Namespace, toml: Mapping[str, Any] | None = None) -> ControllerSettings:
    """Build the settings from parsed flags over rig.toml ``[controller]`` (``args.config``
    or ``toml``; keys: the fields' names); raises ConfigError naming a bad one."""
    config = config_of(args) if toml is None else toml
    settings = from_args(ControllerSettings, args, config, section=SECTION)
    if not (settings_given(args, "gain") or "gain" in table_of(config, SECTION)):
        control = replace(settings.control, gain=DEFAULT_GAIN[settings.control.law])
        settings = replace(settings, control=control)
    return settings
