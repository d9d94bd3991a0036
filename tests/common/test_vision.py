"""Contact-image analysis on rendered contacts: errors, conventions, accuracy, template."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common.errors import ContactImageError
from common.physics import eccentricity_of_offset, offset_of_eccentricity
from common.render import render_contact
from common.vision import ContactMeasurement, Method, Template, analyze_contact, eccentricity

DOT = (150.3, 118.6)


def _reason(image: object, **kwargs: object) -> str:
    with pytest.raises(ContactImageError) as info:
        analyze_contact(image, **kwargs)  # type: ignore[arg-type]  # bad images and options on purpose
    return info.value.reason


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((240, 320), dtype=np.float32),
        np.zeros((240, 320), dtype=np.int16),
        np.zeros(320, dtype=np.uint8),
        np.zeros((0, 0), dtype=np.uint8),
        np.zeros((240, 320, 2), dtype=np.uint8),
        np.zeros((4, 4), dtype=np.uint8),
        [[0, 1], [2, 3]],
        None,
    ],
    ids=["float32", "int16", "1-D", "empty", "2-channel", "tiny", "list", "None"],
)
def test_bad_image(image: object) -> None:
    assert _reason(image) == "bad_image"


@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_no_contact(method: Method) -> None:
    assert _reason(np.full((240, 320), 20, np.uint8), method=method) == "no_contact"
    noise = render_contact(radius_px=0.0, noise_sigma=3.0, rng=1)
    assert _reason(noise, method=method) == "no_contact"
    assert _reason(render_contact(radius_px=40.0), threshold=250, method=method) == "no_contact"
    assert _reason(render_contact(radius_px=3.0, dot_radius_px=0.0), method=method) == "no_contact"


@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_contact_at_border(method: Method) -> None:
    img = render_contact(radius_px=40.0, dot_px=(30.0, 120.0))
    assert _reason(img, method=method) == "contact_at_border"
    img = render_contact(radius_px=60.0, dot_px=(160.0, 200.0))
    assert _reason(img, method=method) == "contact_at_border"


@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_no_dot(method: Method) -> None:
    assert _reason(render_contact(radius_px=40.0, dot_radius_px=0.0), method=method) == "no_dot"
    # A dot too small to survive the 5 x 5 median is no dot either.
    assert _reason(render_contact(radius_px=40.0, dot_radius_px=1.2), method=method) == "no_dot"


@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_several_dots(method: Method) -> None:
    img = render_contact(radius_px=40.0, dot_px=DOT)
    cv2.circle(img, (170, 110), 4, 30, -1)
    assert _reason(img, method=method) == "several_dots"


@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_dot_outside_contact(method: Method) -> None:
    img = render_contact(radius_px=40.0, offset_px=(40.0, 0.0), dot_px=DOT, dot_radius_px=4.5)
    assert _reason(img, method=method) == "dot_outside_contact"


def test_bad_arguments_raise_value_error() -> None:
    img = render_contact(radius_px=40.0)
    for kwargs in (
        {"method": "fancy"},
        {"threshold": 300},
        {"threshold": 1.5},
        {"threshold": True},
        {"median_ksize": 4},
        {"edge_band_px": 0},
    ):
        with pytest.raises(ValueError):
            analyze_contact(img, **kwargs)


# --------------------------------------------------------------------------- conventions


@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_quadrants_are_counter_clockwise_on_screen(method: Method) -> None:
    # Contact moved right (+x) and up (-y on screen) from the dot: the
    # upper-right quadrant S1 holds the most, the lower-left S3 the least.
    img = render_contact(radius_px=40.0, offset_px=(12.0, -8.0), dot_px=DOT)
    m = analyze_contact(img, method=method)
    s1, s2, s3, s4 = m.quadrants_px
    assert s1 == max(m.quadrants_px) and s3 == min(m.quadrants_px)
    assert m.sx == pytest.approx((s1 + s4) - (s2 + s3))
    assert m.sy == pytest.approx((s3 + s4) - (s1 + s2))
    assert m.sx > 0 and m.sy < 0
    assert m.area_px == pytest.approx(s1 + s2 + s3 + s4)
    assert m.contact_radius_px == pytest.approx(math.sqrt(m.area_px / math.pi))
    assert m.centroid_px[0] == pytest.approx(DOT[0] + 12.0, abs=0.1)
    assert m.centroid_px[1] == pytest.approx(DOT[1] - 8.0, abs=0.1)
    assert m.method == method


def test_bgr_and_mono_give_the_same_measurement() -> None:
    mono = render_contact(radius_px=40.0, offset_px=(3.0, 2.0), noise_sigma=2.0, rng=3)
    bgr = np.dstack([mono, mono, mono])
    assert analyze_contact(bgr) == analyze_contact(mono)
    assert analyze_contact(bgr[:, :, :1]) == analyze_contact(mono)


def test_levels_and_threshold_are_reported() -> None:
    img = render_contact(radius_px=40.0, noise_sigma=2.0, rng=4)
    m = analyze_contact(img)
    assert m.contact_level == pytest.approx(200.0, abs=0.5)
    assert m.background_level == pytest.approx(20.0, abs=0.5)
    assert 30 < m.threshold < 190
    fixed = analyze_contact(img, threshold=110)
    assert fixed.threshold == 110
    assert fixed.area_px == pytest.approx(m.area_px, abs=1.0)


def test_small_image_without_the_coarse_pass() -> None:
    img = render_contact(60, 50, radius_px=15.0, offset_px=(2.0, -1.5))
    tmpl = render_contact(60, 50, radius_px=15.0)
    m, t = analyze_contact(img), analyze_contact(tmpl)
    ex, ey = eccentricity(m, t)
    assert 15.0 * offset_of_eccentricity(ex) == pytest.approx(2.0, abs=0.01)
    assert 15.0 * offset_of_eccentricity(ey) == pytest.approx(-1.5, abs=0.01)


# --------------------------------------------------------------------------- accuracy


def _case(
    a: float, x: float, y: float, u: float, v: float, **render: Any
) -> tuple[int, tuple[float, float], dict[str, Any]]:
    size = math.ceil(3.0 * a + 60.0)
    dot = (size / 2.0 + u, size / 2.0 + v)
    kwargs: dict[str, Any] = {"width": size, "height": size, "radius_px": a, "dot_px": dot}
    kwargs.update(render)
    return size, dot, kwargs


def _measure(
    a: float, x: float, y: float, u: float, v: float, method: Method, seed: int = 0, **render: Any
) -> tuple[ContactMeasurement, ContactMeasurement, tuple[float, float]]:
    _, dot, kwargs = _case(a, x, y, u, v, **render)
    tmpl = analyze_contact(render_contact(rng=seed, **kwargs), method=method)
    target = analyze_contact(render_contact(offset_px=(x * a, y * a), rng=seed + 1, **kwargs), method=method)
    return target, tmpl, dot


geometry = {
    "a": st.floats(20.0, 80.0),
    "x": st.floats(-0.5, 0.5),
    "y": st.floats(-0.5, 0.5),
    "u": st.floats(-10.0, 10.0),
    "v": st.floats(-10.0, 10.0),
}


@settings(max_examples=40, deadline=None)
@given(**geometry)
def test_subpixel_eccentricity_radius_and_dot_are_exact(
    a: float, x: float, y: float, u: float, v: float
) -> None:
    assume(math.hypot(x, y) <= 0.5)  # offsets up to 0.5 a, the dot well inside
    target, tmpl, dot = _measure(a, x, y, u, v, "subpixel")
    ex, ey = eccentricity(target, tmpl)
    # 0.01 px of delta, expressed as eccentricity.
    tol_e = (4.0 / math.pi) * 0.01 / a
    assert ex == pytest.approx(eccentricity_of_offset(x), abs=tol_e)
    assert ey == pytest.approx(eccentricity_of_offset(y), abs=tol_e)
    assert target.contact_radius_px == pytest.approx(a, abs=0.003)
    assert target.dot_px[0] == pytest.approx(dot[0], abs=0.015)
    assert target.dot_px[1] == pytest.approx(dot[1], abs=0.015)


@settings(max_examples=30, deadline=None)
@given(**geometry, seed=st.integers(0, 2**31))
def test_subpixel_with_noise_and_blur(
    a: float, x: float, y: float, u: float, v: float, seed: int
) -> None:
    assume(math.hypot(x, y) <= 0.5)  # offsets up to 0.5 a, the dot well inside
    target, tmpl, dot = _measure(
        a, x, y, u, v, "subpixel", seed, noise_sigma=2.0, blur_sigma_px=0.8
    )
    ex, ey = eccentricity(target, tmpl)
    r = target.contact_radius_px
    assert r * offset_of_eccentricity(ex) == pytest.approx(x * a, abs=0.15)
    assert r * offset_of_eccentricity(ey) == pytest.approx(y * a, abs=0.15)
    assert r == pytest.approx(a, abs=0.05)
    assert math.dist(target.dot_px, dot) < 0.15


@settings(max_examples=30, deadline=None)
@given(**geometry)
def test_binary_counts_pixels_to_within_the_pixel(
    a: float, x: float, y: float, u: float, v: float
) -> None:
    assume(math.hypot(x, y) <= 0.5)  # offsets up to 0.5 a, the dot well inside
    target, tmpl, dot = _measure(a, x, y, u, v, "binary")
    ex, ey = eccentricity(target, tmpl)
    r = target.contact_radius_px
    # Whole pixels on either side of a dividing line through the dot's centroid:
    # delta is good to a fraction of a pixel, not to a hundredth.
    assert r * offset_of_eccentricity(ex) == pytest.approx(x * a, abs=0.8)
    assert r * offset_of_eccentricity(ey) == pytest.approx(y * a, abs=0.8)
    # The pixel count of a digital disc is off by its lattice-point error: centred on
    # a pixel, a = 20..80 in steps of 0.05 px, up to 0.18 px of radius (at a = 21.95).
    assert r == pytest.approx(a, abs=0.25)
    assert math.dist(target.dot_px, dot) < 0.35


def test_subpixel_tolerates_an_illumination_gradient() -> None:
    a, x, y = 45.0, 0.3, -0.2
    # Strong but not clipped: the background stays above 0 around the contact.
    target, tmpl, _ = _measure(
        a, x, y, 1.3, -2.1, "subpixel", gradient=(0.3, -0.25), background_level=40.0
    )
    ex, ey = eccentricity(target, tmpl)
    assert target.contact_radius_px == pytest.approx(a, abs=0.01)
    assert a * offset_of_eccentricity(ex) == pytest.approx(x * a, abs=0.01)
    assert a * offset_of_eccentricity(ey) == pytest.approx(y * a, abs=0.01)


def test_the_two_methods_agree_coarsely() -> None:
    img = render_contact(radius_px=50.0, offset_px=(7.0, 4.0), dot_px=DOT, noise_sigma=2.0, rng=9)
    b = analyze_contact(img, method="binary")
    s = analyze_contact(img, method="subpixel")
    assert b.area_px == pytest.approx(s.area_px, rel=0.01)
    assert math.dist(b.dot_px, s.dot_px) < 0.3
    assert b.sx == pytest.approx(s.sx, abs=0.03 * s.area_px)


def test_large_frames() -> None:
    img = render_contact(640, 480, radius_px=100.0, offset_px=(20.0, -10.0), noise_sigma=2.0, rng=2)
    m = analyze_contact(img)
    assert m.contact_radius_px == pytest.approx(100.0, abs=0.05)


# --------------------------------------------------------------------------- template


def test_template_from_the_mean_of_frames() -> None:
    frames = [
        render_contact(radius_px=45.0, dot_px=DOT, noise_sigma=4.0, rng=seed) for seed in range(16)
    ]
    tmpl = Template.from_frames(frames)
    clean = analyze_contact(render_contact(radius_px=45.0, dot_px=DOT))
    single = analyze_contact(frames[0])
    assert tmpl.n_frames == 16 and tmpl.image.dtype == np.float32
    assert tmpl.measurement.contact_radius_px == pytest.approx(45.0, abs=0.01)
    # Averaging beats one frame at locating the dot, which the split depends on.
    err_mean = math.dist(tmpl.measurement.dot_px, DOT)
    assert err_mean < 0.01
    assert err_mean < math.dist(single.dot_px, DOT) or math.dist(single.dot_px, DOT) < 0.01
    assert abs(tmpl.measurement.sx / tmpl.measurement.area_px) < 1e-3
    target = analyze_contact(render_contact(radius_px=45.0, offset_px=(4.0, 0.0), dot_px=DOT))
    assert tmpl.eccentricity(target) == eccentricity(target, tmpl.measurement)
    assert tmpl.eccentricity(target)[0] == pytest.approx(eccentricity(target, clean)[0], abs=2e-4)


def test_template_errors() -> None:
    with pytest.raises(ContactImageError) as info:
        Template.from_frames([])
    assert info.value.reason == "bad_image"
    frames = [render_contact(radius_px=40.0), render_contact(300, 200, radius_px=40.0)]
    with pytest.raises(ContactImageError) as info:
        Template.from_frames(frames)
    assert info.value.reason == "bad_image"
    with pytest.raises(ContactImageError) as info:
        Template.from_frames([render_contact(radius_px=40.0, dot_radius_px=0.0)])
    assert info.value.reason == "no_dot"
    binary = Template.from_frames([render_contact(radius_px=40.0)], method="binary")
    with pytest.raises(ValueError):
        binary.eccentricity(analyze_contact(render_contact(radius_px=40.0)))


def test_template_is_the_analysis_of_the_rounded_mean_with_its_grey_levels() -> None:
    """from_frames passes its options to analyze_contact (one list of them, one set of
    defaults): the template is analyze_contact of the rounded mean, reading the mean's
    grey levels."""
    frames = [render_contact(radius_px=42.0, dot_px=DOT, noise_sigma=3.0, rng=seed) for seed in range(5)]
    mean = np.mean(np.stack(frames).astype(np.float64), axis=0).astype(np.float32)
    seg = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
    for options in ({}, {"method": "binary", "threshold": 110}, {"median_ksize": 3, "edge_band_px": 2}):
        tmpl = Template.from_frames(frames, **options)
        assert tmpl.measurement == analyze_contact(seg, grey_levels=mean, **options)
    assert analyze_contact(seg, grey_levels=mean) != analyze_contact(seg)  # the mean's levels count
    with pytest.raises(ValueError, match="grey_levels"):
        analyze_contact(seg, grey_levels=mean[:-1])
    with pytest.raises(ValueError):
        Template.from_frames(frames, median_ksize=4)


def test_contact_larger_than_its_coarse_location_is_redone_on_the_whole_image(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    img = render_contact(radius_px=40.0, offset_px=(5.0, 3.0), dot_px=DOT, noise_sigma=2.0, rng=8)
    expected = analyze_contact(img)
    real_resize = cv2.resize

    def half_seen(src: np.ndarray, *args: Any, **kwargs: Any) -> np.ndarray:
        # The coarse pass sees only the left half of the contact.
        small = real_resize(src, *args, **kwargs)
        small[:, 80:] = 20
        return small

    monkeypatch.setattr(cv2, "resize", half_seen)
    assert analyze_contact(img) == expected
