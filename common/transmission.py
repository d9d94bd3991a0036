"""Motor current -> slider force of the 1-DOF gripper: f = I k_t N eta / r.

Shared by the controller (force -> current command) and the simulated rig
(actual current -> force on the finger).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.errors import ConfigError


@dataclass(frozen=True)
class Transmission:
    """DC motor, gearhead and pinion driving the slider.

    Defaults: a motor with k_t 36.9 mN*m/A (the simulated EPOS4's motor data,
    services/motor/objects.py) on a 12:1 gearhead, a 6 mm pinion, 70 %
    efficiency: about 52 N per ampere.
    """

    torque_constant_nm_per_a: float = 0.0369
    gear_ratio: float = 12.0
    pinion_radius_m: float = 0.006
    efficiency: float = 0.7

    def __post_init__(self) -> None:
        for name in ("torque_constant_nm_per_a", "gear_ratio", "pinion_radius_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} = {value!r}: must be a finite number > 0")
        if not 0 < self.efficiency <= 1:
            raise ConfigError(f"efficiency = {self.efficiency!r}: must be in (0, 1]")

    @property
    def newtons_per_amp(self) -> float:
        """Slider force per ampere of motor current, N/A."""
        return self.torque_constant_nm_per_a * self.gear_ratio * self.efficiency / self.pinion_radius_m

    def current_for_force_a(self, grip_force_n: float) -> float:
        """The motor current that gives ``grip_force_n`` at the slider, A."""
        return grip_force_n / self.newtons_per_amp

    def force_for_current_n(self, current_a: float) -> float:
        """The slider force a motor current gives, N."""
        return current_a * self.newtons_per_amp
