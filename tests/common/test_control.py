"""The grip-force laws: sign, limits, and the loop behaviour docs/physics.md predicts."""

import pytest

from common.control import (
    ControlSettings,
    LawName,
    friction_estimate,
    grip_step,
    limit_grip_force,
    normalized_step,
    paper_step,
)
from common.errors import ConfigError


def test_corrected_sign_grips_more_when_phi_is_above_target():
    assert paper_step(1.0, 0.4, 0.2, 0.3) == pytest.approx(1.06)
    assert paper_step(1.0, 0.1, 0.2, 0.3) == pytest.approx(0.97)
    assert normalized_step(2.0, 0.4, 0.2, 2.5) == pytest.approx(3.0)


def _settling_time_s(law, gain, mu, f_l0=1.37, f_l1=2.74, period_s=0.04):
    """Quasi-static loop after the load doubles: time until |phi - 0.2| < 0.02."""
    s = ControlSettings(law=law, gain=gain, max_rate_n_per_s=1e6, max_grip_force_n=1e3)
    f_g = f_l0 / (mu * 0.2)
    for n in range(10_000):
        phi = f_l1 / (mu * f_g)
        if abs(phi - 0.2) < 0.02:
            return n * period_s
        f_g = grip_step(f_g, phi, period_s, s)
    return float("inf")


def test_paper_law_settling_times_of_the_notes():
    assert _settling_time_s("paper", 0.3, 1.0) == pytest.approx(12, abs=0.5)
    assert _settling_time_s("paper", 0.3, 0.8) == pytest.approx(15, abs=0.5)
    assert _settling_time_s("paper", 0.3, 0.5) == pytest.approx(24, abs=0.5)
    assert _settling_time_s("paper", 0.3, 0.3) > 34


def test_normalized_law_rate_is_independent_of_mu():
    times = {mu: _settling_time_s("normalized", 2.5, mu) for mu in (0.3, 0.5, 0.8, 1.0)}
    assert len(set(times.values())) == 1
    assert times[0.3] <= 0.2


def test_limits():
    s = ControlSettings(min_grip_force_n=0.5, max_grip_force_n=5.0, max_rate_n_per_s=10.0)
    assert limit_grip_force(9.0, 1.0, 0.04, s) == pytest.approx(1.4)  # rate
    assert limit_grip_force(0.0, 0.6, 1.0, s) == 0.5  # floor
    assert limit_grip_force(6.0, 4.9, 1.0, s) == 5.0  # ceiling


def test_friction_estimate():
    assert friction_estimate(1.37, 0.2, 22.8) == pytest.approx(0.3, rel=2e-3)
    assert friction_estimate(1.0, 0.0, 1.0) is None


@pytest.mark.parametrize(
    "kwargs",
    [{"law": "pid"}, {"phi_target": 1.2}, {"gain": -1}, {"min_grip_force_n": 5, "max_grip_force_n": 1}],
)
def test_bad_settings_are_named(kwargs):
    with pytest.raises(ConfigError, match=next(iter(kwargs))):
        ControlSettings(**kwargs)


def test_release_is_slower_than_grip():
    s = ControlSettings(max_rate_n_per_s=200.0, max_release_rate_n_per_s=50.0)
    assert limit_grip_force(20.0, 10.0, 0.01, s) == pytest.approx(12.0)
    assert limit_grip_force(0.0, 10.0, 0.01, s) == pytest.approx(9.5)


def test_friction_estimator_weights_by_conditioning():
    from common.control import FrictionEstimator

    f = FrictionEstimator(beta=0.1, prior=0.3, prior_phi=0.1)
    assert f.mu_hat == pytest.approx(0.3) and f.measurements == 0
    f.update(1.0, phi=0.02)  # ill-conditioned: barely moves the estimate
    assert f.mu_hat is not None and f.mu_hat < 0.32
    for _ in range(60):
        f.update(0.5, phi=0.2)
    assert f.mu_hat == pytest.approx(0.5, rel=0.01)
    with pytest.raises(ValueError):
        f.update(-1.0, phi=0.2)


def test_own_grip_guard_bounds_a_phi_that_rose_with_the_grip() -> None:
    from common.control import OwnGripGuard

    guard = OwnGripGuard()
    assert guard.phi(0.5, 2.0, 10.0) == 0.5  # the reference
    # the grip doubled at the same load: physics allows phi 0.25, the estimate said 0.9
    assert guard.phi(0.9, 2.0, 20.0) == pytest.approx(0.25)
    assert guard.bounded == 1
    # a phi that falls passes, and so does one that rises with the load
    assert guard.phi(0.2, 2.0, 20.0) == 0.2
    assert guard.phi(0.4, 3.0, 20.0) == 0.4
    # the grip let go at that load: phi may rise as far as physics says, no further
    assert guard.phi(0.9, 3.0, 12.0) == pytest.approx(0.4 * 20.0 / 12.0)


@pytest.mark.parametrize("law", ["paper", "normalized", "feedforward"])
def test_a_controller_does_not_grip_harder_because_it_gripped_harder(law: LawName) -> None:
    """A contact with memory (MDR) at a constant load, read by the per-frame inversion,
    which takes the displacement a grip increase leaves behind for approaching slip.
    The grip must settle at f_l / (mu phi_d), not run away."""
    from common.estimation import estimate_from_displacement
    from common.mdr import SpringRows
    from common.physics import Finger, contact_radius_m
    from common.transmission import Transmission
    from services.controller.core import GripController

    finger, mu, f_l = Finger(), 0.5, 2.0
    contact = SpringRows(finger, [mu], springs=2000)
    gain = {"paper": 3.0, "normalized": 2.0, "feedforward": 2.0}[law]
    c = GripController(ControlSettings(law=law, gain=gain), Transmission(), initial_grip_force_n=10.0,
                       mu_prior=None, own_grip_guard=True)
    f_g, stamp, grips = 10.0, 0, []
    for _ in range(400):
        stamp += 40_000_000
        a = contact_radius_m(f_g, finger)
        delta = contact.step(a, f_l)[0]
        r = estimate_from_displacement(delta, a, f_l, finger)
        d = c.on_estimate(r.phi, r.valid, stamp, f_l, stamp, normal_force_n=f_g)
        f_g = d.grip_force_n
        grips.append(f_g)
    ideal = f_l / (mu * 0.2)
    assert abs(grips[-1] - ideal) < 0.1 * ideal, (law, grips[-1], max(grips))
    assert max(grips) < 1.3 * ideal, (law, max(grips))
    assert c.guard is not None and c.guard.bounded > 0  # the inversion did read the grip increase as slip
