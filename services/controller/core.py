"""The controller's decisions, free of I/O: when to step the law, when to hold, and
how a grip force becomes a motor current.

Safety rules: an invalid or stale estimate holds the grip force (it is never
lowered on bad data); before the first valid estimate the start-up grip is
commanded; the current is clamped to the drive's limit. With ``own_grip_guard``
(for the per-frame inversion, whose reading of a contact with memory rises with
the grip), at a steady load a phi that rose only because the grip rose is bounded
to what physics allows (common.control.OwnGripGuard). Under the start-up grip's
handover the feed-forward reads mu at phi + ``mu_confidence_sigmas`` phi_std, up to
phi_d: an uncertain estimate there holds more grip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.control import (
    ControlSettings,
    FrictionEstimator,
    OwnGripGuard,
    feedforward_grip_n,
    friction_estimate,
    grip_step,
    limit_grip_force,
)
from common.errors import ConfigError
from common.transmission import Transmission


@dataclass(frozen=True)
class Decision:
    """What one control step commands, and why."""

    grip_force_n: float
    current_a: float
    stepped: bool  # the law moved the force (False: held)
    hold_reason: str | None
    mu_hat: float | None


#: feedforward: the start-up grip fades out as the load grows from the first to the
#: second, N; below the first (a sensor's noise at zero load) it holds exactly
HANDOVER_START_N = 0.05
HANDOVER_LOAD_N = 0.5

#: below this phi the friction estimate f_l / (phi f_n) is too ill-conditioned to use
MIN_PHI_FOR_FRICTION = 0.05

#: feedforward, under the start-up grip's handover: mu is read at the phi this many of
#: the estimate's own sigmas (phi_std) above the estimate (a one-sided 84 % bound at 1),
#: capped at phi_d (GripController._upper_phi): an estimate of a contact the floor
#: over-grips, where phi is poorly observable, holds the grip the bound allows, so the
#: load that then grows past the handover meets enough grip
MU_CONFIDENCE_SIGMAS = 1.0


class GripController:
    """Steps the grip law on valid, fresh estimates and holds otherwise."""

    def __init__(
        self,
        settings: ControlSettings,
        transmission: Transmission,
        *,
        initial_grip_force_n: float = 1.0,
        max_current_a: float = 1.0,
        stale_after_ns: int = 100_000_000,
        late_friction_ns: int = 1_000_000_000,
        mu_prior: float | None = 0.3,
        load_lead_s: float = 0.0,
        load_rate_filter_s: float = 0.02,
        reflex_gain: float = 0.5,
        own_grip_guard: bool = False,
        mu_confidence_sigmas: float = MU_CONFIDENCE_SIGMAS,
    ) -> None:
        if not settings.min_grip_force_n <= initial_grip_force_n <= settings.max_grip_force_n:
            raise ConfigError(
                f"initial_grip_force_n = {initial_grip_force_n!r}: must be within the force limits "
                f"[{settings.min_grip_force_n}, {settings.max_grip_force_n}]"
            )
        if not max_current_a > 0:
            raise ConfigError(f"max_current_a = {max_current_a!r}: must be > 0")
        if stale_after_ns <= 0:
            raise ConfigError(f"stale_after_ns = {stale_after_ns!r}: must be > 0")
        if late_friction_ns < 0:
            raise ConfigError(f"late_friction_ns = {late_friction_ns!r}: must be >= 0 (0: none)")
        if mu_prior is not None and not 0 < mu_prior <= 5:
            raise ConfigError(f"mu_prior = {mu_prior!r}: must be in (0, 5]")
        if not 0 <= load_lead_s <= 1.0:
            raise ConfigError(f"load_lead_s = {load_lead_s!r}: must be in [0, 1] s")
        if not 0 < load_rate_filter_s <= 1.0:
            raise ConfigError(f"load_rate_filter_s = {load_rate_filter_s!r}: must be in (0, 1] s")
        if not 0 <= reflex_gain <= 5:
            raise ConfigError(f"reflex_gain = {reflex_gain!r}: must be in [0, 5] (0: no reflex)")
        if not (math.isfinite(mu_confidence_sigmas) and 0 <= mu_confidence_sigmas <= 5):
            raise ConfigError(
                f"mu_confidence_sigmas = {mu_confidence_sigmas!r}: must be in [0, 5] (0: mu at the estimate itself)"
            )
        self.mu_confidence_sigmas = mu_confidence_sigmas
        self.reflex_gain = reflex_gain
        self.reflexes = 0
        self.settings = settings
        self.load_lead_s = load_lead_s
        self.load_rate_filter_s = load_rate_filter_s
        self.load_rate_n_per_s = 0.0
        self.initial_grip_force_n = initial_grip_force_n
        self.load_n: float | None = None
        self.friction = FrictionEstimator(min(settings.gain * settings.phi_target, 1.0), prior=mu_prior)
        self._last_load_stamp_ns: int | None = None
        self.transmission = transmission
        self.max_current_a = max_current_a
        self.stale_after_ns = stale_after_ns
        self.late_friction_ns = late_friction_ns
        self.late_estimates = 0  # feedforward: estimates past stale_after_ns that taught mu
        self.grip_force_n = initial_grip_force_n
        self.mu_hat: float | None = None
        self.started = False  # a valid estimate has been seen
        self.guard = OwnGripGuard() if own_grip_guard else None
        self._last_step_stamp_ns: int | None = None

    def current_a(self) -> float:
        """The current for the present grip force, clamped to the drive limit."""
        current = self.transmission.current_for_force_a(self.grip_force_n)
        return min(max(current, -self.max_current_a), self.max_current_a)

    def _hold(self, reason: str) -> Decision:
        return Decision(self.grip_force_n, self.current_a(), False, reason, self.mu_hat)

    def on_estimate(
        self,
        phi: float,
        valid: bool,
        stamp_ns: int,
        tangential_force_n: float,
        now_ns: int,
        normal_force_n: float = math.nan,
        phi_std: float | None = None,
    ) -> Decision:
        """One control step for one slip estimate measured at ``stamp_ns``.

        ``normal_force_n``: the measured normal force at the frame (better than the
        commanded grip for mu_hat during transients); the commanded grip if NaN.
        """
        if not valid or not math.isfinite(phi):
            return self._hold("invalid_estimate")
        age_ns = now_ns - stamp_ns
        if age_ns > self.stale_after_ns:
            # Under the feed-forward law an estimate does not set the grip (the load does,
            # at the force rate): it measures mu from the frame's own phi, load and grip,
            # which stay true however late they come. So a late one still teaches mu,
            # up to late_friction_ns. Measured: when the first load comes, the history
            # estimator falls behind by up to 210 ms for some 15 frames, and with every
            # such estimate held the grip stayed on the prior's 23 N for 0.5 s against
            # the 13.7 N it needs (docs/experiments.md, the real-time demo's settling).
            if not (self.settings.law == "feedforward" and age_ns <= self.late_friction_ns):
                return self._hold("stale_estimate")
            self.late_estimates += 1
        if self._last_step_stamp_ns is not None and stamp_ns <= self._last_step_stamp_ns:
            return self._hold("out_of_order_estimate")
        dt_s = (
            (stamp_ns - self._last_step_stamp_ns) * 1e-9
            if self._last_step_stamp_ns is not None
            else 1.0 / 30.0
        )
        self._last_step_stamp_ns = stamp_ns
        self.started = True
        f_n = normal_force_n if math.isfinite(normal_force_n) and normal_force_n > 0 else self.grip_force_n
        # never grip harder on a phi that only rose because the grip rose (OwnGripGuard)
        if self.guard is not None:
            phi = self.guard.phi(phi, tangential_force_n, f_n)
        s = self.settings
        if s.law == "feedforward":
            # Under the handover, mu at its lower confidence bound (_upper_phi): there
            # phi is poorly observable (a standing small load the floor over-grips, phi
            # ~0.1; the history estimate's phi_std a fifth of phi and more), and the
            # grip the load then ramps onto is the one that bound holds. The weight
            # stays the estimate's own, (phi / phi_std)^2.
            phi_upper = self._upper_phi(phi, phi_std, tangential_force_n)
            mu_measured = friction_estimate(tangential_force_n, phi_upper, f_n)
            if mu_measured is not None and phi >= MIN_PHI_FOR_FRICTION:
                self.mu_hat = self.friction.update(mu_measured, phi, phi_std)
            elif self.friction.mu_hat is not None and self._feedforward_governs(tangential_force_n):
                # Too far below the target to invert (over-gripped, or no load): no
                # measurement of mu, but the error still says which way to go. The
                # normalised law's step on mu_hat lets an over-grip relax at any phi.
                # Only where the feed-forward sets the grip: under the start-up grip's
                # floor a low phi is the floor's doing and says nothing of mu_hat, which
                # would otherwise grow every frame (nothing it moves answers) and let go
                # of the object once the load grows past the floor.
                beta = self.friction.beta
                self.friction.scale(1.0 + beta * (s.phi_target - max(phi_upper, 0.0)) / s.phi_target)
                self.mu_hat = self.friction.mu_hat
            load = self.load_n if self.load_n is not None else tangential_force_n
            target = self._feedforward_target_n(load)
            if target is not None:
                self.grip_force_n = limit_grip_force(target, self.grip_force_n, dt_s, s)
        else:
            self.mu_hat = friction_estimate(tangential_force_n, phi, f_n)
            self.grip_force_n = grip_step(self.grip_force_n, phi, dt_s, s)
        return Decision(self.grip_force_n, self.current_a(), True, None, self.mu_hat)

    def _upper_phi(self, phi: float, phi_std: float | None, load_n: float) -> float:
        """The phi the feed-forward reads mu at. Under the start-up grip's handover
        (``load_n`` below HANDOVER_LOAD_N: the floor over-grips, or just did, so phi is
        far below the target, where one frame says little of mu) and below the target:
        phi plus ``mu_confidence_sigmas`` of its one-sigma error, up to the target itself.
        Elsewhere, and for an estimate without an error, phi: past the handover the
        loop runs near phi_d, where the estimate is sharp and a bound would only hold
        the settled grip above the target's."""
        if phi_std is None or not (math.isfinite(phi_std) and phi_std > 0) or not load_n < HANDOVER_LOAD_N:
            return phi
        return max(phi, min(phi + self.mu_confidence_sigmas * phi_std, self.settings.phi_target))

    def on_gross_slip(self, stamp_ns: int) -> Decision:
        """The reflex: the dot moved, so the object slides. Grip (1 + gain) times harder
        at once (no rate limit, the force ceiling still holds) and take mu_hat down by
        the same factor, since the slip proved it too high."""
        if self.reflex_gain == 0:
            return self._hold("gross_slip_no_reflex")
        self.reflexes += 1
        if self.guard is not None:
            self.guard.reset()  # the contact slid: its earlier state says nothing now
        factor = 1.0 + self.reflex_gain
        self.grip_force_n = min(self.grip_force_n * factor, self.settings.max_grip_force_n)
        self.friction.scale(1.0 / factor)
        if self.mu_hat is not None:
            self.mu_hat /= factor
        self._last_step_stamp_ns = stamp_ns
        return Decision(self.grip_force_n, self.current_a(), True, "gross_slip_reflex", self.mu_hat)

    def _floor_n(self, load_n: float) -> float:
        """The least grip at this load: the start-up grip holds an unloaded object; as
        the load grows it hands over to the feed-forward, which may then grip less."""
        handover = min(max((HANDOVER_LOAD_N - load_n) / (HANDOVER_LOAD_N - HANDOVER_START_N), 0.0), 1.0)
        return max(self.initial_grip_force_n * handover, self.settings.min_grip_force_n)

    def _feedforward_governs(self, load_n: float) -> bool:
        """The feed-forward, not the floor, sets the grip at this load."""
        mu = self.friction.mu_hat
        return mu is not None and feedforward_grip_n(load_n, mu, self.settings.phi_target) > self._floor_n(load_n)

    def _feedforward_target_n(self, load_n: float) -> float | None:
        mu = self.friction.mu_hat
        if mu is None:
            return None
        return max(feedforward_grip_n(load_n, mu, self.settings.phi_target), self._floor_n(load_n))

    def on_load(self, tangential_force_n: float, stamp_ns: int) -> Decision | None:
        """The load at the force rate: the feed-forward step (None for the feedback laws,
        or before any friction is known and no prior is set)."""
        if not math.isfinite(tangential_force_n):
            return None
        previous, self._last_load_stamp_ns = self._last_load_stamp_ns, stamp_ns
        previous_load, self.load_n = self.load_n, tangential_force_n
        if previous is None or previous_load is None or stamp_ns <= previous:
            return None
        dt_s = (stamp_ns - previous) * 1e-9
        # first-order filtered load rate, for the lead: grip ahead of a rising load by
        # the actuator's lag, never release ahead of a falling one
        raw_rate = (tangential_force_n - previous_load) / dt_s
        w = dt_s / (self.load_rate_filter_s + dt_s)
        self.load_rate_n_per_s += w * (raw_rate - self.load_rate_n_per_s)
        if self.settings.law != "feedforward":
            return None
        predicted = tangential_force_n + self.load_lead_s * max(self.load_rate_n_per_s, 0.0)
        target = self._feedforward_target_n(predicted)
        if target is None:
            return None
        self.grip_force_n = limit_grip_force(target, self.grip_force_n, dt_s, self.settings)
        return Decision(self.grip_force_n, self.current_a(), True, None, self.mu_hat)
