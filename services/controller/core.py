"""The controller's decisions, free of I/O: when to step the law, when to hold, and
how a grip force becomes a motor current.

Safety rules: an invalid or stale estimate holds the grip force (it is never
lowered on bad data); before the first valid estimate the start-up grip is
commanded; the current is clamped to the drive's limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.control import ControlSettings, friction_estimate, grip_step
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
        self.settings = settings
        self.transmission = transmission
        self.max_current_a = max_current_a
        self.stale_after_ns = stale_after_ns
        self.grip_force_n = initial_grip_force_n
        self.mu_hat: float | None = None
        self.started = False  # a valid estimate has been seen
        self._last_step_stamp_ns: int | None = None

    def current_a(self) -> float:
        """The current for the present grip force, clamped to the drive limit."""
        current = self.transmission.current_for_force_a(self.grip_force_n)
        return min(max(current, -self.max_current_a), self.max_current_a)

    def _hold(self, reason: str) -> Decision:
        return Decision(self.grip_force_n, self.current_a(), False, reason, self.mu_hat)

    def on_estimate(
        self, phi: float, valid: bool, stamp_ns: int, tangential_force_n: float, now_ns: int
    ) -> Decision:
        """One control step for one slip estimate measured at ``stamp_ns``."""
        if not valid or not math.isfinite(phi):
            return self._hold("invalid_estimate")
        if now_ns - stamp_ns > self.stale_after_ns:
            return self._hold("stale_estimate")
        if self._last_step_stamp_ns is not None and stamp_ns <= self._last_step_stamp_ns:
            return self._hold("out_of_order_estimate")
        dt_s = (
            (stamp_ns - self._last_step_stamp_ns) * 1e-9
            if self._last_step_stamp_ns is not None
            else 1.0 / 30.0
        )
        self._last_step_stamp_ns = stamp_ns
        self.started = True
        self.mu_hat = friction_estimate(tangential_force_n, phi, self.grip_force_n)
        self.grip_force_n = grip_step(self.grip_force_n, phi, dt_s, self.settings)
        return Decision(self.grip_force_n, self.current_a(), True, None, self.mu_hat)
