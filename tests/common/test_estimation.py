"""The mu-free inversion: round trips, the discriminant identity, validity flags."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.estimation import (
    alpha_from_displacement,
    alpha_of_phi,
    discriminant,
    displacement_from_eccentricity,
    estimate_from_displacement,
    estimate_slip,
    paper_roots,
    phi_of_alpha,
)
from common.physics import Finger, contact_radius_m, displacement_m, eccentricity_of_offset

PAPER = Finger()


def test_round_trip_phi_delta_alpha_phi_to_1e9():
    """Phi -> delta (physics) -> alpha (measurement) -> Phi, relative 1e-9 on [1e-4, 0.9999]."""
    f_g, mu = 1.3, 0.6
    a = contact_radius_m(f_g, PAPER)
    for phi in np.geomspace(1e-4, 0.9999, 3000):
        delta = displacement_m(phi, mu, f_g, PAPER)
        alpha = alpha_from_displacement(delta, a, phi * mu * f_g, PAPER)
        assert phi_of_alpha(alpha) == pytest.approx(phi, rel=1e-9)


def test_alpha_ends():
    assert alpha_of_phi(0.0) == pytest.approx(2 / 3)
    assert alpha_of_phi(1e-12) == pytest.approx(2 / 3, abs=1e-12)
    assert alpha_of_phi(1.0) == 1.0
    assert phi_of_alpha(2 / 3) == pytest.approx(0.0, abs=1e-15)
    assert phi_of_alpha(1.0) == 1.0


@given(st.floats(min_value=0.34, max_value=1.0))
def test_discriminant_factorises(alpha):
    assert discriminant(alpha) == pytest.approx((1 - alpha) ** 3 * (1 + 3 * alpha), abs=1e-12)


@given(st.floats(min_value=1e-6, max_value=1.0))
def test_inversion_property(phi):
    assert phi_of_alpha(alpha_of_phi(phi)) == pytest.approx(phi, rel=1e-8, abs=1e-13)


@given(st.floats(min_value=0.7, max_value=0.999))
def test_stable_root_is_the_papers_eq9_and_eq10_is_spurious(alpha):
    phi_a, phi_b = paper_roots(alpha)
    assert phi_of_alpha(alpha) == pytest.approx(phi_a, rel=1e-7)
    assert phi_b > 1.0
    # both satisfy the quadratic
    for phi in (phi_a, phi_b):
        assert alpha**3 * phi**2 + (1 - 3 * alpha**2) * phi + 3 * alpha - 2 == pytest.approx(0, abs=1e-9)


def test_paper_form_cancels_near_two_thirds():
    alpha = alpha_of_phi(1e-7)
    stable = phi_of_alpha(alpha)
    naive, _ = paper_roots(alpha)
    assert stable == pytest.approx(1e-7, rel=1e-6)
    assert abs(naive - 1e-7) / 1e-7 > abs(stable - 1e-7) / 1e-7


def test_conditioning_of_the_notes():
    """A 1 % error in delta moves phi by about 0.06 near 0, 0.04 at 0.5, 0.014 at 0.9."""
    for phi, shift in ((1e-4, 0.06), (0.5, 0.04), (0.9, 0.014)):
        moved = phi_of_alpha(min(alpha_of_phi(phi) * 1.01, 1.0))
        assert moved - phi == pytest.approx(shift, abs=0.006)


def test_linear_and_exact_eccentricity_models():
    a = 0.006
    e = eccentricity_of_offset(0.3)
    assert displacement_from_eccentricity(e, 0.0, a, "exact") == pytest.approx(0.3 * a, rel=1e-12)
    assert displacement_from_eccentricity(e, 0.0, a, "linear") == pytest.approx(math.pi * a * e / 4)
    ex, ey = eccentricity_of_offset(0.12), eccentricity_of_offset(-0.2)
    assert displacement_from_eccentricity(ex, ey, a) == pytest.approx(a * math.hypot(0.12, 0.2))
    with pytest.raises(ValueError):
        displacement_from_eccentricity(0.1, 0.1, a, "cubic")  # type: ignore[arg-type]  # an unknown model on purpose


def test_estimate_slip_end_to_end_with_true_constants():
    f_g, mu = 1.0, 0.3
    a = contact_radius_m(f_g, PAPER)
    for phi in (0.1, 0.2, 0.5, 0.9):
        delta = displacement_m(phi, mu, f_g, PAPER)
        e = eccentricity_of_offset(delta / a)
        r = estimate_slip(0.0, e, a, phi * mu * f_g, PAPER)
        assert r.valid and r.reason is None
        assert r.phi == pytest.approx(phi, rel=1e-9)
        assert r.gamma == pytest.approx(1 - phi, rel=1e-9)


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ((float("nan"), 0.0, 0.006, 0.5), "non_finite_input"),
        ((0.1, 0.0, float("inf"), 0.5), "non_finite_input"),
        ((0.1, 0.0, 0.006, 0.001), "tangential_force_below_floor"),
        ((0.001, 0.0, 0.006, 0.5), "alpha_below_range"),
        ((0.9, 0.0, 0.006, 0.05), "alpha_above_range"),
        ((1.2, 0.0, 0.006, 0.5), "eccentricity_out_of_range"),
        ((0.1, 0.0, 0.0, 0.5), "no_contact"),
    ],
)
def test_invalid_estimates_carry_a_reason(args: tuple[float, float, float, float], reason: str) -> None:
    r = estimate_slip(*args, PAPER)
    assert not r.valid
    assert r.reason == reason
    assert math.isnan(r.phi)


def test_alpha_just_below_two_thirds_is_noise_not_clamped():
    a, f_l = 0.006, 0.5
    g, nu = PAPER.shear_modulus_pa, PAPER.poisson_ratio
    delta = (2 / 3 - 0.005) * (6 - 3 * nu) * f_l / (16 * g * a)
    r = estimate_from_displacement(delta, a, f_l, PAPER)
    assert r.valid and r.phi < 0  # reported as measured, not set to 0


def test_phi_uncertainty_grows_at_small_loads():
    from common.estimation import alpha_slope, phi_uncertainty

    assert alpha_slope(0.0) == pytest.approx(1 / 9)
    assert alpha_slope(0.5) == pytest.approx((alpha_of_phi(0.5 + 1e-6) - alpha_of_phi(0.5 - 1e-6)) / 2e-6, rel=1e-5)
    f_g, mu = 8.0, 0.5
    a = contact_radius_m(f_g, PAPER)
    small = phi_uncertainty(0.02, alpha_of_phi(0.02), displacement_m(0.02, mu, f_g, PAPER), 0.08, 1.4e-6, 0.003)
    working = phi_uncertainty(0.2, alpha_of_phi(0.2), displacement_m(0.2, mu, f_g, PAPER), 0.8, 1.4e-6, 0.003)
    assert small > 10 * working
    r = estimate_slip(0.0, eccentricity_of_offset(displacement_m(0.2, mu, f_g, PAPER) / a), a, 0.8, PAPER,
                      displacement_noise_m=1.4e-6, force_noise_n=0.003)
    assert r.phi_std == pytest.approx(working, rel=1e-6)
