"""The template's pieces without a bus: the residual-load compensation against rendered
images, the registrar's choice of frames, the store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import RigSettings, VisionSettings
from common.estimation import estimate_slip
from common.physics import (
    Finger,
    contact_radius_m,
    displacement_m,
    eccentricity_of_offset,
    offset_of_eccentricity,
)
from common.render import render_contact
from common.vision import ContactMeasurement, Template, analyze_contact
from services.estimator import template as tpl
from services.estimator.template import Candidate, RegisteredTemplate, Registrar, TemplateStoreError

RIG = RigSettings()
FINGER, PPM = RIG.finger, RIG.vision.pixels_per_m
GRIP_N, MU = 8.0, 0.5
A_PX = contact_radius_m(GRIP_N, FINGER) * PPM
U = (0.6, 0.8)  # a load direction with both image axes in it


def _image(delta_m: float, rng: int) -> np.ndarray:
    off = (U[0] * delta_m * PPM, U[1] * delta_m * PPM)
    return render_contact(radius_px=A_PX, offset_px=off, noise_sigma=2.0, blur_sigma_px=0.7, rng=rng)


def _loaded_template(f0_n: float) -> RegisteredTemplate:
    """Ten frames of the contact under f0 (its true Cattaneo-Mindlin displacement at MU)."""
    d0 = displacement_m(f0_n / (MU * GRIP_N), MU, GRIP_N, FINGER)
    t = Template.from_frames([_image(d0, k) for k in range(10)])
    return RegisteredTemplate.build(t, tpl.REGISTERED_UNDER_LOAD, 1, (U[0] * f0_n, U[1] * f0_n), RIG)


@pytest.mark.parametrize(("f0_n", "tolerance"), [(0.1, 0.006), (0.3, 0.02)])
def test_the_compensated_template_inverts_right_where_the_plain_one_is_off(f0_n, tolerance):
    reg = _loaded_template(f0_n)
    assert reg.residual_load_n == pytest.approx(f0_n)
    # the small-load form: (2 - nu) f0 / (8 G a0)
    g, nu = FINGER.shear_modulus_pa, FINGER.poisson_ratio
    assert reg.residual_displacement_m == pytest.approx((2 - nu) * f0_n / (8 * g * reg.contact_radius_m))
    for phi in (0.2, 0.4, 0.6, 0.8):
        m = analyze_contact(_image(displacement_m(phi, MU, GRIP_N, FINGER), 100))
        f_l, a_m = phi * MU * GRIP_N, m.contact_radius_px / PPM
        fixed = estimate_slip(*reg.eccentricity(m), a_m, f_l, FINGER)
        plain = estimate_slip(*reg.template.eccentricity(m), a_m, f_l, FINGER)
        assert fixed.valid and abs(fixed.phi - phi) < tolerance, (phi, fixed)
        # without it the contact looks stiffer than it is: phi far too low, or no answer
        assert not plain.valid or plain.phi < phi - 0.05, (phi, plain)


def test_no_residual_load_changes_nothing():
    t = Template.from_frames([_image(0.0, k) for k in range(3)])
    reg = RegisteredTemplate.build(t, tpl.REGISTERED, 1, (0.0, 0.0), RIG)
    m = analyze_contact(_image(1e-3, 7))
    assert reg.eccentricity(m) == reg.relative_eccentricity(m)
    # at the template's own size, with its dot on the centre, eqs. 14-15's difference
    assert reg.eccentricity(m) == pytest.approx(t.eccentricity(m), abs=1e-4)
    assert reg.residual_displacement_m == 0.0


@pytest.mark.parametrize("grip_n", [8.0, 14.0, 28.0])
def test_a_dot_off_the_apex_is_subtracted_in_pixels_at_any_contact_size(grip_n: float) -> None:
    """The contact is centred on the apex and the dot drawn d0 from it: the displacement
    since a template at 5 N is the true one at any grip, where the normalised
    difference of eqs. 14-15 carries d0 (1 - a / a0) of the offset."""
    d0_px = (0.0, 0.3e-3 * PPM)  # 0.3 mm along y: 1.05 px
    a0_px = contact_radius_m(5.0, FINGER) * PPM
    a_px = contact_radius_m(grip_n, FINGER) * PPM
    delta_px = 2.5

    def disc(radius_px: float, delta: float) -> ContactMeasurement:
        return analyze_contact(render_contact(radius_px=radius_px, offset_px=(-d0_px[0], delta - d0_px[1]),
                                              blur_sigma_px=0.8))

    reg = RegisteredTemplate.build(Template.from_frames([render_contact(
        radius_px=a0_px, offset_px=(-d0_px[0], -d0_px[1]), blur_sigma_px=0.8)]), tpl.REGISTERED, 1, (0.0, 0.0), RIG)
    target = disc(a_px, delta_px)
    dx, dy = reg.displacement_px(target)
    assert dy == pytest.approx(delta_px, abs=0.01)
    assert dx == pytest.approx(0.0, abs=0.01)
    # the eccentricity the estimator inverts is that displacement at the target's radius
    a_t = (target.area_px / np.pi) ** 0.5
    assert reg.eccentricity(target)[1] == pytest.approx(eccentricity_of_offset(delta_px / a_t), abs=1e-4)
    # the normalised difference: off by d0 (1 - a / a0) wherever the size changed
    normalised_px = a_t * offset_of_eccentricity(reg.template.eccentricity(target)[1])
    assert normalised_px - delta_px == pytest.approx(-d0_px[1] * (1 - a_t / a0_px), abs=0.02)


def _candidates(loads_n: list[float], moved_px: list[float] | None = None, dt_s: float = 0.04) -> list[Candidate]:
    """A contact under each load along +y at its Cattaneo-Mindlin displacement; the whole
    finger (dot and disc) shifted by ``moved_px`` along x."""
    out = []
    for k, f in enumerate(loads_n):
        d = displacement_m(f / (MU * GRIP_N), MU, GRIP_N, FINGER) if f > 0 else 0.0
        dx = moved_px[k] if moved_px else 0.0
        img = render_contact(radius_px=A_PX, dot_px=(159.5 + dx, 119.5), offset_px=(0.0, d * PPM),
                             noise_sigma=2.0, rng=k)
        out.append(Candidate(k, 1_000_000_000 + int(k * dt_s * 1e9), img, analyze_contact(img), (0.0, f)))
    return out


def _offer_all(r: Registrar, candidates: list[Candidate]):
    for c in candidates:
        reg = r.offer(c)
        if reg is not None:
            return reg
    return None


def test_a_load_that_ramps_from_the_first_frame_registers_below_the_floor_and_still():
    # 0.225 N/s from t = 0 (paper-fig9's first step): the contact moves 0.7 px/s, but only
    # as its load explains, so the first ten frames, below 0.1 N, make the template
    ramp = [0.225 * k * 0.04 for k in range(40)]
    reg = _offer_all(Registrar(10, 0.1, 0.1, 2.0, RIG), _candidates(ramp))
    assert reg is not None and reg.source == tpl.REGISTERED
    assert [c.seq for c in reg.frames] == list(range(10))
    assert reg.mean_force_n[1] == pytest.approx(0.225 * 0.04 * 4.5)


def test_an_unloaded_stretch_shorter_than_the_template_is_taken_when_the_load_comes():
    # 100 frames asked for, 30 unloaded and still, then a load step (the demo's at 4 s,
    # in short): the 30 make the template, not a window averaged across the step
    reg = _offer_all(Registrar(100, 0.1, 0.1, 2.0, RIG), _candidates([0.0] * 30 + [1.37] * 120))
    assert reg is not None and reg.source == tpl.REGISTERED
    assert [c.seq for c in reg.frames] == list(range(30))
    assert "then the contact loaded" in reg.reason
    # fewer than MIN_FRAMES unloaded: nothing early, the wait and then a window under load
    reg = _offer_all(Registrar(20, 0.1, 0.1, 1.0, RIG), _candidates([0.0] * 5 + [0.4] * 60))
    assert reg is not None and reg.source == tpl.REGISTERED_UNDER_LOAD


def test_a_moving_contact_waits_and_a_held_load_is_taken_after_the_wait():
    r = Registrar(5, 0.1, 0.1, 1.0, RIG)
    moving = _candidates([0.0] * 8, moved_px=[0.3 * k for k in range(8)])  # the finger slides along x
    assert _offer_all(r, moving) is None and r.state == "waiting"
    r = Registrar(5, 0.1, 0.1, 1.0, RIG)
    held = _candidates([0.4] * 40)  # a hold under load from the first frame
    reg = None
    for c in held:
        reg = r.offer(c)
        if reg is not None:
            break
        assert r.state == "waiting"
    assert reg is not None and reg.source == tpl.REGISTERED_UNDER_LOAD
    assert c.stamp_ns - held[0].stamp_ns >= 1e9  # only after --template-wait-s
    assert reg.mean_force_n[1] == pytest.approx(0.4)


def test_the_wait_takes_the_least_loaded_still_frames():
    loads = [0.3] * 6 + [0.5] * 40  # the load rose while it waited
    reg = _offer_all(Registrar(5, 0.1, 0.1, 1.0, RIG), _candidates(loads))
    assert reg is not None and reg.source == tpl.REGISTERED_UNDER_LOAD
    assert reg.mean_force_n[1] == pytest.approx(0.3)


def test_a_forced_registration_takes_the_next_frames_as_they_are():
    reg = _offer_all(Registrar(3, 0.1, 0.1, 60.0, RIG, forced=True), _candidates([0.8, 0.9, 1.0, 1.1]))
    assert reg is not None and reg.source == tpl.REGISTERED_UNDER_LOAD and len(reg.frames) == 3
    assert reg.mean_force_n[1] == pytest.approx(0.9)


def test_the_store_round_trips_and_refuses_a_corrupt_or_foreign_file(tmp_path: Path):
    reg = _loaded_template(0.2)
    path = tmp_path / "state" / "estimator-template.npz"
    tpl.save(path, reg, RIG)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    back = tpl.load(path, RIG)
    assert back.source == tpl.STORED and back.registered_as == tpl.REGISTERED_UNDER_LOAD
    assert back.stamp_ns == reg.stamp_ns and back.residual_force_n == pytest.approx(reg.residual_force_n)
    assert np.array_equal(back.image, reg.image) and back.measurement == reg.measurement
    m = analyze_contact(_image(1e-3, 9))
    assert back.eccentricity(m) == reg.eccentricity(m)

    other = RigSettings(finger=Finger(youngs_modulus_pa=60e3))
    with pytest.raises(TemplateStoreError, match="youngs_modulus_pa"):
        tpl.load(path, other)
    with pytest.raises(TemplateStoreError, match="method"):
        tpl.load(path, RigSettings(vision=VisionSettings(method="binary")))
    path.write_bytes(path.read_bytes()[:200])  # truncated
    with pytest.raises(TemplateStoreError, match="not a readable"):
        tpl.load(path, RIG)
    with pytest.raises(FileNotFoundError):
        tpl.load(tmp_path / "absent.npz", RIG)


def test_the_store_path_follows_xdg_state_home():
    assert tpl.default_store_path("rig7", {"XDG_STATE_HOME": "/var/state"}) == Path(
        "/var/state/slipgrip/rig7/estimator-template.npz")
    assert tpl.default_store_path("rig7", {"XDG_STATE_HOME": "relative"}).parts[-5:] == (
        ".local", "state", "slipgrip", "rig7", "estimator-template.npz")
    assert tpl.resolve_store("none", "rig0") is None and tpl.resolve_store(None, "rig0") is None
    assert tpl.resolve_store("/x/t.npz", "rig0") == "/x/t.npz"
