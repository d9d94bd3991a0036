"""The simulated world: Hertz grip from the slider, Cattaneo-Mindlin state, gross slip."""

import dataclasses
import math

import pytest

from common.errors import ConfigError
from common.physics import Finger, contact_radius_m, displacement_m
from services.sim.world import LoadProfile, RigModel, World


def _hold(world, force_n, load_n, seconds, dt=0.001):
    current = world.model.transmission.current_for_force_a(force_n)
    for _ in range(int(seconds / dt)):
        world.step(dt, current, load_n)


def test_slider_settles_at_the_motor_force_and_hertz_radius():
    w = World(RigModel(mu=0.5), initial_grip_force_n=1.0)
    _hold(w, 10.0, 0.0, 0.5)
    assert w.grip_force_n == pytest.approx(10.0, rel=1e-3)
    assert w.contact_radius_m == pytest.approx(contact_radius_m(10.0, Finger()), rel=1e-3)
    assert math.sqrt(w.model.finger.radius_m * w.indentation_m) == pytest.approx(w.contact_radius_m, rel=1e-3)


def test_stuck_state_is_cattaneo_mindlin():
    w = World(RigModel(mu=0.5), initial_grip_force_n=8.0)
    _hold(w, 8.0, 2.0, 0.3)
    assert not w.sliding
    assert w.phi == pytest.approx(2.0 / (0.5 * 8.0), rel=1e-3)
    assert w.displacement_m == pytest.approx(displacement_m(0.5, 0.5, 8.0, Finger()), rel=2e-3)
    assert w.wrench()[0] == pytest.approx((0.0, 2.0, -w.grip_force_n))


def test_gross_slip_when_load_exceeds_friction_and_sticks_again():
    w = World(RigModel(mu=0.5), initial_grip_force_n=4.0)
    _hold(w, 4.0, 2.5, 0.2)  # 2.5 N >= 0.5 * 4 N
    assert w.sliding and w.gross_slip_events == 1 and w.slip_m > 0
    _hold(w, 20.0, 2.5, 0.5)  # grip hard: the object stops and sticks
    assert not w.sliding
    stopped_at = w.slip_m
    _hold(w, 20.0, 2.5, 0.2)
    assert w.slip_m == stopped_at  # stuck: no further slip
    assert w.phi < 1


def test_load_profile():
    p = LoadProfile.parse("0:0, 1:0, 1.2:1.0, 3:1.0")
    assert p.at(-1) == 0 and p.at(1.1) == pytest.approx(0.5) and p.at(10) == 1.0
    assert p.steps() == [(1.0, 1.2, 1.0)]
    for bad in ("0:0,x:1", "2:0,1:1", "0:-1"):
        with pytest.raises(ConfigError):
            LoadProfile.parse(bad)


def test_load_profile_from_a_file(tmp_path):
    """'@FILE': a profile too long for one command-line argument (Linux: 128 kB)."""
    path = tmp_path / "profile.txt"
    path.write_text("0:0\n1:0\n1.2:1.0, 3:1.0\n")
    assert LoadProfile.parse(f"@{path}") == LoadProfile.parse("0:0,1:0,1.2:1,3:1")
    with pytest.raises(ConfigError, match="missing.txt"):
        LoadProfile.parse(f"@{tmp_path / 'missing.txt'}")


def test_the_realtime_runner_passes_a_long_profile_as_a_file(tmp_path):
    from services.sim.realtime import _rig_args
    from services.sim.scenario_config import load_scenario

    points = tuple((i * 0.05, round(1 + (i % 7) * 0.1, 4)) for i in range(40_000))  # ~400 kB
    scn = load_scenario("demo")
    scn = dataclasses.replace(scn, load=LoadProfile(points))
    args = _rig_args(scn, tmp_path / "logs")
    value = args[args.index("--load-profile") + 1]
    assert value.startswith("@") and len(value) < 4096
    assert LoadProfile.parse(value) == LoadProfile.parse(LoadProfile(points).text())
    assert max(abs(a[0] - b[0]) for a, b in zip(LoadProfile.parse(value).points, points, strict=True)) < 1e-6
    short = _rig_args(dataclasses.replace(scn, load=LoadProfile(points[:3])), tmp_path / "x")
    assert short[short.index("--load-profile") + 1] == LoadProfile(points[:3]).text()


def test_model_validation():
    with pytest.raises(ConfigError, match="mu"):
        RigModel(mu=0.0)
    with pytest.raises(ConfigError, match="mu_kinetic"):
        RigModel(mu=0.3, mu_kinetic=0.5)


def test_settling_never_when_still_out_of_band_at_the_end():
    from services.sim.summary import _settling

    t = [0.0, 1.0, 2.0, 3.0]
    assert _settling(t, [0.4, 0.3, 0.21, 0.2], 0.0, 3.0, 0.2) == 1.0
    assert _settling(t, [0.4, 0.3, 0.25, 0.24], 0.0, 3.0, 0.2) is None
    assert _settling(t, [0.2, 0.2, 0.2, 0.2], 0.0, 3.0, 0.2) == 0.0


def _plain_step(w: World, dt_s: float, current_a: float, load_n: float) -> None:
    """World.step as it was written before its sub-steps moved to local variables
    (f45c1a6): every quantity read from and written to the attributes. The reference
    the fast step must equal to the bit."""
    if dt_s <= 0:
        return
    w.load_n = max(load_n, 0.0)
    m = w.model
    motor_force = m.transmission.force_for_current_n(current_a)
    n = max(1, math.ceil(dt_s / 2.5e-4))
    h = dt_s / n
    for _ in range(n):
        accel = (motor_force - w.grip_force_n - m.slider_damping_n_s_per_m * w.velocity_m_s) / m.slider_mass_kg
        w.velocity_m_s += accel * h
        w.position_m += w.velocity_m_s * h
        w.indentation_m = max(w.position_m, 0.0)
        f_g = w.grip_force_n
        if not w.sliding and w.load_n >= m.mu * f_g and w.load_n > 0:
            w.sliding = True
            w.gross_slip_events += 1
        if w.sliding:
            accel = (w.load_n - m.mu_k * f_g) / m.object_mass_kg
            w.slip_velocity_m_s += accel * h
            if w.slip_velocity_m_s <= 0.0:
                w.slip_velocity_m_s = 0.0
                if w.load_n < m.mu * f_g:
                    w.sliding = False
            w.slip_m += w.slip_velocity_m_s * h
    w.time_s += dt_s


def _state(w: World) -> tuple[object, ...]:
    return (w.position_m, w.velocity_m_s, w.indentation_m, w.grip_force_n, w.slip_m,
            w.slip_velocity_m_s, w.sliding, w.gross_slip_events, w.time_s, w.phi, w.wrench())


def test_the_step_equals_the_plain_step_to_the_bit():
    # steps of the real-time sim (1 ms, late ones, a stall), the grip pulsed so that
    # the object slides, sticks and slides again, and out of contact (d = 0)
    import random

    rnd = random.Random(5)
    fast, plain = World(RigModel(mu=0.5), 1e-3), World(RigModel(mu=0.5), 1e-3)
    for i in range(6000):
        dt = rnd.choice([0.001, 0.001, 0.0011, 0.0003, 0.0025, 0.0])
        current = rnd.uniform(0.0, 3.0) if i % 500 < 250 else rnd.uniform(-0.5, 0.3)
        load = max(0.0, 5 * math.sin(i / 700.0) + rnd.uniform(-0.5, 3.0))
        fast.step(dt, current, load)
        _plain_step(plain, dt, current, load)
        assert _state(fast) == _state(plain), f"step {i}"
    assert fast.gross_slip_events > 5 and fast.indentation_m >= 0.0


def _plain_at(profile: LoadProfile, t_s: float) -> float:
    """LoadProfile.at as a walk over the segments (before its bisection, f45c1a6)."""
    pts = profile.points
    if t_s <= pts[0][0]:
        return pts[0][1]
    for (t0, f0), (t1, f1) in zip(pts, pts[1:], strict=False):
        if t_s < t1:
            return f0 if t1 == t0 else f0 + (f1 - f0) * (t_s - t0) / (t1 - t0)
    return pts[-1][1]


def test_load_profile_at_equals_the_walk_over_its_segments():
    import random

    rnd = random.Random(1)
    points, t = [], 0.0
    for _ in range(300):
        t += rnd.choice([0.0, 0.01, 0.5])  # steps (two points at one time) too
        points.append((t, rnd.uniform(0.0, 5.0)))
    for profile in (LoadProfile.parse("0:0,4:0,4.2:1.37,12:1.37,12.2:2.74"), LoadProfile(((1.0, 2.0),)),
                    LoadProfile(tuple(points))):
        times = [p[0] for p in profile.points]
        for t_s in [rnd.uniform(-1.0, times[-1] + 1.0) for _ in range(2000)] + times + [math.nan]:
            got, want = profile.at(t_s), _plain_at(profile, t_s)
            assert got == want or (math.isnan(got) and math.isnan(want)), t_s
    assert LoadProfile(tuple(points)) == LoadProfile(tuple(points))  # the times are no part of equality
