"""The physical world of the simulated 1-DOF gripper, free of I/O.

    motor current -> torque -> gear and pinion (efficiency) -> slider force
    slider: m dv/dt = F_motor - f_g(d) - c v,   d = indentation of the finger
    Hertz:  f_g = (4/3) E* sqrt(R) d^(3/2),     a = sqrt(R d)
    load f_l on the object from a time profile, along the plate's +y axis
    stuck while f_l < mu f_g: the quasi-static Cattaneo-Mindlin state the paper
    assumes (phi = f_l / (mu f_g), stick radius, displacement delta);
    gross slip when f_l >= mu f_g: the object slides under kinetic friction
    mu_k f_g, m_o ds'/dt = f_l - mu_k f_g, and sticks again once it stops with
    f_l < mu f_g. The slip distance s moves the dot in the image.

The contact model is a setting (``RigModel.contact_model``):

- ``cattaneo`` (the default, the paper's): delta is the monotonic closed form of
  the present phi, with no history;
- ``memory``: Mindlin-Deresiewicz for any history of f_l and f_g, by the method of
  dimensionality reduction (``common.mdr.SpringRows``, one row of
  ``memory_springs`` springs, finer than an estimator's forward model). The row
  is updated once per :meth:`World.step`, after the substeps, with the Hertz
  contact radius of the grip and the load; :attr:`World.displacement_m` is its
  rigid displacement. The stick/slip logic above stays the world's: while the
  object slides the row is saturated (every spring at its limit, delta the
  phi = 1 value as in ``cattaneo``; the slide itself is ``slip_m``, which moves
  the dot) and once it sticks again the row carries the memory of the slide.

The simulator warns, once per crossing, when a/R exceeds 0.3 and carries on.
"""

from __future__ import annotations

import bisect
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import ConfigError
from common.mdr import SpringRows
from common.physics import (
    Finger,
    contact_radius_m,
    displacement_m,
    hertz_validity_warning,
    stick_radius_m,
)
from common.transmission import Transmission

log = logging.getLogger(__name__)

MAX_SUBSTEP_S = 2.5e-4
#: the contact models of ``RigModel.contact_model`` (see the module docstring)
CONTACT_MODELS = ("cattaneo", "memory")
#: springs of the memory model's row (over common.mdr's extent, 2 R: a spacing of
#: R / 1000): delta within 5e-5 of Cattaneo-Mindlin for monotonic loading at phi
#: 0.05-0.95 (tests/common/test_mdr.py), and finer than the estimator's forward
#: model (common.mdr.DEFAULT_SPRINGS), so the two are not the same discretisation
MEMORY_SPRINGS = 2000
#: a saturating force for the row while the object slides: just past its capacity
_SATURATE = 1.0 + 1e-6


@dataclass(frozen=True)
class LoadProfile:
    """Tangential load against time: piecewise linear between (t_s, force_n) points,
    constant before the first and after the last."""

    points: tuple[tuple[float, float], ...]
    #: the points' times, for :meth:`at`'s bisection
    _times: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.points:
            raise ConfigError("load profile: needs at least one t:f point")
        times = [t for t, _ in self.points]
        if any(b < a for a, b in zip(times, times[1:], strict=False)):
            raise ConfigError(f"load profile {self.text()}: times must not decrease")
        for t, f in self.points:
            if not (math.isfinite(t) and math.isfinite(f) and f >= 0):
                raise ConfigError(f"load profile point {t}:{f}: need finite t and f >= 0")
        object.__setattr__(self, "_times", tuple(times))

    @classmethod
    def parse(cls, text: str) -> LoadProfile:
        """'t:f,t:f,...' (seconds:newtons), or '@FILE' for a file holding that text
        (commas or newlines between the points): a long profile passes Linux's 128 kB
        bound of one command-line argument. Raises ConfigError naming the bad point."""
        if text.startswith("@"):
            path = Path(text[1:])
            try:
                text = path.read_text().replace("\n", ",")
            except OSError as err:
                raise ConfigError(f"--load-profile @{path}: {err.strerror or err}") from err
        points = []
        for item in text.split(","):
            item = item.strip()
            if not item:
                continue
            try:
                t, f = item.split(":")
                points.append((float(t), float(f)))
            except ValueError as err:
                raise ConfigError(f"--load-profile {text!r}: {item!r} is not t:f") from err
        return cls(tuple(points))

    def text(self) -> str:
        # 10 significant digits: a half-hour profile keeps its times to the microsecond
        # (":g" kept six, 10 ms at t = 1800 s)
        return ",".join(f"{t:.10g}:{f:.10g}" for t, f in self.points)

    def at(self, t_s: float) -> float:
        """The load at ``t_s``, N."""
        pts = self.points
        if t_s <= pts[0][0]:
            return pts[0][1]
        # the first point later than t_s ends the segment (a long profile's thousands
        # of points are not walked 1000 times a second)
        i = bisect.bisect_right(self._times, t_s)
        if i == len(pts):
            return pts[-1][1]
        (t0, f0), (t1, f1) = pts[i - 1], pts[i]
        return f0 if t1 == t0 else f0 + (f1 - f0) * (t_s - t0) / (t1 - t0)

    def steps(self, min_change_n: float = 0.05) -> list[tuple[float, float, float]]:
        """The load changes as (start_s, end_s, new_load_n): segments where the load moves."""
        out = []
        for (t0, f0), (t1, f1) in zip(self.points, self.points[1:], strict=False):
            if abs(f1 - f0) >= min_change_n:
                out.append((t0, t1, f1))
        return out


@dataclass(frozen=True)
class RigModel:
    """Constants of the simulated gripper and object."""

    finger: Finger = field(default_factory=Finger)
    mu: float = 0.3
    mu_kinetic: float | None = None  # default 0.8 mu
    transmission: Transmission = field(default_factory=Transmission)
    slider_mass_kg: float = 0.3
    slider_damping_n_s_per_m: float = 40.0
    object_mass_kg: float = 0.15
    contact_model: str = "cattaneo"
    memory_springs: int = MEMORY_SPRINGS

    def __post_init__(self) -> None:
        if self.contact_model not in CONTACT_MODELS:
            raise ConfigError(
                f"contact_model = {self.contact_model!r}: must be one of {', '.join(CONTACT_MODELS)}"
            )
        if not 10 <= self.memory_springs <= 100_000:
            raise ConfigError(f"memory_springs = {self.memory_springs!r}: must be in [10, 100000]")
        if not 0 < self.mu <= 5:
            raise ConfigError(f"mu = {self.mu!r}: must be in (0, 5]")
        if self.mu_kinetic is not None and not 0 < self.mu_kinetic <= self.mu:
            raise ConfigError(f"mu_kinetic = {self.mu_kinetic!r}: must be in (0, mu]")
        for name in ("slider_mass_kg", "slider_damping_n_s_per_m", "object_mass_kg"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)!r}: must be > 0")

    @property
    def mu_k(self) -> float:
        return self.mu_kinetic if self.mu_kinetic is not None else 0.8 * self.mu


class World:
    """State of the gripper, finger and object; advanced by :meth:`step`."""

    def __init__(self, model: RigModel, initial_grip_force_n: float = 1.0) -> None:
        self.model = model
        f = model.finger
        self._k_hertz = (4.0 / 3.0) * f.effective_modulus_pa * math.sqrt(f.radius_m)
        # Start at rest with the finger pressed by the start-up grip.
        self.indentation_m = (initial_grip_force_n / self._k_hertz) ** (2.0 / 3.0)
        self.velocity_m_s = 0.0
        self.position_m = self.indentation_m
        self.load_n = 0.0
        self.slip_m = 0.0
        self.slip_velocity_m_s = 0.0
        self.sliding = False
        self.gross_slip_events = 0
        self.time_s = 0.0
        self._warned = False
        self._slid = False  # the object slid during the current step
        self.rows: SpringRows | None = None
        if model.contact_model == "memory":
            self.rows = SpringRows(model.finger, [model.mu], springs=model.memory_springs)
            self._update_rows()

    # -------------------------------------------------------------- derived state
    @property
    def indentation_m(self) -> float:
        """The finger's indentation d, m (0 out of contact)."""
        return self._indentation_m

    @indentation_m.setter
    def indentation_m(self, d: float) -> None:
        # the grip follows the indentation: computed once here, not at every read
        # (a physics step read it a dozen times)
        self._indentation_m = d
        self._grip_force_n = self._grip_for(d)

    def _grip_for(self, d: float) -> float:
        """Hertz: the grip force of an indentation ``d``, N."""
        return self._k_hertz * d**1.5 if d > 0 else 0.0

    @property
    def grip_force_n(self) -> float:
        return self._grip_force_n

    @property
    def contact_radius_m(self) -> float:
        return contact_radius_m(self.grip_force_n, self.model.finger)

    @property
    def phi(self) -> float:
        """f_l / (mu f_g); >= 1 in gross slip, inf with no grip."""
        f_g = self.grip_force_n
        if f_g <= 0:
            return math.inf if self.load_n > 0 else 0.0
        return self.load_n / (self.model.mu * f_g)

    @property
    def displacement_m(self) -> float:
        """The contact centre's offset from the dot along the load. ``cattaneo``: the
        Cattaneo-Mindlin delta of the present phi (its phi = 1 value while sliding);
        ``memory``: the spring row's rigid displacement after the last step."""
        if self.rows is not None:
            return float(self.rows.delta_m[0])
        f_g = self.grip_force_n
        if f_g <= 0:
            return 0.0
        phi = min(self.phi, 1.0)
        return displacement_m(phi, self.model.mu, f_g, self.model.finger)

    @property
    def stick_radius_m(self) -> float:
        return stick_radius_m(self.contact_radius_m, min(self.phi, 1.0))

    def wrench(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """What the F/T sensor under the plate measures: load along +y, grip along -z."""
        return (0.0, self.load_n, -self.grip_force_n), (0.0, 0.0, 0.0)

    # -------------------------------------------------------------- dynamics
    def step(self, dt_s: float, current_a: float, load_n: float) -> None:
        """Advance by ``dt_s`` with the motor current and the load held over the step."""
        if dt_s <= 0:
            return
        self.load_n = load = max(load_n, 0.0)
        m = self.model
        motor_force = m.transmission.force_for_current_n(current_a)
        n = max(1, math.ceil(dt_s / MAX_SUBSTEP_S))
        h = dt_s / n
        # The sub-steps on local variables (1000 steps of 4 a second in real time),
        # the state written back after them: the same operations in the same order as
        # on the attributes, so the same numbers to the bit.
        damping, mass, mu, k_hertz = m.slider_damping_n_s_per_m, m.slider_mass_kg, m.mu, self._k_hertz
        v, x, f_g = self.velocity_m_s, self.position_m, self._grip_force_n
        slid = self._slid
        for _ in range(n):
            # slider: semi-implicit Euler (stable for the stiff contact at this step)
            accel = (motor_force - f_g - damping * v) / mass
            v += accel * h
            x += v * h
            d = 0.0 if x < 0.0 else x  # max(x, 0.0), inline
            f_g = k_hertz * d**1.5 if d > 0 else 0.0  # _grip_for(d), inline
            if self.sliding or (load >= mu * f_g and load > 0):  # else _friction does nothing
                self._friction(h, f_g)
            slid = slid or self.sliding
        self.velocity_m_s, self.position_m = v, x
        self._indentation_m, self._grip_force_n = d, f_g
        self._slid = slid
        if self.rows is not None:
            self._update_rows()
        self._slid = False
        self.time_s += dt_s
        self._check_validity()

    def _friction(self, h: float, f_g: float) -> None:
        """The object over one sub-step of ``h`` s at the grip ``f_g`` N: sticks, starts
        to slide, slides or sticks again."""
        m = self.model
        if not self.sliding:
            if self.load_n >= m.mu * f_g and self.load_n > 0:
                self.sliding = True
                self.gross_slip_events += 1
                log.info("gross slip at t = %.3f s: f_l %.3f N >= mu f_g %.3f N",
                         self.time_s, self.load_n, m.mu * f_g)
            else:
                return
        accel = (self.load_n - m.mu_k * f_g) / m.object_mass_kg
        self.slip_velocity_m_s += accel * h
        if self.slip_velocity_m_s <= 0.0:
            self.slip_velocity_m_s = 0.0
            if self.load_n < m.mu * f_g:
                self.sliding = False
        self.slip_m += self.slip_velocity_m_s * h

    def _update_rows(self) -> None:
        """The memory model's step: the normal state, then the load; saturated (and the
        delta taken from the dot's new place) if the object slid during the step."""
        rows = self.rows
        assert rows is not None
        rows.set_normal(self.contact_radius_m)
        if self._slid or self.sliding:
            rows.set_tangential(_SATURATE * self.model.mu * rows.normal_force_n)
            # every spring at its limit: the slide is the object's (slip_m moves the
            # dot), so the displacement from the dot is the centre spring's, the phi = 1
            # value, and the springs' slips count from here
            rows.delta_m[0] = rows.u[0, 0]
        if not self.sliding:
            rows.set_tangential(self.load_n)

    def _check_validity(self) -> None:
        text = hertz_validity_warning(self.contact_radius_m, self.model.finger)
        if text and not self._warned:
            log.warning("t = %.2f s: %s", self.time_s, text)
        self._warned = text is not None
