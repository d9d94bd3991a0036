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
