"""The mu-free estimate of the slip margin (paper eqs. 7-10 and 19, as corrected).

From the contact radius ``a``, the displacement ``delta`` (measured through the
eccentricity) and the tangential force ``f_l``:

    alpha = 16 G a delta / ((6 - 3 nu) f_l) = [1 - (1 - phi)^(2/3)] / phi

which runs from 2/3 (phi -> 0) to 1 (phi = 1) and is inverted by the physical
root of eq. (8) in its numerically stable form (docs/physics.md). Outside
[2/3, 1] a measurement is not physical; it is flagged, never clamped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from common.physics import Finger, displacement_bracket, offset_of_eccentricity

EccentricityModel = Literal["exact", "linear"]

ALPHA_MIN = 2.0 / 3.0
ALPHA_MAX = 1.0

#: alpha this far below 2/3 is still read as noise around phi = 0.
DEFAULT_ALPHA_TOLERANCE = 0.02
#: below this tangential force (N) alpha is 0/0 and no estimate is made.
DEFAULT_MIN_TANGENTIAL_FORCE_N = 0.02


def alpha_of_phi(phi: float) -> float:
    """alpha(phi) = [1 - (1 - phi)^(2/3)] / phi, with its limit 2/3 at phi = 0."""
    if phi == 0.0:
        return ALPHA_MIN
    return displacement_bracket(phi) / phi


def phi_of_alpha(alpha: float) -> float:
    """The physical root of alpha^3 phi^2 + (1 - 3 alpha^2) phi + (3 alpha - 2) = 0.

    Stable form phi = 2 (3 alpha - 2) / (3 alpha^2 - 1 + (1 - alpha)^(3/2) sqrt(1 + 3 alpha)),
    exact at both ends (phi(2/3) = 0, phi(1) = 1). Defined for alpha <= 1 (the
    discriminant (1 - alpha)^3 (1 + 3 alpha) is negative above); alpha slightly
    below 2/3 gives a slightly negative phi, as measured.
    Raises ValueError for alpha > 1, alpha <= 1/3 (no root) or non-finite alpha.
    """
    if not (math.isfinite(alpha) and 1.0 / 3.0 < alpha <= ALPHA_MAX):
        raise ValueError(f"alpha = {alpha!r}: the slip-margin root needs 1/3 < alpha <= 1")
    root = (1.0 - alpha) ** 1.5 * math.sqrt(1.0 + 3.0 * alpha)
    return 2.0 * (3.0 * alpha - 2.0) / (3.0 * alpha * alpha - 1.0 + root)


def discriminant(alpha: float) -> float:
    """Discriminant of eq. (8), (1 - 3 alpha^2)^2 - 4 alpha^3 (3 alpha - 2)."""
    return (1.0 - 3.0 * alpha**2) ** 2 - 4.0 * alpha**3 * (3.0 * alpha - 2.0)


def paper_roots(alpha: float) -> tuple[float, float]:
    """Both roots as the paper writes them (eqs. 9, 10): for comparison only.

    The first cancels catastrophically near alpha = 2/3; use :func:`phi_of_alpha`.
    """
    b = 1.0 - 3.0 * alpha**2
    sq = math.sqrt(discriminant(alpha))
    return (-b - sq) / (2.0 * alpha**3), (-b + sq) / (2.0 * alpha**3)


def alpha_from_displacement(
    displacement_m: float, contact_radius_m: float, tangential_force_n: float, finger: Finger
) -> float:
    """alpha = 16 G a delta / ((6 - 3 nu) f_l) (eq. 8's definition). Raises ZeroDivisionError at f_l = 0."""
    g, nu = finger.shear_modulus_pa, finger.poisson_ratio
    return 16.0 * g * contact_radius_m * displacement_m / ((6.0 - 3.0 * nu) * tangential_force_n)


def displacement_from_eccentricity(
    ex: float, ey: float, contact_radius_m: float, model: EccentricityModel = "exact"
) -> float:
    """delta from the eccentricity components, metres.

    ``exact``: the disc relation inverted per axis, delta = a hypot(x(ex), x(ey));
    ``linear``: the paper's eq. (18), delta = pi a hypot(ex, ey) / 4.
    Raises ValueError for |e| > 1 or an unknown model.
    """
    if model == "exact":
        return contact_radius_m * math.hypot(offset_of_eccentricity(ex), offset_of_eccentricity(ey))
    if model == "linear":
        return math.pi * contact_radius_m * math.hypot(ex, ey) / 4.0
    raise ValueError(f"eccentricity model {model!r}: must be 'exact' or 'linear'")


def alpha_slope(phi: float) -> float:
    """d alpha / d phi: 1/9 at phi = 0, growing without bound towards phi = 1."""
    if phi < 1e-4:
        return 1.0 / 9.0 + phi * 8.0 / 81.0  # series: alpha = 2/3 + phi/9 + 4 phi^2/81 + ...
    if phi >= 1.0:
        return math.inf
    b = displacement_bracket(phi)
    db = (2.0 / 3.0) * (1.0 - phi) ** (-1.0 / 3.0)
    return (db * phi - b) / (phi * phi)


def phi_uncertainty(
    phi: float,
    alpha: float,
    displacement_m: float,
    tangential_force_n: float,
    displacement_noise_m: float,
    force_noise_n: float,
) -> float:
    """One-sigma error of phi from the noise of delta and f_l, propagated through the inversion.

    sigma_alpha / alpha = hypot(sigma_delta / delta, sigma_f / f_l), and
    sigma_phi = sigma_alpha / (d alpha / d phi), the slope taken at phi - 2 sigma_phi
    (conservative: the curve flattens towards phi = 0). Near phi = 0 the slope is 1/9,
    so small loads (small delta, small f_l) give estimates worth little: this is
    what lets a consumer weigh them (docs/physics.md, "Conditioning").
    """
    if not (displacement_m > 0 and tangential_force_n > 0):
        return math.inf
    sigma_alpha = alpha * math.hypot(displacement_noise_m / displacement_m, force_noise_n / tangential_force_n)
    # The slope at the estimate itself would flatter a bad estimate: a noisy alpha
    # read high lands where the curve is steep. Take it at the low end of the
    # estimate's plausible range, phi - 2 sigma, a few fixed-point steps.
    sigma = sigma_alpha / alpha_slope(max(phi, 0.0))
    for _ in range(4):
        sigma = sigma_alpha / alpha_slope(max(phi - 2.0 * sigma, 0.0))
    return sigma


@dataclass(frozen=True)
class SlipResult:
    """One slip-margin estimate. ``phi`` is NaN when ``valid`` is False; ``phi_std``
    is its one-sigma error (inf when unknown)."""

    phi: float
    alpha: float
    displacement_m: float
    valid: bool
    reason: str | None
    phi_std: float = math.inf

    @property
    def gamma(self) -> float:
        """The slip margin proper, 1 - phi."""
        return 1.0 - self.phi


def _invalid(reason: str, alpha: float = math.nan, displacement_m: float = math.nan) -> SlipResult:
    return SlipResult(math.nan, alpha, displacement_m, False, reason)


def estimate_from_displacement(
    displacement_m: float,
    contact_radius_m: float,
    tangential_force_n: float,
    finger: Finger,
    *,
    min_tangential_force_n: float = DEFAULT_MIN_TANGENTIAL_FORCE_N,
    alpha_tolerance: float = DEFAULT_ALPHA_TOLERANCE,
    displacement_noise_m: float = 0.0,
    force_noise_n: float = 0.0,
) -> SlipResult:
    """phi from a displacement, a contact radius and a tangential force.

    ``displacement_noise_m`` and ``force_noise_n`` (one sigma) give ``phi_std``.

    Invalid (with the reason) for non-finite input, a non-positive radius, a
    force below the floor, alpha below 2/3 - tolerance or alpha above 1.
    """
    values = (displacement_m, contact_radius_m, tangential_force_n)
    if not all(math.isfinite(v) for v in values):
        return _invalid("non_finite_input", displacement_m=displacement_m)
    if contact_radius_m <= 0.0:
        return _invalid("no_contact", displacement_m=displacement_m)
    if tangential_force_n < min_tangential_force_n:
        return _invalid("tangential_force_below_floor", displacement_m=displacement_m)
    alpha = alpha_from_displacement(displacement_m, contact_radius_m, tangential_force_n, finger)
    if alpha < ALPHA_MIN - alpha_tolerance:
        return _invalid("alpha_below_range", alpha, displacement_m)
    if alpha > ALPHA_MAX:
        return _invalid("alpha_above_range", alpha, displacement_m)
    phi = phi_of_alpha(alpha)
    std = phi_uncertainty(phi, alpha, displacement_m, tangential_force_n, displacement_noise_m, force_noise_n)
    return SlipResult(phi, alpha, displacement_m, True, None, std)


def estimate_slip(
    ex: float,
    ey: float,
    contact_radius_m: float,
    tangential_force_n: float,
    finger: Finger,
    eccentricity: EccentricityModel = "exact",
    *,
    min_tangential_force_n: float = DEFAULT_MIN_TANGENTIAL_FORCE_N,
    alpha_tolerance: float = DEFAULT_ALPHA_TOLERANCE,
    displacement_noise_m: float = 0.0,
    force_noise_n: float = 0.0,
) -> SlipResult:
    """phi from the eccentricity (e_x, e_y), the contact radius and the tangential force (eq. 19).

    Never raises for measured data: every failure is an invalid result with a reason.
    """
    if not (math.isfinite(ex) and math.isfinite(ey) and math.isfinite(contact_radius_m)):
        return _invalid("non_finite_input")
    if abs(ex) > 1.0 or abs(ey) > 1.0:
        return _invalid("eccentricity_out_of_range")
    displacement = displacement_from_eccentricity(ex, ey, contact_radius_m, eccentricity)
    return estimate_from_displacement(
        displacement,
        contact_radius_m,
        tangential_force_n,
        finger,
        min_tangential_force_n=min_tangential_force_n,
        alpha_tolerance=alpha_tolerance,
        displacement_noise_m=displacement_noise_m,
        force_noise_n=force_noise_n,
    )
