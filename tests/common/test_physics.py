"""Contact physics against independent numbers (docs/physics.md, closed forms, quadrature)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.errors import ConfigError
from common.physics import (
    Finger,
    compliance_m_per_n,
    contact_radius_m,
    displacement_m,
    eccentricity_of_offset,
    grip_force_for_radius_n,
    hertz_validity_warning,
    normal_traction_pa,
    offset_of_eccentricity,
    stick_radius_m,
    tangential_traction_pa,
)

PAPER = Finger()


def test_material_constants_match_the_notes():
    assert PAPER.shear_modulus_pa == pytest.approx(16.9e3, rel=2e-3)
    assert PAPER.effective_modulus_pa == pytest.approx(65.0e3, rel=1e-3)


def test_hertz_radius_at_one_newton_is_6_1_mm():
    # independent: a = (3 F R / (4 E/(1 - nu^2)))^(1/3) with the paper's Table I
    expected = (3 * 1.0 * 0.02 * (1 - 0.48**2) / (4 * 50e3)) ** (1 / 3)
    assert contact_radius_m(1.0, PAPER) == pytest.approx(expected, rel=1e-12)
    assert round(contact_radius_m(1.0, PAPER) * 1e3, 1) == 6.1


def test_acrylic_plate_adds_about_1e5_of_the_compliance():
    with_plate = Finger(plate_youngs_modulus_pa=3e9, plate_poisson_ratio=0.37)
    ratio = with_plate.effective_modulus_pa / PAPER.effective_modulus_pa
    assert 1 - ratio == pytest.approx(1.9e-5, rel=0.1)


def test_radius_and_force_are_inverse():
    for f in (0.1, 1.0, 7.3):
        assert grip_force_for_radius_n(contact_radius_m(f, PAPER), PAPER) == pytest.approx(f, rel=1e-12)


def test_validity_ratio_of_the_notes():
    # notes: a/R = 0.31 at 1 N, 0.87 at 22.8 N
    assert contact_radius_m(1.0, PAPER) / PAPER.radius_m == pytest.approx(0.31, abs=0.005)
    assert contact_radius_m(22.8, PAPER) / PAPER.radius_m == pytest.approx(0.87, abs=0.01)
    assert hertz_validity_warning(contact_radius_m(0.5, PAPER), PAPER) is None
    warning = hertz_validity_warning(contact_radius_m(2.0, PAPER), PAPER)
    assert warning is not None and "a/R" in warning


def test_stick_radius_ends():
    assert stick_radius_m(1.0, 0.0) == 1.0
    assert stick_radius_m(1.0, 1.0) == 0.0
    assert stick_radius_m(2.0, 0.875) == pytest.approx(1.0)


def test_tangential_traction_integrates_to_the_load():
    """Erratum 2: the Cattaneo-Mindlin traction carries exactly f_l = phi mu f_g."""
    f_g, mu = 1.0, 0.5
    a = contact_radius_m(f_g, PAPER)
    r = np.linspace(0.0, a, 400_001)[:-1] + a / 800_000  # midpoints
    dr = a / 400_000
    for phi in (0.1, 0.5, 0.9):
        q = np.array([tangential_traction_pa(x, phi, mu, f_g, PAPER) for x in r[::50]])
        total = float(np.sum(q * 2 * np.pi * r[::50]) * dr * 50)
        assert total == pytest.approx(phi * mu * f_g, rel=2e-3)
    p = np.array([normal_traction_pa(x, f_g, PAPER) for x in r[::50]])
    assert float(np.sum(p * 2 * np.pi * r[::50]) * dr * 50) == pytest.approx(f_g, rel=2e-3)


def test_paper_stick_traction_would_not_integrate_to_the_load():
    """The paper's factor (1 - c/a) gives another total: the reason for erratum 2."""
    f_g, mu, phi = 1.0, 0.5, 0.5
    a = contact_radius_m(f_g, PAPER)
    c = stick_radius_m(a, phi)
    p0 = 3 * f_g / (2 * math.pi * a * a)
    r = np.linspace(0, a, 200_001)[:-1] + a / 400_000
    q = mu * p0 * np.sqrt(1 - (r / a) ** 2) * np.where(r <= c, 1 - c / a, 1.0)
    total = float(np.sum(q * 2 * np.pi * r) * a / 200_000)
    assert abs(total - phi * mu * f_g) > 0.05 * phi * mu * f_g


def test_displacement_small_load_slope_is_the_compliance():
    f_g, mu = 1.0, 0.8
    a = contact_radius_m(f_g, PAPER)
    phi = 1e-6
    slope = displacement_m(phi, mu, f_g, PAPER) / (phi * mu * f_g)
    assert slope == pytest.approx(compliance_m_per_n(a, PAPER), rel=1e-5)


def test_displacement_at_gross_slip():
    f_g, mu = 2.0, 0.3
    a = contact_radius_m(f_g, PAPER)
    g, nu = PAPER.shear_modulus_pa, PAPER.poisson_ratio
    assert displacement_m(1.0, mu, f_g, PAPER) == pytest.approx(3 * mu * f_g * (2 - nu) / (16 * g * a))


def _disc_imbalance_by_quadrature(x: float, n: int = 2_000_000) -> float:
    """(area right of the line - area left) / area for a unit disc centred at +x."""
    t = (np.arange(n) + 0.5) / n * 2.0 - 1.0  # abscissa relative to the disc centre
    chord = 2.0 * np.sqrt(1.0 - t * t) * (2.0 / n)
    return float(np.sum(np.sign(t + x) * chord) / math.pi)


@pytest.mark.parametrize("x", [0.0, 0.05, 0.2, 0.3, 0.45, 0.7, 0.95])
def test_exact_eccentricity_matches_quadrature(x):
    assert eccentricity_of_offset(x) == pytest.approx(_disc_imbalance_by_quadrature(x), abs=2e-6)


def test_linear_form_errors_of_the_notes():
    for x, err in ((0.2, 0.007), (0.3, 0.015), (0.45, 0.036)):
        e = eccentricity_of_offset(x)
        assert (4 * x / math.pi - e) / e == pytest.approx(err, abs=0.0008)


@given(st.floats(min_value=-1.0, max_value=1.0))
def test_eccentricity_inverse_round_trip(x):
    assert offset_of_eccentricity(eccentricity_of_offset(x)) == pytest.approx(x, abs=1e-12)


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        contact_radius_m(-1.0, PAPER)
    with pytest.raises(ValueError):
        eccentricity_of_offset(1.5)
    with pytest.raises(ValueError):
        offset_of_eccentricity(float("nan"))
    with pytest.raises(ValueError):
        displacement_m(1.2, 0.5, 1.0, PAPER)
    with pytest.raises(ConfigError, match="poisson_ratio"):
        Finger(poisson_ratio=0.7)
