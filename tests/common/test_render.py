"""The contact renderer: exact pixel coverage, levels, blur, noise, gradient."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.render import disc_coverage, render_contact


@settings(max_examples=60, deadline=None)
@given(
    radius_px=st.floats(0.3, 80.0),
    cx=st.floats(-0.5, 0.5),
    cy=st.floats(-0.5, 0.5),
)
def test_coverage_sums_to_disc_area(radius_px: float, cx: float, cy: float) -> None:
    half = math.ceil(radius_px) + 2
    cov = disc_coverage(radius_px, (cx, cy), -half, -half, 2 * half + 1, 2 * half + 1)
    assert cov.min() >= 0.0 and cov.max() <= 1.0
    assert cov.sum() == pytest.approx(math.pi * radius_px**2, rel=1e-9, abs=1e-9)


def test_coverage_of_edge_pixels_matches_sampling() -> None:
    r, c = 10.0, (0.3, 0.2)
    cov = disc_coverage(r, c, -12, -12, 25, 25)
    rng = np.random.default_rng(7)
    for px, py in [(-7, -7), (-10, 0), (3, -10), (0, 10), (7, 7)]:
        pts = rng.uniform(-0.5, 0.5, (400_000, 2)) + (px, py)
        frac = np.mean(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) < r)
        assert 0.0 < cov[py + 12, px + 12] < 1.0
        assert cov[py + 12, px + 12] == pytest.approx(frac, abs=3e-3)


def test_coverage_is_one_inside_and_zero_outside() -> None:
    cov = disc_coverage(20.0, (0.0, 0.0), -30, -30, 61, 61)
    assert np.all(cov[30 - 13 : 30 + 14, 30 - 13 : 30 + 14] == pytest.approx(1.0))
    assert cov[0, 0] == 0.0 and cov[30, 0] == 0.0 and cov[30, 60] == 0.0


def test_coverage_clipped_window_and_bad_arguments() -> None:
    # A window that holds only part of the disc holds only that part's area.
    right = disc_coverage(10.0, (0.0, 0.0), 0, -11, 12, 23)  # columns 0..11: x >= -0.5
    full = math.pi * 100.0
    assert right.sum() == pytest.approx(full / 2 + 0.5 * 20.0, abs=0.05)
    with pytest.raises(ValueError):
        disc_coverage(-1.0, (0.0, 0.0), 0, 0, 4, 4)


def test_render_levels_and_geometry() -> None:
    img = render_contact(
        320, 240, radius_px=40.0, offset_px=(10.0, -5.0), dot_px=(150.0, 110.0), dot_radius_px=4.0
    )
    assert img.dtype == np.uint8 and img.shape == (240, 320)
    assert img[110, 150] == 30  # the dot
    assert img[105, 175] == 200  # inside the contact, away from the dot
    assert img[5, 5] == 20 and img[105, 160 + 45] == 20  # background, just outside the disc
    # Area: grey levels integrate to the disc minus the dot (within rounding).
    light = (img.astype(float) - 20.0) / 180.0
    expected = math.pi * 40.0**2 - math.pi * 4.0**2 * (200 - 30) / 180.0
    assert light.sum() == pytest.approx(expected, abs=3.0)


def test_default_dot_is_the_image_centre() -> None:
    img = render_contact(321, 241, radius_px=30.0, dot_radius_px=4.0)
    assert img[120, 160] == 30
    assert img[120, 160 + 10] == 200


def test_dot_is_seen_only_inside_the_contact() -> None:
    img = render_contact(radius_px=20.0, offset_px=(60.0, 0.0), dot_radius_px=4.0)
    assert int(img[120, 160]) == 20  # the dot's place is background, not the dot's level


def test_blur_spreads_the_edge_and_keeps_the_light() -> None:
    sharp = render_contact(radius_px=30.0).astype(float)
    blurred = render_contact(radius_px=30.0, blur_sigma_px=1.5).astype(float)
    row = 120
    partial = lambda im: np.count_nonzero((im[row] > 25) & (im[row] < 195))  # noqa: E731
    assert partial(blurred) > partial(sharp) + 4
    assert blurred.sum() == pytest.approx(sharp.sum(), rel=2e-4)


def test_noise_is_deterministic_given_a_seed() -> None:
    a = render_contact(radius_px=30.0, noise_sigma=3.0, rng=5)
    b = render_contact(radius_px=30.0, noise_sigma=3.0, rng=np.random.default_rng(5))
    c = render_contact(radius_px=30.0, noise_sigma=3.0, rng=6)
    clean = render_contact(radius_px=30.0)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(
        render_contact(radius_px=30.0, noise_sigma=3.0),
        render_contact(radius_px=30.0, noise_sigma=3.0),
    )
    diff = a.astype(float) - clean
    assert abs(diff.mean()) < 0.1
    assert diff.std() == pytest.approx(3.0, rel=0.05)


def test_gradient_is_additive_and_zero_at_the_centre() -> None:
    img = render_contact(320, 240, radius_px=20.0, gradient=(0.05, -0.1)).astype(float)
    assert img[10, 300] - img[10, 20] == pytest.approx(0.05 * 280, abs=1.0)
    assert img[230, 20] - img[10, 20] == pytest.approx(-0.1 * 220, abs=1.0)
    assert img[120, 170] == pytest.approx(200.0 + 0.05 * 10.5 - 0.1 * 0.5, abs=0.6)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"radius_px": -1.0},
        {"blur_sigma_px": -0.5},
        {"noise_sigma": -1.0},
        {"contact_level": 300.0},
        {"dot_level": -1.0},
    ],
)
def test_bad_arguments_raise_value_error(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        render_contact(**kwargs)


def test_no_contact_renders_the_background() -> None:
    img = render_contact(radius_px=0.0)
    assert np.all(img == 20)
