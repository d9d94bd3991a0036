"""Controller decisions: step on valid fresh estimates, hold otherwise, clamp the current."""

import pytest

from common.control import ControlSettings
from common.errors import ConfigError
from common.transmission import Transmission
from services.controller.core import GripController

MS = 1_000_000


def _ctl(**kw):
    return GripController(ControlSettings(), Transmission(), initial_grip_force_n=2.0, **kw)


def test_transmission_round_trip_and_scale():
    t = Transmission()
    assert t.newtons_per_amp == pytest.approx(0.0369 * 12 * 0.7 / 0.006)
    assert t.force_for_current_n(t.current_for_force_a(3.3)) == pytest.approx(3.3)


def test_steps_on_valid_estimates_in_the_right_direction():
    c = _ctl()
    up = c.on_estimate(0.5, True, 40 * MS, 0.3, 41 * MS)
    assert up.stepped and up.grip_force_n > 2.0
    down = c.on_estimate(0.0, True, 80 * MS, 0.0, 81 * MS)
    assert down.stepped and down.grip_force_n < up.grip_force_n
    assert up.mu_hat == pytest.approx(0.3 / (0.5 * 2.0))


@pytest.mark.parametrize(
    ("phi", "valid", "stamp_ms", "now_ms", "reason"),
    [
        (0.9, False, 40, 41, "invalid_estimate"),
        (float("nan"), True, 40, 41, "invalid_estimate"),
        (0.9, True, 40, 200, "stale_estimate"),
    ],
)
def test_holds_on_bad_data(phi, valid, stamp_ms, now_ms, reason):
    c = _ctl()
    d = c.on_estimate(phi, valid, stamp_ms * MS, 0.3, now_ms * MS)
    assert not d.stepped and d.hold_reason == reason and d.grip_force_n == 2.0


def test_out_of_order_estimate_is_held():
    c = _ctl()
    c.on_estimate(0.3, True, 80 * MS, 0.3, 81 * MS)
    assert c.on_estimate(0.9, True, 40 * MS, 0.3, 82 * MS).hold_reason == "out_of_order_estimate"


def test_current_is_clamped():
    c = GripController(
        ControlSettings(max_grip_force_n=200), Transmission(), initial_grip_force_n=150, max_current_a=0.5
    )
    assert c.current_a() == 0.5


def test_bad_settings():
    with pytest.raises(ConfigError, match="initial_grip_force_n"):
        GripController(ControlSettings(), Transmission(), initial_grip_force_n=100)
    with pytest.raises(ConfigError, match="efficiency"):
        Transmission(efficiency=1.5)


def test_gross_slip_reflex_grips_harder_at_once_and_lowers_mu_hat():
    c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=5.0,
                       mu_prior=0.5, reflex_gain=0.5)
    d = c.on_gross_slip(40 * MS)
    assert d.grip_force_n == pytest.approx(7.5) and d.hold_reason == "gross_slip_reflex"
    assert c.friction.mu_hat == pytest.approx(0.5 / 1.5)
    off = GripController(ControlSettings(), Transmission(), initial_grip_force_n=5.0, reflex_gain=0.0)
    assert off.on_gross_slip(40 * MS).grip_force_n == 5.0


def test_an_over_grip_relaxes_even_where_phi_cannot_be_inverted():
    """Estimates below the conditioning floor give no mu, but still say 'too much grip':
    mu_hat rises by the normalised step and the feed-forward lets go."""
    c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=5.0,
                       mu_prior=0.14, load_lead_s=0.0)
    for i in range(500):  # a second of load at the force rate: the grip rises to f_l / (mu phi_d)
        c.on_load(1.37, i * 2 * MS)
    start = c.grip_force_n
    assert start == pytest.approx(1.37 / (0.14 * 0.2), rel=1e-6)
    t0 = 500 * 2 * MS
    for i in range(1, 30):
        c.on_estimate(-0.03, True, t0 + i * 40 * MS, 1.37, t0 + i * 40 * MS + MS, normal_force_n=start,
                      phi_std=0.02)
        c.on_load(1.37, t0 + i * 40 * MS + MS)
    assert c.friction.mu_hat is not None and c.friction.mu_hat > 0.14 * 2.5
    assert c.grip_force_n < 0.5 * start


def test_a_low_phi_under_the_start_up_floor_does_not_inflate_mu_hat():
    """0.1 N standing on the contact: the start-up grip's floor holds the grip, so a low
    phi says nothing of mu; mu_hat stays, and the grip follows a load that then grows
    with the mu it had (before, mu_hat grew 1.4 times a frame and the object slid)."""
    c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=5.0,
                       mu_prior=0.3, load_lead_s=0.0)
    for i in range(1, 100):
        t = i * 40 * MS
        c.on_load(0.1, t)
        c.on_estimate(0.02, True, t, 0.1, t + MS, normal_force_n=c.grip_force_n, phi_std=0.01)
    assert c.friction.mu_hat == pytest.approx(0.3)
    assert c.grip_force_n == pytest.approx(5.0 * (0.5 - 0.1) / 0.45)
    t0 = 100 * 40 * MS
    for i in range(500):  # a second of 1 N at the force rate
        c.on_load(1.0, t0 + i * 2 * MS)
    assert c.grip_force_n == pytest.approx(1.0 / (0.3 * 0.2), rel=1e-6)


def _settled_grip(phi_std_rel: float, sigmas: float, mu_read: float = 1.0, load_n: float = 1.0) -> GripController:
    """A feed-forward controller closed on an estimator that reads mu_read with a relative
    error phi_std_rel: phi = f_l / (mu_read f_g), phi_std = phi_std_rel phi, at a steady load."""
    c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=1.0,
                       mu_prior=mu_read, mu_confidence_sigmas=sigmas)
    for i in range(1, 400):
        t = i * 40 * MS
        c.on_load(load_n, t)
        phi = load_n / (mu_read * c.grip_force_n)
        c.on_estimate(phi, True, t, load_n, t + MS, normal_force_n=c.grip_force_n, phi_std=phi_std_rel * phi)
    return c


@pytest.mark.parametrize("rel", [0.02, 0.1, 0.25])
def test_past_the_handover_the_feed_forward_holds_the_estimate_at_the_target(rel):
    """At a load past the start-up grip's handover the loop runs near phi_d, where the
    bound would only hold the settled grip above the target's: phi itself is read."""
    c = _settled_grip(rel, 1.0)
    assert 1.0 / c.grip_force_n == pytest.approx(0.2, rel=1e-3)


def test_under_the_handover_an_uncertain_estimate_holds_more_grip():
    """0.3 N, the floor over-gripping: mu is read at phi + phi_std, up to phi_d."""
    def mu_after(rel, sigmas):
        c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=8.0,
                           mu_prior=1.0, mu_confidence_sigmas=sigmas)
        for i in range(1, 200):
            t = i * 40 * MS
            c.on_load(0.3, t)
            phi = 0.3 / (1.0 * c.grip_force_n)
            c.on_estimate(phi, True, t, 0.3, t + MS, normal_force_n=c.grip_force_n, phi_std=rel * phi)
        return c.friction.mu_hat
    assert mu_after(0.2, 0.0) == pytest.approx(1.0, rel=1e-6)
    assert mu_after(0.2, 1.0) == pytest.approx(1.0 / 1.2, rel=1e-3)
    assert mu_after(0.02, 1.0) == pytest.approx(1.0 / 1.02, rel=1e-3)


def test_an_uncertain_mu_read_at_a_small_load_holds_more_grip_when_the_load_ramps():
    """The residual-load case of issue 13: under a standing 0.3 N the history estimate
    reads mu 1.05 (true 0.8) with phi_std a fifth of phi; the feed-forward then takes
    the ramp with what it read. At mu's lower bound the true phi stays within
    phi_d + 0.05 on the ramp; at the estimate itself it reaches 0.26."""
    true_mu, read_mu, rel = 0.8, 1.05, 0.225
    peaks = {}
    for sigmas in (0.0, 1.0):
        c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=8.0,
                           mu_prior=0.3, load_lead_s=0.0, mu_confidence_sigmas=sigmas)
        peak = 0.0
        for i in range(1, 350):  # 10 s at 0.3 N, then 0.3 -> 1.5 N in 2 s and the first 2 s of a hold
            t_s = i * 0.04
            load = 0.3 if t_s < 10 else min(0.3 + 0.6 * (t_s - 10), 1.5)
            t = int(t_s * 1e9)
            c.on_load(load, t)
            true_phi = load / (true_mu * c.grip_force_n)
            if t_s < 10:  # the estimates of the hold; the ramp meets the grip they left
                phi = load / (read_mu * c.grip_force_n)
                c.on_estimate(phi, True, t, load, t + MS, normal_force_n=c.grip_force_n, phi_std=rel * phi)
            peak = max(peak, true_phi)
        peaks[sigmas] = peak
    assert peaks[0.0] > 0.25  # the failure this guards against
    assert peaks[1.0] <= 0.2 + 0.05


def test_mu_confidence_sigmas_is_checked():
    with pytest.raises(ConfigError, match="mu_confidence_sigmas"):
        GripController(ControlSettings(), Transmission(), mu_confidence_sigmas=-1.0)


def test_a_late_estimate_still_teaches_mu_under_the_feed_forward_law():
    """The feed-forward law's grip follows the load; an estimate only measures mu, from
    the frame's own phi, load and grip, so one past the staleness bound still counts,
    up to ``late_friction_ns``. The paper law, whose step is the estimate's, holds."""
    def feedforward() -> GripController:
        c = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(),
                           initial_grip_force_n=5.0, mu_prior=0.3, load_lead_s=0.0)
        for i in range(500):  # a second at 1.37 N: the grip on the prior's mu
            c.on_load(1.37, i * 2 * MS)
        return c

    c = feedforward()
    on_prior = c.grip_force_n
    assert on_prior == pytest.approx(1.37 / (0.3 * 0.2), rel=1e-6)
    t0 = 1000 * MS
    for i in range(1, 6):  # the true mu is 0.5: phi 0.12 at this grip; each 180 ms late
        stamp = t0 + i * 40 * MS
        d = c.on_estimate(1.37 / (0.5 * on_prior), True, stamp, 1.37, stamp + 180 * MS,
                          normal_force_n=on_prior, phi_std=0.005)
        assert d.stepped and d.hold_reason is None
    assert c.late_estimates == 5
    assert c.friction.mu_hat == pytest.approx(0.5, rel=0.1)
    c.on_load(1.37, t0 + 400 * MS)
    assert c.grip_force_n < on_prior  # on its way to 1.37 / (0.5 * 0.2)

    too_late = feedforward()
    d = too_late.on_estimate(0.12, True, t0, 1.37, t0 + 1100 * MS, normal_force_n=on_prior, phi_std=0.005)
    assert not d.stepped and d.hold_reason == "stale_estimate"
    never = GripController(ControlSettings(law="feedforward", gain=0.5), Transmission(), initial_grip_force_n=5.0,
                           late_friction_ns=0)
    assert never.on_estimate(0.12, True, t0, 1.37, t0 + 180 * MS).hold_reason == "stale_estimate"
    paper = _ctl()
    assert paper.on_estimate(0.5, True, t0, 0.3, t0 + 180 * MS).hold_reason == "stale_estimate"
    with pytest.raises(ConfigError, match="late_friction_ns"):
        _ctl(late_friction_ns=-1)
