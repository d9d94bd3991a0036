"""The simulated world with contact memory (``RigModel.contact_model = "memory"``),
open loop: the grip set by the motor current, the load by hand.

Tolerances: the world's row has 2000 springs (services.sim.world.MEMORY_SPRINGS);
the spring row's own errors against the closed forms are in tests/common/test_mdr.py
(at most 2e-5 relative for phi 0.05-0.95, dx / a at phi -> 0). Here the same
figures, plus the slider's grip settling to 1e-6 over the holds.
"""


import numpy as np
import pytest

from common.errors import ConfigError
from common.mdr import cattaneo_displacement_m
from common.physics import Finger
from common.vision import analyze_contact
from services.camera.camera import SimCameraConfig
from services.camera.sim_source import render_truth
from services.sim.world import MEMORY_SPRINGS, RigModel, World

FINGER = Finger()
DT = 0.001


def _world(mu: float, grip_n: float, model: str = "memory") -> World:
    return World(RigModel(mu=mu, contact_model=model), initial_grip_force_n=grip_n)


def _hold(world: World, grip_n: float, load_n: float, seconds: float) -> None:
    current = world.model.transmission.current_for_force_a(grip_n)
    for _ in range(round(seconds / DT)):
        world.step(DT, current, load_n)


def _cm(world: World) -> float:
    """Cattaneo-Mindlin at the world's present grip and load."""
    return cattaneo_displacement_m(world.load_n, world.model.mu, world.contact_radius_m, FINGER)


def _masing(peak_n: float, load_n: float, mu: float, a: float) -> float:
    return cattaneo_displacement_m(peak_n, mu, a, FINGER) - 2 * cattaneo_displacement_m((peak_n - load_n) / 2, mu, a, FINGER)


def test_contact_model_is_checked():
    with pytest.raises(ConfigError, match="contact_model"):
        RigModel(contact_model="hysteresis")
    assert RigModel().contact_model == "cattaneo"
    assert _world(0.5, 5.0, "cattaneo").rows is None
    rows = _world(0.5, 5.0).rows
    assert rows is not None and rows.u.shape == (1, MEMORY_SPRINGS)


def test_monotonic_load_matches_the_cattaneo_world():
    """The same monotonic ramp (0 -> 0.9 mu f_g over 3 s) at a held 8 N in both worlds."""
    mu, grip = 0.5, 8.0
    memory, cattaneo = _world(mu, grip), _world(mu, grip, "cattaneo")
    current = memory.model.transmission.current_for_force_a(grip)
    worst = worst_small = 0.0
    for i in range(3000):
        load = 0.9 * mu * grip * (i + 1) / 3000
        memory.step(DT, current, load)
        cattaneo.step(DT, current, load)
        assert memory.grip_force_n == cattaneo.grip_force_n
        error = abs(memory.displacement_m / cattaneo.displacement_m - 1.0)
        if cattaneo.phi >= 0.05:
            worst = max(worst, error)
        else:
            worst_small = max(worst_small, error)
    assert memory.rows is not None
    dx = memory.rows._dx
    assert worst < 1e-4
    assert worst_small < dx / memory.contact_radius_m
    print(f"memory vs cattaneo world, monotonic: {worst:.2e} relative at phi >= 0.05, "
          f"{worst_small:.2e} below (bound dx/a {dx / memory.contact_radius_m:.2e})")


def test_load_cycle_at_a_held_grip_follows_masing():
    mu, grip = 0.5, 8.0
    w = _world(mu, grip)
    a = w.contact_radius_m
    peak = 2.8  # phi 0.7
    _hold(w, grip, peak, 0.05)
    d_peak = w.displacement_m
    assert d_peak == pytest.approx(_cm(w), rel=1e-4)
    _hold(w, grip, 1.0, 0.05)  # partly down
    d_down = w.displacement_m
    assert d_down == pytest.approx(_masing(peak, 1.0, mu, a), rel=1e-4)
    assert w.displacement_m > 1.2 * _cm(w)  # the memoryless model forgets the peak
    _hold(w, grip, peak, 0.05)  # up again: the loop closes
    assert w.displacement_m == pytest.approx(d_peak, rel=1e-4)
    print(f"held grip cycle: at 1.0 N {d_down:.6e} m (Masing {_masing(peak, 1.0, mu, a):.6e}, "
          f"CM {cattaneo_displacement_m(1.0, mu, a, FINGER):.6e}), back at the peak "
          f"{w.displacement_m:.6e} m against {d_peak:.6e}")


def test_grip_raised_then_lowered_at_a_constant_load():
    mu, load = 0.5, 1.2
    w = _world(mu, 4.0)
    _hold(w, 4.0, load, 0.05)
    before = w.displacement_m
    assert before == pytest.approx(_cm(w), rel=1e-4)
    _hold(w, 12.0, load, 0.3)  # raised: no spring moves, delta stays while a grows
    assert w.grip_force_n == pytest.approx(12.0, rel=1e-6)
    assert w.displacement_m == pytest.approx(before, rel=1e-12)
    assert _cm(w) < 0.7 * before
    _hold(w, 4.0, load, 0.3)  # lowered: the rim slides, back to the monotonic state
    assert w.grip_force_n == pytest.approx(4.0, rel=1e-6)
    assert w.displacement_m == pytest.approx(before, rel=1e-4)
    _hold(w, 3.0, load, 0.3)  # lower still: delta grows to Cattaneo-Mindlin of the new grip
    assert w.displacement_m > before
    assert w.displacement_m == pytest.approx(_cm(w), rel=1e-4)


def test_gross_slip_saturates_and_the_contact_remembers_the_slide():
    mu, grip = 0.5, 4.0
    memory, cattaneo = _world(mu, grip), _world(mu, grip, "cattaneo")
    for w in (memory, cattaneo):
        _hold(w, grip, 1.9, 0.05)
        _hold(w, grip, 2.05, 0.01)  # past mu f_g = 2 N: the object slides
        assert w.sliding and w.gross_slip_events == 1
    # while sliding the camera sees the phi = 1 displacement, as in the cattaneo world
    assert memory.displacement_m == pytest.approx(cattaneo.displacement_m, rel=1e-5)
    assert memory.rows is not None and memory.rows.sliding[0]
    for w in (memory, cattaneo):
        _hold(w, grip, 1.0, 0.2)  # the load drops below mu_k f_g: the object stops and sticks
        assert not w.sliding and w.slip_m > 0
    assert memory.slip_m == cattaneo.slip_m
    a = memory.contact_radius_m
    full = cattaneo_displacement_m(2 * mu * grip, mu, a, FINGER)  # the phi = 1 value
    expected = full - 2 * cattaneo_displacement_m((mu * grip - 1.0) / 2, mu, a, FINGER)
    assert memory.displacement_m == pytest.approx(expected, rel=1e-4)
    assert memory.displacement_m > 1.5 * cattaneo.displacement_m


def _truth(w: World) -> object:
    class Truth:
        contact_radius_m = w.contact_radius_m
        displacement_m = w.displacement_m
        object_slip_m = w.slip_m
    return Truth()


def test_camera_sees_delta_stay_while_the_grip_rises():
    """Frames of the simulated camera of the memory world, the grip stepped by the
    motor current at a constant load: the contact grows and its centre stays put
    relative to the dot, where the memoryless world would draw it a third closer."""
    config = SimCameraConfig(pixels_per_m=3500.0, noise_std=2.0, blur_px=0.8, seed=3)
    rng = np.random.default_rng(3)
    w = _world(0.5, 2.0)
    _hold(w, 2.0, 0.6, 0.05)
    seen = []
    for grip in (2.0, 3.0, 4.5, 6.0):
        _hold(w, grip, 0.6, 0.3)
        m = analyze_contact(render_truth(_truth(w), config, rng))
        offset_m = (m.centroid_px[1] - m.dot_px[1]) / config.pixels_per_m
        seen.append((w.contact_radius_m, m.contact_radius_px / config.pixels_per_m, offset_m, _cm(w)))
    truth_delta = w.displacement_m
    for a, a_seen, offset, _ in seen:
        assert a_seen == pytest.approx(a, rel=0.02)
        assert offset == pytest.approx(truth_delta, abs=0.3 / config.pixels_per_m)  # 0.3 px
    assert seen[-1][0] > 1.3 * seen[0][0]
    assert seen[-1][3] < 0.7 * truth_delta
    print("grip up at 0.6 N, camera offset (m) against CM:",
          ", ".join(f"a {a * 1e3:.2f} mm: {o:.3e} vs {cm:.3e}" for a, _, o, cm in seen))
