"""Contact mechanics of an elastic hemisphere on a rigid plate (Hertz, Cattaneo-Mindlin).

The forms here follow ``docs/physics.md``, not the paper where they
differ: the effective modulus adds compliances (erratum 1), the stick-zone
traction is Cattaneo-Mindlin's (erratum 2), and the displacement bracket is
``1 - (1 - phi)^(2/3)`` (erratum 3).

Symbols: ``a`` contact radius, ``c`` stick radius, ``phi = f_l / (mu f_g)`` the
tangential force coefficient (the paper's slip margin Phi; the margin proper is
``gamma = 1 - phi``), ``delta`` the tangential displacement of the contact
centre relative to the stuck dot. SI units throughout.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from common.errors import ConfigError

log = logging.getLogger(__name__)

#: Hertz theory assumes a << R; past this ratio the simulator warns (docs/physics.md).
HERTZ_VALIDITY_RATIO = 0.3


@dataclass(frozen=True)
class Finger:
    """The elastic finger and the plate it touches. Defaults: the paper's Table I.

    The plate defaults to rigid (acrylic at about 3 GPa adds about 1e-5 of the
    compliance of a 50 kPa gel, so it does not matter).
    """

    youngs_modulus_pa: float = 50e3
    poisson_ratio: float = 0.48
    radius_m: float = 0.02
    plate_youngs_modulus_pa: float = math.inf
    plate_poisson_ratio: float = 0.37

    def __post_init__(self) -> None:
        _check_range("youngs_modulus_pa", self.youngs_modulus_pa, 1.0, 1e12)
        _check_range("poisson_ratio", self.poisson_ratio, 0.0, 0.5)
        _check_range("radius_m", self.radius_m, 1e-4, 10.0)
        if not self.plate_youngs_modulus_pa > 0:
            raise ConfigError(
                f"plate_youngs_modulus_pa = {self.plate_youngs_modulus_pa!r}: must be > 0 (inf for rigid)"
            )
        _check_range("plate_poisson_ratio", self.plate_poisson_ratio, 0.0, 0.5)

    @property
    def shear_modulus_pa(self) -> float:
        """G = E / (2 (1 + nu)) of the finger."""
        return self.youngs_modulus_pa / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def effective_modulus_pa(self) -> float:
        """E* with 1/E* = (1 - nu1^2)/E1 + (1 - nu2^2)/E2 (compliances add)."""
        compliance = (1.0 - self.poisson_ratio**2) / self.youngs_modulus_pa
        compliance += (1.0 - self.plate_poisson_ratio**2) / self.plate_youngs_modulus_pa
        return 1.0 / compliance


def _check_range(name: str, value: float, low: float, high: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
        raise ConfigError(f"{name} = {value!r}: must be a finite number in [{low:g}, {high:g}]")


def contact_radius_m(grip_force_n: float, finger: Finger) -> float:
    """Hertz contact radius a = (3 f_g R / (4 E*))^(1/3), metres.

    Raises ValueError for a negative or non-finite force.
    """
    if not (math.isfinite(grip_force_n) and grip_force_n >= 0.0):
        raise ValueError(f"grip_force_n = {grip_force_n!r}: must be finite and >= 0")
    return (3.0 * grip_force_n * finger.radius_m / (4.0 * finger.effective_modulus_pa)) ** (1.0 / 3.0)


def grip_force_for_radius_n(contact_radius_m: float, finger: Finger) -> float:
    """Inverse of :func:`contact_radius_m`: the normal force that gives radius a, newtons."""
    if not (math.isfinite(contact_radius_m) and contact_radius_m >= 0.0):
        raise ValueError(f"contact_radius_m = {contact_radius_m!r}: must be finite and >= 0")
    return 4.0 * finger.effective_modulus_pa * contact_radius_m**3 / (3.0 * finger.radius_m)


def peak_pressure_pa(grip_force_n: float, finger: Finger) -> float:
    """Hertz peak pressure p0 = 3 f_g / (2 pi a^2), pascals (0 at zero force)."""
    a = contact_radius_m(grip_force_n, finger)
    return 0.0 if a == 0.0 else 3.0 * grip_force_n / (2.0 * math.pi * a * a)


def hertz_validity_warning(contact_radius_m: float, finger: Finger) -> str | None:
    """A warning text when a/R exceeds :data:`HERTZ_VALIDITY_RATIO`, else None."""
    ratio = contact_radius_m / finger.radius_m
    if ratio > HERTZ_VALIDITY_RATIO:
        return (
            f"a/R = {ratio:.2f} exceeds {HERTZ_VALIDITY_RATIO}: Hertz theory (a << R) "
            "is stretched; estimates lose accuracy"
        )
    return None


def _check_phi(phi: float) -> None:
    if not (math.isfinite(phi) and 0.0 <= phi <= 1.0):
        raise ValueError(f"phi = {phi!r}: must be in [0, 1] (phi >= 1 is gross slip)")


def stick_radius_m(contact_radius_m: float, phi: float) -> float:
    """Radius of the stick zone c = a (1 - phi)^(1/3), metres (eq. 3)."""
    _check_phi(phi)
    return contact_radius_m * (1.0 - phi) ** (1.0 / 3.0)


def displacement_bracket(phi: float) -> float:
    """1 - (1 - phi)^(2/3), computed without cancellation at small phi."""
    _check_phi(phi)
    if phi == 1.0:
        return 1.0
    return -math.expm1((2.0 / 3.0) * math.log1p(-phi))


def displacement_m(phi: float, mu: float, grip_force_n: float, finger: Finger) -> float:
    """Tangential displacement delta of Cattaneo-Mindlin, metres (eq. 5, corrected).

    delta = 3 mu f_g (2 - nu) / (16 G a) [1 - (1 - phi)^(2/3)], a from Hertz.
    Raises ValueError for phi outside [0, 1], mu <= 0 or f_g <= 0.
    """
    if not (mu > 0 and grip_force_n > 0):
        raise ValueError(f"mu = {mu!r}, grip_force_n = {grip_force_n!r}: both must be > 0")
    a = contact_radius_m(grip_force_n, finger)
    nu, g = finger.poisson_ratio, finger.shear_modulus_pa
    return 3.0 * mu * grip_force_n * (2.0 - nu) / (16.0 * g * a) * displacement_bracket(phi)


def compliance_m_per_n(contact_radius_m: float, finger: Finger) -> float:
    """Small-load tangential compliance delta / f_l -> (2 - nu) / (8 G a), m/N.

    The slope a compliance calibration measures (docs/physics.md, "Conditioning").
    """
    return (2.0 - finger.poisson_ratio) / (8.0 * finger.shear_modulus_pa * contact_radius_m)


def normal_traction_pa(r_m: float, grip_force_n: float, finger: Finger) -> float:
    """Hertz pressure p(r) = p0 sqrt(1 - r^2/a^2) inside the contact, 0 outside (eq. 2)."""
    a = contact_radius_m(grip_force_n, finger)
    if a == 0.0 or abs(r_m) >= a:
        return 0.0
    return peak_pressure_pa(grip_force_n, finger) * math.sqrt(1.0 - (r_m / a) ** 2)


def tangential_traction_pa(r_m: float, phi: float, mu: float, grip_force_n: float, finger: Finger) -> float:
    """Cattaneo-Mindlin shear traction q(r), pascals (erratum 2).

    q = mu p0 [sqrt(1 - r^2/a^2) - (c/a) sqrt(1 - r^2/c^2)] in the stick zone r <= c,
    q = mu p0 sqrt(1 - r^2/a^2) in the slip annulus c < r <= a, 0 outside.
    """
    a = contact_radius_m(grip_force_n, finger)
    if a == 0.0 or abs(r_m) >= a:
        return 0.0
    c = stick_radius_m(a, phi)
    q = mu * peak_pressure_pa(grip_force_n, finger) * math.sqrt(1.0 - (r_m / a) ** 2)
    if abs(r_m) < c:
        q -= mu * peak_pressure_pa(grip_force_n, finger) * (c / a) * math.sqrt(1.0 - (r_m / c) ** 2)
    return q


def eccentricity_of_offset(x: float) -> float:
    """Area imbalance of a disc whose centre is offset by x = delta/a from the dividing line.

    e = (2/pi) [asin x + x sqrt(1 - x^2)], exact (eqs. 16-17); odd in x.
    Raises ValueError for |x| > 1 (the dot outside the contact).
    """
    if not (math.isfinite(x) and abs(x) <= 1.0):
        raise ValueError(f"offset ratio x = {x!r}: must be in [-1, 1]")
    return (2.0 / math.pi) * (math.asin(x) + x * math.sqrt(1.0 - x * x))


def offset_of_eccentricity(e: float) -> float:
    """Inverse of :func:`eccentricity_of_offset`: x = delta/a from e, |e| <= 1.

    Newton's method on de/dx = (4/pi) sqrt(1 - x^2), safeguarded by bisection;
    converges to machine precision in a few steps over the useful range.
    """
    if not (math.isfinite(e) and abs(e) <= 1.0):
        raise ValueError(f"eccentricity e = {e!r}: must be in [-1, 1]")
    sign, e = (-1.0 if e < 0 else 1.0), abs(e)
    if e == 1.0:
        return sign
    low, high = 0.0, 1.0
    x = min(math.pi * e / 4.0, 0.999)  # the linear form (eq. 18) is the first guess
    for _ in range(60):
        f = eccentricity_of_offset(x) - e
        if f == 0.0:
            break  # exact: the bracket test below would take it for a bad step and bisect
        if f > 0:
            high = x
        else:
            low = x
        slope = (4.0 / math.pi) * math.sqrt(1.0 - x * x)
        step = f / slope if slope > 0 else math.inf
        x_new = x - step
        if not low < x_new < high:
            x_new = 0.5 * (low + high)
        if abs(x_new - x) <= 1e-16 * max(1.0, x):
            x = x_new
            break
        x = x_new
    return sign * x
