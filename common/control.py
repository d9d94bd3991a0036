"""Grip-force laws driven by the estimated slip margin (paper eqs. 20-24, corrected).

- ``paper``: f_g <- f_g + k_d (phi - phi_d), eq. (24) with the sign of eq. (20)
  (erratum 4: grip more when phi rises above its target). Its loop rate
  k mu phi_d^2 / f_l depends on the unknown mu and on the load.
- ``normalized``: f_g <- f_g (1 + k_d (phi - phi_d)), the discrete form of
  d f_g/dt = k0 f_g (phi - phi_d); its loop gain k_d phi_d is independent of mu
  and load. With one sample of delay it is stable for k_d phi_d < 2, with two
  for k_d phi_d < 1 (docs/physics.md).

- ``feedforward``: once phi is estimated, mu_hat = f_l / (phi f_n) is known
  too (f_n the measured normal force). It is filtered in the log domain, each
  measurement weighed by its inverse variance (phi / phi_std)^2, with a
  forgetting factor 1 - k_d phi_d (FrictionEstimator); the grip follows the
  load at the force rate, f_g = f_l / (mu_hat phi_d), and the start-up grip
  holds the unloaded object and fades out as the load grows. The filter is the
  normalised law in disguise (the same loop gain k_d phi_d), while a load
  change is met within one force sample instead of many camera frames.

All are bounded by force limits and a rate limit. Pure: no clocks, no I/O; the
caller passes the time step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from common.errors import ConfigError

LawName = Literal["paper", "normalized", "feedforward"]
LAWS: tuple[LawName, ...] = ("paper", "normalized", "feedforward")


@dataclass(frozen=True)
class ControlSettings:
    """Settings of a grip-force law. Defaults: the paper's experiment (k_d 0.3 N, phi_d 0.2)."""

    law: LawName = "paper"
    phi_target: float = 0.2
    gain: float = 0.3  # k_d: newtons per unit phi for ``paper``, 1/unit phi for ``normalized``
    min_grip_force_n: float = 0.2
    max_grip_force_n: float = 60.0
    max_rate_n_per_s: float = 200.0
    max_release_rate_n_per_s: float = 50.0  # grip is let go of more slowly than it is taken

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
        if not self.max_release_rate_n_per_s > 0:
            raise ConfigError(
                f"max_release_rate_n_per_s = {self.max_release_rate_n_per_s!r}: must be > 0"
            )


def paper_step(grip_force_n: float, phi: float, phi_target: float, gain_n: float) -> float:
    """One step of eq. (24), corrected: f_g + k_d (phi - phi_d), newtons."""
    return grip_force_n + gain_n * (phi - phi_target)


def normalized_step(grip_force_n: float, phi: float, phi_target: float, gain: float) -> float:
    """One step of the normalised law: f_g (1 + k_d (phi - phi_d)), newtons."""
    return grip_force_n * (1.0 + gain * (phi - phi_target))


def limit_grip_force(
    proposed_n: float, previous_n: float, dt_s: float, settings: ControlSettings
) -> float:
    """Clamp a proposed grip force to the rate limits over ``dt_s`` (rising and
    releasing) and to the force range."""
    dt = max(dt_s, 0.0)
    rise, release = settings.max_rate_n_per_s * dt, settings.max_release_rate_n_per_s * dt
    stepped = min(max(proposed_n, previous_n - release), previous_n + rise)
    return min(max(stepped, settings.min_grip_force_n), settings.max_grip_force_n)


def grip_step(
    grip_force_n: float, phi: float, dt_s: float, settings: ControlSettings
) -> float:
    """The next grip force from the current one and a valid phi, limits applied
    (feedback laws; ``feedforward`` is driven by the load, see the module docstring)."""
    if settings.law == "paper":
        proposed = paper_step(grip_force_n, phi, settings.phi_target, settings.gain)
    else:
        proposed = normalized_step(grip_force_n, phi, settings.phi_target, settings.gain)
    return limit_grip_force(proposed, grip_force_n, dt_s, settings)


#: the phi error assumed for an estimate that does not say its own (phi_std)
REFERENCE_PHI_STD = 0.02


class FrictionEstimator:
    """mu_hat from a stream of measurements mu = f_l / (phi f_n), in the log domain.

    The error of log(mu) is about sigma_phi / phi, so a measurement weighs
    (phi / sigma_phi)^2 (inverse variance): the ill-conditioned ones, at small phi
    or small loads, barely count. Past
    weights decay by ``1 - beta`` per update, so in the steady state mu_hat moves
    by a fraction beta of each new error (beta = k_d phi_d, the loop gain of the
    normalised law) and still follows a friction that changes.

    A ``prior`` (a safe lower bound on mu) counts as one measurement at
    ``prior_phi``, so no single early, ill-conditioned measurement can swing the
    estimate; it decays like any other.
    """

    def __init__(self, beta: float, prior: float | None = None, prior_phi: float = 0.1) -> None:
        if not 0 < beta <= 1:
            raise ConfigError(f"friction filter weight {beta!r}: must be in (0, 1] (k_d phi_d)")
        if prior is not None and not prior > 0:
            raise ConfigError(f"mu prior {prior!r}: must be > 0")
        self.beta = beta
        self.measurements = 0
        self._log_mu: float | None = None if prior is None else math.log(prior)
        self._weight = 0.0 if prior is None else (prior_phi / REFERENCE_PHI_STD) ** 2

    @property
    def mu_hat(self) -> float | None:
        return None if self._log_mu is None else math.exp(self._log_mu)

    def scale(self, factor: float) -> None:
        """Multiply mu_hat by ``factor`` (the reflex: gross slip proved mu lower)."""
        if self._log_mu is not None and factor > 0:
            self._log_mu += math.log(factor)

    def update(self, mu_measured: float, phi: float, phi_std: float | None = None) -> float:
        """Fold one measurement in; returns the new mu_hat. Raises ValueError for mu <= 0.

        The weight is (phi / phi_std)^2 when the estimate's error is known (the
        inverse variance of log mu), else phi^2 / REFERENCE_PHI_STD^2.
        """
        if not (mu_measured > 0 and math.isfinite(mu_measured) and phi > 0):
            raise ValueError(f"mu_measured = {mu_measured!r}, phi = {phi!r}: need both > 0")
        self.measurements += 1
        std = phi_std if phi_std is not None and phi_std > 0 else REFERENCE_PHI_STD
        w = (phi / std) ** 2
        self._weight = (1.0 - self.beta) * self._weight + w
        x = math.log(mu_measured)
        if self._log_mu is None:
            self._log_mu = x
        else:
            self._log_mu += (w / self._weight) * (x - self._log_mu)
        return math.exp(self._log_mu)


def feedforward_grip_n(tangential_force_n: float, mu_hat: float, phi_target: float) -> float:
    """The grip that puts phi at its target for this load: f_l / (mu_hat phi_d), N."""
    return max(tangential_force_n, 0.0) / (mu_hat * phi_target)


def friction_estimate(tangential_force_n: float, phi: float, grip_force_n: float) -> float | None:
    """mu_hat = f_l / (phi f_g) once phi is estimated; None where it is undefined."""
    if not (phi > 0 and grip_force_n > 0 and math.isfinite(tangential_force_n)):
        return None
    return tangential_force_n / (phi * grip_force_n)


class OwnGripGuard:
    """Keeps a phi that rose only because the grip rose from being acted on.

    At a constant mu, phi = f_l / (mu f_n): with the load steady and the grip
    raised, the true phi must fall by f_n_ref / f_n. An estimator that reads a
    grip increase as approaching slip (the per-frame inversion on a contact with
    memory: the displacement stays while the contact grows) would otherwise make
    the grip rise because it rose. While the load has not moved from the
    reference point and the grip has moved from it (up or down), phi is bounded by
    phi_ref (f_l / f_l_ref) (f_n_ref / f_n), exactly what physics allows at a
    constant mu; the reference moves where the load moves, or to the bounded
    point. Not a filter: a phi that falls, or rises with the load, passes. What it
    gives up: a mu that drops while the load and the grip stand still (a film on the
    object) shows only through gross slip, which the reflex answers (and resets it).
    """

    def __init__(self, load_tolerance: float = 0.01, load_floor_n: float = 0.02,
                 grip_tolerance: float = 0.005, phi_tolerance: float = 0.005) -> None:
        self.load_tolerance = load_tolerance
        self.load_floor_n = load_floor_n
        self.grip_tolerance = grip_tolerance
        self.phi_tolerance = phi_tolerance
        self._ref: tuple[float, float, float] | None = None  # (f_l, f_n, phi)
        self.bounded = 0  # how many estimates the guard lowered

    def reset(self) -> None:
        self._ref = None

    def phi(self, phi: float, tangential_force_n: float, normal_force_n: float) -> float:
        """The phi to act on for this estimate (``phi`` itself or its physical bound).

        While the grip stays within ``grip_tolerance`` of the reference, the bound has
        ``phi_tolerance`` of room (the estimates' noise) and the reference stays, so a
        grip that creeps up in small steps meets the bound all the same."""
        f_l, f_n = tangential_force_n, normal_force_n
        if not (math.isfinite(f_l) and math.isfinite(f_n) and f_n > 0 and math.isfinite(phi)):
            return phi
        if self._ref is None:
            self._ref = (f_l, f_n, phi)
            return phi
        l_ref, n_ref, phi_ref = self._ref
        load_moved = abs(f_l - l_ref) > max(self.load_tolerance * l_ref, self.load_floor_n)
        if load_moved:
            self._ref = (f_l, f_n, phi)  # the load moved: the estimate carries news
            return phi
        bound = phi_ref * (f_l / l_ref if l_ref > 0 else 1.0) * (n_ref / f_n)
        if abs(f_n - n_ref) <= self.grip_tolerance * n_ref:
            bound += self.phi_tolerance  # neither moved beyond its noise
        elif phi > bound:
            self._ref = (f_l, f_n, bound)
        else:
            self._ref = (f_l, f_n, phi)
        if phi > bound:
            self.bounded += 1
            return bound
        return phi
