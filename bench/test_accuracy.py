"""Accuracy of the contact-image analysis on rendered images, both methods.

1. Displacement: contacts of radius a = 40..60 px, noise sigma 2 grey levels, the
   contact offset from the dot by delta = 0..0.5 a in a random direction, the dot
   at a random sub-pixel place. delta_hat = a_hat hypot(x(e_x), x(e_y)) with the
   exact disc relation, against a template from the mean of 10 neutral frames.
   Prints the median and 90th percentile of |delta_hat - delta| in px per delta/a,
   for the binary method, the sub-pixel method, and (for reference) the distance
   between the sub-pixel contact centroid and the sub-pixel dot.
2. Slip margin: for Phi in 0.1..0.9 and mu in {0.3, 0.8}, with the true constants
   (Table I finger), the grip force f_g fixed, f_l = Phi mu f_g,
   delta = physics.displacement_m(Phi, mu, f_g), the contact offset along a random
   load direction; the image is analysed against a zero-load template,
   and estimation.estimate_slip turns (e_x, e_y, a, f_l) into Phi_hat. Two scales:
   the contract's 3500 px/m with f_g chosen for a = 40 px (f_g is then about 6 N,
   a/R = 0.57), and 8000 px/m with f_g = 1 N (a = 49 px, a/R = 0.31).
   Prints the median |Phi_hat - Phi| per Phi and the count of invalid estimates.

Run: ``.venv/bin/python -m pytest -s -m bench bench/test_accuracy.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from common import physics
from common.estimation import estimate_slip
from common.physics import Finger, offset_of_eccentricity
from common.render import render_contact
from common.vision import Method, Template, analyze_contact, eccentricity

NOISE_SIGMA = 2.0
TEMPLATE_FRAMES = 10
TRIALS = 40
METHODS: tuple[Method, ...] = ("binary", "subpixel")
SEED = 20261213


def _neutral_template(
    radius_px: float, dot: tuple[float, float], method: Method, rng: np.random.Generator
) -> Template:
    frames = [
        render_contact(radius_px=radius_px, dot_px=dot, noise_sigma=NOISE_SIGMA, rng=rng)
        for _ in range(TEMPLATE_FRAMES)
    ]
    return Template.from_frames(frames, method=method)


def _offset_image(
    radius_px: float, dot: tuple[float, float], delta_px: float, rng: np.random.Generator
) -> np.ndarray:
    """A noisy contact image, the contact offset from the dot by ``delta_px`` in a
    direction drawn from ``rng`` (then the noise, from the same ``rng``)."""
    theta = rng.uniform(0, 2 * math.pi)
    return render_contact(
        radius_px=radius_px,
        dot_px=dot,
        offset_px=(delta_px * math.cos(theta), delta_px * math.sin(theta)),
        noise_sigma=NOISE_SIGMA,
        rng=rng,
    )


def displacement_table() -> dict[str, dict[float, list[float]]]:
    """|delta_hat - delta| in px per method and per delta/a."""
    rng = np.random.default_rng(SEED)
    ratios = [round(0.05 * i, 2) for i in range(11)]
    errors: dict[str, dict[float, list[float]]] = {
        name: {r: [] for r in ratios} for name in (*METHODS, "centroid")
    }
    for trial in range(TRIALS):
        a = 40.0 + 20.0 * trial / (TRIALS - 1)
        dot = (159.5 + rng.uniform(-3, 3), 119.5 + rng.uniform(-3, 3))
        templates = {m: _neutral_template(a, dot, m, rng) for m in METHODS}
        for ratio in ratios:
            delta = ratio * a
            img = _offset_image(a, dot, delta, rng)
            for m in METHODS:
                meas = analyze_contact(img, method=m)
                ex, ey = eccentricity(meas, templates[m].measurement)
                r = meas.contact_radius_px
                d_hat = r * math.hypot(offset_of_eccentricity(ex), offset_of_eccentricity(ey))
                errors[m][ratio].append(abs(d_hat - delta))
                if m == "subpixel":
                    d_c = math.dist(meas.centroid_px, meas.dot_px)
                    errors["centroid"][ratio].append(abs(d_c - delta))
    return errors


@dataclass(frozen=True)
class Scale:
    name: str
    pixels_per_m: float
    grip_force_n: float


FINGER = Finger()
SCALES = (
    Scale(
        "3500 px/m, a = 40 px",
        3500.0,
        physics.grip_force_for_radius_n(40.0 / 3500.0, FINGER),
    ),
    Scale("8000 px/m, f_g = 1 N", 8000.0, 1.0),
)
PHIS = [round(0.1 * i, 1) for i in range(1, 10)]
MUS = (0.3, 0.8)


def phi_table(scale: Scale) -> dict[tuple[str, float, float], tuple[list[float], int]]:
    """Per (method, mu, Phi): |Phi_hat - Phi| of the valid estimates and the invalid count."""
    rng = np.random.default_rng(SEED + 1)
    f_g = scale.grip_force_n
    a_px = physics.contact_radius_m(f_g, FINGER) * scale.pixels_per_m
    out: dict[tuple[str, float, float], tuple[list[float], int]] = {}
    for _trial in range(TRIALS):
        dot = (159.5 + rng.uniform(-3, 3), 119.5 + rng.uniform(-3, 3))
        templates = {m: _neutral_template(a_px, dot, m, rng) for m in METHODS}
        for mu in MUS:
            for phi in PHIS:
                f_l = phi * mu * f_g
                delta_px = physics.displacement_m(phi, mu, f_g, FINGER) * scale.pixels_per_m
                img = _offset_image(a_px, dot, delta_px, rng)
                for m in METHODS:
                    meas = analyze_contact(img, method=m)
                    ex, ey = templates[m].eccentricity(meas)
                    res = estimate_slip(
                        ex, ey, meas.contact_radius_px / scale.pixels_per_m, f_l, FINGER
                    )
                    errs, invalid = out.setdefault((m, mu, phi), ([], 0))
                    if res.valid:
                        errs.append(abs(res.phi - phi))
                    else:
                        out[(m, mu, phi)] = (errs, invalid + 1)
    return out


def _fmt(values: list[float], q: float) -> str:
    return f"{np.quantile(values, q):.4f}" if values else "  -   "


@pytest.mark.bench
def test_displacement_accuracy() -> None:
    errors = displacement_table()
    print()
    print(
        f"|delta_hat - delta| px, a = 40..60 px, noise {NOISE_SIGMA} grey levels, "
        f"{TRIALS} trials per row, template = mean of {TEMPLATE_FRAMES} frames"
    )
    print("delta/a | binary med  p90    | subpixel med  p90   | centroid-dot med  p90")
    for ratio in errors["binary"]:
        row = [
            f"{_fmt(errors[n][ratio], 0.5)} {_fmt(errors[n][ratio], 0.9)}"
            for n in (*METHODS, "centroid")
        ]
        print(f"  {ratio:4.2f}  |  {row[0]}    |  {row[1]}       |  {row[2]}")
    overall = {n: [e for v in errors[n].values() for e in v] for n in errors}
    print(
        "  all   |  "
        + "    |  ".join(f"{_fmt(overall[n], 0.5)} {_fmt(overall[n], 0.9)}" for n in errors)
    )
    assert all(len(v) == TRIALS for v in errors["subpixel"].values())


@pytest.mark.bench
@pytest.mark.parametrize("scale", SCALES, ids=[s.name for s in SCALES])
def test_phi_accuracy(scale: Scale) -> None:
    table = phi_table(scale)
    a_px = physics.contact_radius_m(scale.grip_force_n, FINGER) * scale.pixels_per_m
    print()
    print(
        f"|Phi_hat - Phi|, {scale.name}: f_g = {scale.grip_force_n:.2f} N, a = {a_px:.1f} px, "
        f"noise {NOISE_SIGMA}, {TRIALS} trials, median (invalid count)"
    )
    head = " Phi | delta px mu=.3 mu=.8 | " + " | ".join(
        f"{m} mu={mu}" for m in METHODS for mu in MUS
    )
    print(head)
    for phi in PHIS:
        deltas = [
            physics.displacement_m(phi, mu, scale.grip_force_n, FINGER) * scale.pixels_per_m
            for mu in MUS
        ]
        cells = []
        for m in METHODS:
            for mu in MUS:
                errs, invalid = table[(m, mu, phi)]
                cells.append(f"{_fmt(errs, 0.5)} ({invalid:2d})")
        print(f" {phi:.1f} | {deltas[0]:6.2f} {deltas[1]:6.2f}     | " + " | ".join(cells))
    assert len(table) == len(METHODS) * len(MUS) * len(PHIS)
