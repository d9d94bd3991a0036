"""The simulated rig service: the physical world, its truth, and its devices.

Key out: ``sim/truth`` (SimTruth) at ``truth_rate_hz``.
Queryables: ``sim/start``: starts the scenario clock (the load profile's t = 0)
when ``start_on_query`` is set; replies JSON with the start stamp. ``sim/stats``:
the latest truth and the scenario time, JSON (read-only; a progress line asks it a
few times a second rather than taking every truth).

Devices, two ways:
- ``can`` (real time, separate processes): the rig hosts the simulated
  NETCANOEM force/torque board on one CAN bus and the simulated EPOS4 on
  another; the force and motor services talk to them through the real
  protocols. The world reads the drive's actual current.
- ``direct`` (lockstep, one process on a simulated clock): the rig itself
  publishes ``force/wrench`` (Wrench, with gauge-like noise) at
  ``force_rate_hz`` and ``motor/state`` (MotorState) at ``motor_rate_hz``, and
  takes ``motor/current_cmd`` (CurrentCommand) through a first-order current
  loop; ``estop`` drops the current to 0 A. The estimator and the controller
  are the same code either way.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from common import keys
from common.errors import ConfigError
from common.messages import CurrentCommand, Estop, MotorState, SimTruth, Wrench
from common.runtime import Runtime
from services.sim.world import LoadProfile, RigModel, World

log = logging.getLogger(__name__)

DeviceMode = Literal["direct", "can"]

STATS_KEY = "sim/stats"


@dataclass(frozen=True)
class RigSimSettings:
    """Settings of the simulated rig."""

    model: RigModel = field(default_factory=RigModel)
    load: LoadProfile = field(default_factory=lambda: LoadProfile(((0.0, 0.0),)))
    initial_grip_force_n: float = 1.0
    physics_rate_hz: float = 1000.0
    truth_rate_hz: float = 500.0
    devices: DeviceMode = "direct"
    start_on_query: bool = False
    # direct devices
    force_rate_hz: float = 500.0
    force_noise_n: float = 0.002
    motor_rate_hz: float = 100.0
    drive_time_constant_s: float = 0.001
    max_current_a: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("physics_rate_hz", "truth_rate_hz", "force_rate_hz", "motor_rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 1.0 <= value <= 20_000.0):
                raise ConfigError(f"{name} = {value!r}: must be in [1, 20000] Hz")
        if self.devices not in ("direct", "can"):
            raise ConfigError(f"devices = {self.devices!r}: must be 'direct' or 'can'")
        if not self.initial_grip_force_n > 0:
            raise ConfigError(f"initial_grip_force_n = {self.initial_grip_force_n!r}: must be > 0")


class RigService:
    """Steps the world at the physics rate and publishes its truth (see the module docstring)."""

    name = "sim"

    def __init__(self, settings: RigSimSettings, *, force_board: Any = None, drive: Any = None) -> None:
        """``force_board`` and ``drive``: the simulated CAN devices for ``devices='can'``
        (a SimulatedNetCanOem whose ``source`` the rig sets, a SimulatedEpos4)."""
        self.settings = settings
        self.world = World(settings.model, settings.initial_grip_force_n)
        self.force_board = force_board
        self.drive = drive
        if settings.devices == "can" and (force_board is None or drive is None):
            raise ConfigError("devices = 'can' needs the simulated force board and drive")
        self.rt: Runtime | None = None
        self._rng = np.random.default_rng(settings.seed)
        self._t0_ns: int | None = None
        self._last_step_ns: int | None = None
        # direct drive: hold the start-up grip until the controller speaks
        self._target_current_a = settings.model.transmission.current_for_force_a(settings.initial_grip_force_n)
        self._current_a = self._target_current_a
        self._estopped = False
        self._wrench = self.world.wrench()
        self._world_ns: int | None = None
        self._steps_per_truth = 0  # 0: the truth has a timer of its own
        self._ticks = 0

    # ------------------------------------------------------------------ wiring
    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        s = self.settings
        if not s.start_on_query:
            self._t0_ns = rt.now_ns()
        rt.queryable("sim/start", self.on_start_query)
        rt.queryable(STATS_KEY, self.on_stats_query)
        steps_per_truth = s.physics_rate_hz / s.truth_rate_hz
        if abs(steps_per_truth - round(steps_per_truth)) < 1e-9:
            # one timer for both, one wake-up of the service thread instead of two, in
            # the two timers' order: where they fell due together the truth ran first
            self._steps_per_truth = round(steps_per_truth)
            rt.every(1.0 / s.physics_rate_hz, self._on_physics_and_truth)
        else:
            rt.every(1.0 / s.physics_rate_hz, self.on_physics)
            rt.every(1.0 / s.truth_rate_hz, self.on_truth)
        if s.devices == "direct":
            rt.subscribe(keys.CURRENT_CMD, CurrentCommand, self.on_current_cmd)
            rt.subscribe(keys.ESTOP, Estop, self.on_estop)
            rt.every(1.0 / s.force_rate_hz, self.on_force_sample)
            rt.every(1.0 / s.motor_rate_hz, self.on_motor_state)
        else:
            self.force_board.source = self._board_source

    def close(self) -> None:
        """Nothing to make safe: a simulated world."""

    @property
    def scenario_time_s(self) -> float:
        """Seconds since the scenario clock started (0 before it does)."""
        if self._t0_ns is None or self.rt is None:
            return 0.0
        return (self.rt.now_ns() - self._t0_ns) * 1e-9

    def on_start_query(self, payload: bytes | None) -> bytes:
        assert self.rt is not None
        if self._t0_ns is None:
            self._t0_ns = self.rt.now_ns()
            log.info("scenario clock started")
        return json.dumps({"start_ns": self._t0_ns}).encode()

    def on_stats_query(self, payload: bytes | None) -> bytes:
        """``sim/stats``: the scenario time (s, 0 before the clock starts), whether it
        started, and the latest truth's fields, JSON (a phi that is not finite as null)."""
        truth = asdict(self._truth())
        del truth["seq"]  # the publisher's count, not a fact of the world
        fields = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in truth.items()}
        return json.dumps({"scenario_time_s": self.scenario_time_s, "started": self._t0_ns is not None,
                           "truth": fields}).encode()

    # ------------------------------------------------------------------ physics
    def _board_source(self, _time_s: float) -> tuple[float, ...]:
        force, torque = self._wrench  # a tuple swapped whole by the physics step: thread-safe
        return (*force, *torque)

    def _motor_current_a(self, dt_s: float) -> float:
        if self.settings.devices == "can":
            return float(self.drive.actual_current_a)
        target = 0.0 if self._estopped else self._target_current_a
        tau = self.settings.drive_time_constant_s
        self._current_a = target + (self._current_a - target) * math.exp(-dt_s / tau)
        return self._current_a

    def on_physics(self) -> None:
        assert self.rt is not None
        now = self.rt.now_ns()
        if self._last_step_ns is None:
            self._last_step_ns = now
            return
        dt_s = min((now - self._last_step_ns) * 1e-9, 0.05)  # a stalled process does not explode
        self._last_step_ns = now
        load = self.settings.load.at(self.scenario_time_s) if self._t0_ns is not None else 0.0
        self.world.step(dt_s, self._motor_current_a(dt_s), load)
        self._wrench = self.world.wrench()
        self._world_ns = now  # the instant the world's state now describes
        if self.settings.devices == "can":
            t = self.settings.model.transmission
            angle = self.world.position_m / t.pinion_radius_m * t.gear_ratio
            rate = self.world.velocity_m_s / t.pinion_radius_m * t.gear_ratio
            self.drive.set_shaft_motion(angle, rate)

    def _on_physics_and_truth(self) -> None:
        self._ticks += 1
        if self._ticks % self._steps_per_truth == 0:
            self.on_truth()  # of the step before, as with its own timer
        self.on_physics()

    def _truth(self) -> SimTruth:
        assert self.rt is not None
        w = self.world
        return SimTruth(
            # the truth is of the last physics step, not of the moment it is sent
            stamp_ns=self._world_ns if self._world_ns is not None else self.rt.now_ns(),
            phi=w.phi,
            mu=self.settings.model.mu,
            grip_force_n=w.grip_force_n,
            load_force_n=w.load_n,
            contact_radius_m=w.contact_radius_m,
            displacement_m=w.displacement_m,
            gross_slip=w.sliding,
            object_slip_m=w.slip_m,
        )

    def on_truth(self) -> None:
        assert self.rt is not None
        self.rt.publish(keys.SIM_TRUTH, self._truth())

    # ------------------------------------------------------------------ direct devices
    def on_current_cmd(self, msg: CurrentCommand) -> None:
        limit = self.settings.max_current_a
        self._target_current_a = min(max(msg.current_a, -limit), limit)

    def on_estop(self, msg: Estop) -> None:
        log.warning("estop: %s", msg.reason)
        self._estopped = True

    def on_force_sample(self) -> None:
        assert self.rt is not None
        force, torque = self._wrench
        sigma = self.settings.force_noise_n
        fx, fy, fz = (float(f + self._rng.normal(0.0, sigma)) for f in force) if sigma > 0 else force
        self.rt.publish(
            keys.WRENCH,
            Wrench(stamp_ns=self.rt.now_ns(), force_n=(fx, fy, fz), torque_nm=torque, status=0, valid=True),
        )

    def on_motor_state(self) -> None:
        assert self.rt is not None
        self.rt.publish(
            keys.MOTOR_STATE,
            MotorState(
                stamp_ns=self.rt.now_ns(),
                current_a=self._current_a,
                position_m=self.world.position_m,
                velocity_m_s=self.world.velocity_m_s,
                enabled=not self._estopped,
                fault=None,
            ),
        )
