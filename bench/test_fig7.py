"""Fig. 7: resolution of delta from the eccentricity against counting whole pixels.

Measured on rendered images: the contact (radius a_m px) is swept along +y from
delta = 0.67 a_m - 1 px to 0.67 a_m + 1 px in steps of 0.025 px, the dot (radius
3 px) fixed on the plate (at 5 random sub-pixel places per a_m), and delta is measured by

- counting: round(contact centroid y) - round(dot y), whole pixels, as the paper's
  "direct measurement" (binary contact, binary dot);
- eccentricity, binary (the paper's): delta_hat = a_hat x(e_y), template at delta = 0;
- eccentricity, sub-pixel: the same with the sub-pixel method.

Resolution: the effective quantisation step q = sqrt(12) * RMS(error - its mean over
the sweep), i.e. the step of a uniform quantiser with the same RMS error; the mean
(a constant bias, e.g. the template's own quantisation) is not resolution. For
counting with an exactly known dot this is 1 px; here both ends are rounded.
Also printed: the measured slope dS_y/d(delta) of the binary area imbalance
divided by 2 px^2, the definition of docs/physics.md (one pixel crossing the dividing
line changes S_y by 2 px^2; (calc) 2 a_m cos psi = 59, 74, 89 at a_m = 40, 50, 60).
Noise-free images, and with noise sigma 2 grey levels for the eccentricity methods.

Prints the table and saves the figure (matplotlib, Agg) to $SLIPGRIP_OUT or
bench/out/fig7.png. Run: ``.venv/bin/python -m pytest -s -m bench bench/test_fig7.py``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.physics import offset_of_eccentricity
from common.render import render_contact
from common.vision import Method, analyze_contact, eccentricity

RATIO = 0.67
A_M = list(range(20, 81, 5))
PHASES = 5
SPAN_PX = 2.0
DOT_RADIUS_PX = 3.0  # small enough to stay clear of the edge at a_m = 20
STEP_PX = 0.025
NOISE_SIGMA = 2.0
SIZE = 400
SEED = 7

OUT = Path(os.environ.get("SLIPGRIP_OUT", Path(__file__).resolve().parent / "out" / "fig7.png"))


def _q(errors: list[float]) -> float:
    """Effective quantisation step: sqrt(12) RMS of the errors about their mean, px."""
    e = np.asarray(errors)
    return float(math.sqrt(12.0) * np.std(e))


def sweep(a_m: float, rng: np.random.Generator) -> dict[str, float]:
    """The resolutions (px) of each way of measuring delta at one contact radius."""
    deltas = RATIO * a_m + np.arange(-SPAN_PX / 2, SPAN_PX / 2 + 1e-9, STEP_PX)
    errs: dict[str, list[float]] = {
        k: [] for k in ("count", "binary", "subpixel", "binary_noisy", "subpixel_noisy")
    }
    slopes = []
    for _ in range(PHASES):
        dot = (SIZE / 2 + rng.uniform(-0.5, 0.5), SIZE / 2 - 40 + rng.uniform(-0.5, 0.5))
        kw: dict[str, Any] = {
            "width": SIZE,
            "height": SIZE,
            "radius_px": a_m,
            "dot_px": dot,
            "dot_radius_px": DOT_RADIUS_PX,
        }
        clean0 = render_contact(**kw)
        noisy0 = render_contact(noise_sigma=NOISE_SIGMA, rng=rng, **kw)
        templates = {
            "binary": analyze_contact(clean0, method="binary"),
            "subpixel": analyze_contact(clean0, method="subpixel"),
            "binary_noisy": analyze_contact(noisy0, method="binary"),
            "subpixel_noisy": analyze_contact(noisy0, method="subpixel"),
        }
        phase: dict[str, list[float]] = {k: [] for k in errs}
        sy = []
        for delta in deltas:
            clean = render_contact(offset_px=(0.0, float(delta)), **kw)
            noisy = render_contact(
                offset_px=(0.0, float(delta)),
                noise_sigma=NOISE_SIGMA,
                rng=rng,
                **kw,
            )
            cases: tuple[tuple[str, np.ndarray, Method], ...] = (
                ("binary", clean, "binary"),
                ("subpixel", clean, "subpixel"),
                ("binary_noisy", noisy, "binary"),
                ("subpixel_noisy", noisy, "subpixel"),
            )
            for key, img, method in cases:
                m = analyze_contact(img, method=method)
                _, ey = eccentricity(m, templates[key])
                phase[key].append(m.contact_radius_px * offset_of_eccentricity(ey) - delta)
                if key == "binary":
                    sy.append(m.sy)
                    counted = round(m.centroid_px[1]) - round(m.dot_px[1])
                    phase["count"].append(counted - delta)
        for k in errs:
            # Remove the constant bias of this phase; keep the quantisation.
            v = np.asarray(phase[k])
            errs[k].extend((v - v.mean()).tolist())
        slopes.append(float(np.polyfit(deltas, np.asarray(sy), 1)[0]))
    out = {k: _q(v) for k, v in errs.items()}
    out["slope_gain"] = float(np.mean(slopes)) / 2.0
    return out


def _plot(rows: list[tuple[int, dict[str, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = np.array([r[0] for r in rows], dtype=float)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    # Resolution as a fraction of the contact radius (the paper's "length given
    # one pixel" with the contact radius held fixed).
    ax.semilogy(a, [r[1]["count"] / r[0] for r in rows], "k-", label="counting pixels (measured)")
    ax.semilogy(a, 1.0 / a, "k:", label="counting, 1 px (paper)")
    ax.semilogy(a, [r[1]["binary"] / r[0] for r in rows], "b--", label="eccentricity, binary")
    ax.semilogy(
        a, [r[1]["binary_noisy"] / r[0] for r in rows], "b-.", label="eccentricity, binary, noise 2"
    )
    ax.semilogy(
        a,
        [r[1]["subpixel_noisy"] / r[0] for r in rows],
        "g--",
        label="eccentricity, sub-pixel, noise 2",
    )
    psi = math.asin(RATIO)
    ax.semilogy(a, 1.0 / (2 * a**2 * math.cos(psi)), "r:", label="notes: 1 / (2 a_m^2 cos psi)")
    ax.set_xlabel("a_m (pixels in the contact radius)")
    ax.set_ylabel("resolution of delta / a")
    ax.set_title("Fig. 7: resolution at delta = 0.67 a, rendered images")
    ax.grid(True, which="both", alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(a, [r[1]["count"] / r[1]["binary"] for r in rows], "m-", label="gain, binary")
    ax2.plot(
        a,
        [r[1]["count"] / r[1]["subpixel_noisy"] for r in rows],
        "c-",
        label="gain, sub-pixel, noise 2",
    )
    ax2.plot(a, 2 * a * math.cos(psi), "m:", label="gain, notes (calc)")
    ax2.set_ylabel("gain over counting")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    fig.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7, loc="lower center", ncol=3)
    fig.tight_layout(rect=(0.0, 0.17, 1.0, 1.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


@pytest.mark.bench
def test_fig7_resolution() -> None:
    rng = np.random.default_rng(SEED)
    rows = [(a_m, sweep(float(a_m), rng)) for a_m in A_M]
    psi = math.asin(RATIO)
    print()
    print(
        f"Resolution of delta at delta = {RATIO} a, px (q = sqrt(12) RMS error about the mean), "
        f"{PHASES} dot phases x {int(SPAN_PX / STEP_PX) + 1} steps"
    )
    print(
        " a_m | count | binary  gain  | binary+n  gain | subpx   | subpx+n  gain | "
        "slope/2 | notes 2a cos psi"
    )
    for a_m, r in rows:
        print(
            f" {a_m:3d} | {r['count']:5.3f} | {r['binary']:.4f} {1 / r['binary']:5.1f} | "
            f"{r['binary_noisy']:.4f} {1 / r['binary_noisy']:5.1f} | {r['subpixel']:.5f} | "
            f"{r['subpixel_noisy']:.4f} {1 / r['subpixel_noisy']:5.1f} | "
            f"{r['slope_gain']:7.1f} | {2 * a_m * math.cos(psi):5.1f}"
        )
    _plot(rows, OUT)
    print(f"figure: {OUT}")
    assert OUT.exists()
    for a_m, r in rows:
        assert r["binary"] < r["count"], a_m
