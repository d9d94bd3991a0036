"""Grip-force laws driven by the estimated slip margin (paper eqs. 20-24, corrected).

- ``paper``: f_g <- f_g + k_d (phi - phi_d), eq. (24) with the sign of eq. (20)
  (erratum 4: grip more when phi rises above its target). Its loop rate
  k mu phi_d^2 / f_l depends on the unknown mu and on the load.
- ``normalized``: f_g <- f_g (1 + k_d (phi - phi_d)), the discrete form of
  d f_g/dt = k0 f_g (phi - phi_d); its loop gain k_d phi_d is independent of mu
  and load. With one sample of delay it is stable for k_d phi_d < 2, with two
  for k_d phi_d < 1 (physics notes).

Both are bounded by force limits and a rate limit. Pure: no clocks, no I/O; the
caller passes the time step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from common.errors import ConfigError

LawName = Literal["paper", "normalized"]
LAWS: tuple[LawName, ...] = ("paper", "normalized")


@dataclass(frozen=True)
class ControlSettings:
    """Settings of a grip-force law. Defaults: the paper's experiment (k_d 0.3 N, phi_d 0.2)."""

    law: LawName = "paper"
    phi_target: float = 0.2
    gain: float = 0.3  # k_d: newtons per unit phi for ``paper``, 1/unit phi for ``normalized``
    min_grip_force_n: float = 0.2
    max_grip_force_n: float = 30.0
    max_rate_n_per_s: float = 100.0

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ConfigError(f"law = {self.law!r}: must be one of {', '.join(LAWS)}")
        if not 0.0 < self.phi_target < 1.0:
            raise ConfigError(f"phi_target = {self.phi_target!r}: must be in (0, 1)")
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ConfigError(f"gain = {self.gain!r}: must be a finite number > 0")
        if not 0.0 <= self.min_grip_force_n < self.max_grip_force_n:
            raise ConfigError(
                f"min_grip_force_n = {self.min_grip_force_n!r}, max_grip_force_n = "
                f"{self.max_grip_force_n!r}: need 0 <= min < max"
            )
        if not self.max_rate_n_per_s > 0:
            raise ConfigError(f"max_rate_n_per_s = {self.max_rate_n_per_s!r}: must be > 0")


def paper_step(grip_force_n: float, phi: float, phi_target: float, gain_n: float) -> float:
    """One step of eq. (24), corrected: f_g + k_d (phi - phi_d), newtons."""
    return grip_force_n + gain_n * (phi - phi_target)


def normalized_step(grip_force_n: float, phi: float, phi_target: float, gain: float) -> float:
    """One step of the normalised law: f_g (1 + k_d (phi - phi_d)), newtons."""
    return grip_force_n * (1.0 + gain * (phi - phi_target))


def limit_grip_force(
    proposed_n: float, previous_n: float, dt_s: float, settings: ControlSettings
) -> float:
    """Clamp a proposed grip force to the rate limit over ``dt_s`` and the force range."""
    max_step = settings.max_rate_n_per_s * max(dt_s, 0.0)
    stepped = min(max(proposed_n, previous_n - max_step), previous_n + max_step)
    return min(max(stepped, settings.min_grip_force_n), settings.max_grip_force_n)


def grip_step(
    grip_force_n: float, phi: float, dt_s: float, settings: ControlSettings
) -> float:
    """The next grip force from the current one and a valid phi, limits applied."""
    if settings.law == "paper":
        proposed = paper_step(grip_force_n, phi, settings.phi_target, settings.gain)
    else:
        proposed = normalized_step(grip_force_n, phi, settings.phi_target, settings.gain)
    return limit_grip_force(proposed, grip_force_n, dt_s, settings)


def friction_estimate(tangential_force_n: float, phi: float, grip_force_n: float) -> float | None:
    """mu_hat = f_l / (phi f_g) once phi is estimated; None where it is undefined."""
    if not (phi > 0 and grip_force_n > 0 and math.isfinite(tangential_force_n)):
        return None
    return tangential_force_n / (phi * grip_force_n)
