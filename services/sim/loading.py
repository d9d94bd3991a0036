"""A rendered loading sequence through the image analysis and the estimator.

For mu in (0.3, 0.8), the paper's finger is gripped with the force its
controller settles at for the paper's first load (f_g = 1.37 N / (mu 0.2)) and
loaded tangentially from phi = 0 to 0.95. Each state is rendered as the camera
would see it (noise, blur), measured by both image methods against a neutral
template, and inverted for phi with the true constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import VisionSettings
from common.estimation import estimate_slip
from common.physics import Finger, contact_radius_m, displacement_m
from common.render import render_contact
from common.vision import Template, analyze_contact


@dataclass(frozen=True)
class LoadingRow:
    mu: float
    phi: float
    a_px: float
    delta_px: float
    estimates: dict[str, tuple[float, float, float]]  # method -> (phi_hat, delta_hat_px, a_hat_px)


def loading_sequence(
    mus: tuple[float, ...] = (0.3, 0.8),
    phis: tuple[float, ...] = tuple(np.round(np.arange(0.0, 0.951, 0.05), 2)),
    noise_sigma: float = 2.0,
    blur_sigma_px: float = 0.7,
    seed: int = 0,
) -> list[LoadingRow]:
    """Render, measure and estimate each loading state; rows in (mu, phi) order."""
    finger, vision = Finger(), VisionSettings()
    ppm = vision.pixels_per_m
    rng = np.random.default_rng(seed)
    rows = []
    for mu in mus:
        f_g = 1.37 / (mu * 0.2)
        a_px = contact_radius_m(f_g, finger) * ppm
        neutral = [render_contact(radius_px=a_px, blur_sigma_px=blur_sigma_px,
                                  noise_sigma=noise_sigma, rng=rng) for _ in range(10)]
        templates = {m: Template.from_frames(neutral, method=m) for m in ("binary", "subpixel")}
        for phi in phis:
            delta_px = displacement_m(phi, mu, f_g, finger) * ppm if phi > 0 else 0.0
            image = render_contact(radius_px=a_px, offset_px=(0.0, delta_px), blur_sigma_px=blur_sigma_px,
                                   noise_sigma=noise_sigma, rng=rng)
            est = {}
            for method, template in templates.items():
                m = analyze_contact(image, method=method)  # type: ignore[arg-type]
                ex, ey = template.eccentricity(m)
                a_hat_m = m.contact_radius_px / ppm
                r = estimate_slip(ex, ey, a_hat_m, phi * mu * f_g, finger)
                est[method] = (r.phi, r.displacement_m * ppm, m.contact_radius_px)
            rows.append(LoadingRow(mu, float(phi), a_px, delta_px, est))
    return rows


def _fmt(x: float, spec: str) -> str:
    return format(x, spec) if math.isfinite(x) else "  --  "


def print_loading_table() -> None:
    """Print the table of true and estimated phi, delta and a for both image methods."""
    rows = loading_sequence()
    print("Rendered loading sequence, paper's finger (Table I), 3500 px/m, noise 2 grey levels, blur 0.7 px")
    print("phi_hat: binary (paper) | subpixel; delta and a in px; '--' = no valid estimate (f_l = 0)")
    print(f"{'mu':>4} {'phi':>5} {'phi_bin':>8} {'phi_sub':>8} {'delta':>7} {'d_bin':>7} {'d_sub':>7} "
          f"{'a':>6} {'a_bin':>6} {'a_sub':>6}")
    for r in rows:
        b, s = r.estimates["binary"], r.estimates["subpixel"]
        print(f"{r.mu:4.1f} {r.phi:5.2f} {_fmt(b[0], '8.3f')} {_fmt(s[0], '8.3f')} {r.delta_px:7.3f} "
              f"{_fmt(b[1], '7.3f')} {_fmt(s[1], '7.3f')} {r.a_px:6.2f} {b[2]:6.2f} {s[2]:6.2f}")
    for method in ("binary", "subpixel"):
        errs = [abs(r.estimates[method][0] - r.phi) for r in rows if r.phi >= 0.2]
        print(f"{method:>8}: max |phi_hat - phi| over phi >= 0.2: {max(errs):.3f}, median {np.median(errs):.3f}")
