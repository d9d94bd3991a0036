"""Issue 13's tables: the slip estimate off the ideal path, history against inversion.

Lockstep scenario runs (the real camera, estimator, controller and recorder code on
the in-process runtime), each read back from its MCAP:

- loads from the first frame (profiles that start at t = 0) and residual loads at
  registration, mu 0.3 / 0.55 / 0.8, the feed-forward law;
- the memory contact (``--contact-model memory``): the load-cycle and grip-cycle
  scenarios, mu 0.3 / 0.5 / 0.8 / 1.0;
- the estimation error by band of true phi on a ramp at an all but held grip.

Printed as tables (``make bench``); the figures go to docs/experiments.md by hand.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path
from typing import TypedDict

import numpy as np
import pytest

from common import keys
from common.messages import SimTruth, SlipEstimate, decode
from services.recorder.mcapio import iter_messages
from services.sim.scenario import run
from services.sim.scenario_config import add_override_args, load_scenario

pytestmark = [pytest.mark.bench, pytest.mark.timeout(3600)]

METHODS = ("history", "inversion")


class _Figures(TypedDict):
    """One run's figures: the estimate's error against the truth, the grip against the ideal."""

    rms: float
    worst: float
    valid: int
    frames: int
    gross: int
    max_phi: float
    grip_ratio: tuple[float, float]
    errors: np.ndarray
    true: np.ndarray


def _run(tmp: Path, name: str, **overrides: object) -> _Figures:
    import argparse

    p = argparse.ArgumentParser()
    add_override_args(p)
    # as flags: since 3dd6821 load_scenario reads only the flags the parser saw given
    args = p.parse_args([a for k, v in overrides.items() for a in (f"--{k.replace('_', '-')}", str(v))])
    scn = load_scenario(name, args)
    tag = "-".join(f"{k}{v}" for k, v in overrides.items()).replace(":", "").replace(",", "_")
    out = tmp / f"{name}-{tag}.mcap"
    result = run(scn, out, lockstep=True, progress=False)
    truth_t, truth_phi, est = [], [], []
    for m in iter_messages(out, keys="slipgrip/**"):
        if m.key.endswith("/" + keys.SIM_TRUTH):
            tr = decode(m.payload, SimTruth)
            truth_t.append(tr.stamp_ns)
            truth_phi.append(tr.phi)
        elif m.key.endswith("/" + keys.SLIP):
            e = decode(m.payload, SlipEstimate)
            if e.valid:
                est.append((e.stamp_ns, e.phi))
    errors, true_at = [], []
    for stamp, phi in est:
        i = min(bisect.bisect_left(truth_t, stamp), len(truth_t) - 1)
        errors.append(phi - truth_phi[i])
        true_at.append(truth_phi[i])
    s = result.summary
    grips = [st.final_grip_force_n / st.ideal_grip_force_n for st in s.steps if st.ideal_grip_force_n > 0]
    err = np.array(errors)
    return {
        "rms": float(np.sqrt(np.mean(err**2))) if len(err) else math.nan,
        "worst": float(np.max(np.abs(err))) if len(err) else math.nan,
        "valid": len(err), "frames": s.frames, "gross": s.gross_slip_events,
        # over the scenario's steps, before the closing estop lets go
        "max_phi": max((st.peak_phi for st in s.steps), default=math.nan),
        "grip_ratio": (min(grips), max(grips)) if grips else (math.nan, math.nan),
        "errors": err, "true": np.array(true_at),
    }


def _row(label: str, r: _Figures) -> str:
    lo, hi = r["grip_ratio"]
    return (f"| {label} | {r['rms']:.4f} | {r['worst']:.3f} | {r['valid']}/{r['frames']} | {r['gross']} | "
            f"{r['max_phi']:.3f} | {lo:.2f}-{hi:.2f} |")


HEADER = ("| run | RMS error | worst error | valid/frames | gross slips | max true phi | "
          "final f_g / ideal |\n| --- | --- | --- | --- | --- | --- | --- |")


def test_loads_from_the_first_frame(tmp_path: Path) -> None:
    rows = [HEADER]
    for method in METHODS:
        for mu in (0.3, 0.55, 0.8):
            # a ramp from the first frame; residual loads of 0.1, 0.3 and 0.5 N at registration
            for profile in ("0:0,4:0.9,12:1.8,20:2.6", *(f"0:{r},10:{r},12:1.5,30:1.5" for r in (0.1, 0.3, 0.5))):
                r = _run(tmp_path, "paper-fig9", law="feedforward", mu=mu, load_profile=profile, duration=30.0,
                         slip_method=method)
                rows.append(_row(f"{method}, mu {mu}, load {profile}", r))
                print(rows[-1], flush=True)
    print("\nloads from the first frame (paper-fig9 timeline, feed-forward law)\n" + "\n".join(rows))


def test_memory_contact_cycles(tmp_path: Path) -> None:
    rows = [HEADER]
    for method in METHODS:
        for name in ("load-cycle", "grip-cycle"):
            for mu in (0.3, 0.5, 0.8, 1.0):
                r = _run(tmp_path, name, mu=mu, slip_method=method)
                rows.append(_row(f"{method}, {name}, mu {mu}", r))
                print(rows[-1], flush=True)
    print("\nmemory contact (Mindlin-Deresiewicz), closed loop\n" + "\n".join(rows))


def test_error_by_band_on_the_ramp(tmp_path: Path) -> None:
    lines = ["| true phi | " + " | ".join(f"{m} RMS (n)" for m in METHODS) + " |",
             "| --- | " + " | ".join("---" for _ in METHODS) + " |"]
    # the grip all but held (the paper's law at a gain of 1 mN a unit of phi): the load
    # ramps the true phi from 0 to 0.95 at 8 N, mu 0.5, so every band is visited
    runs = {m: _run(tmp_path, "paper-fig9", slip_method=m, law="paper", gain=0.001, mu=0.5,
                    load_profile="0:0,2:0,30:3.8", duration=30.0) for m in METHODS}
    for lo in np.arange(0.0, 1.0, 0.1):
        cells = []
        for m in METHODS:
            r = runs[m]
            band = (r["true"] >= lo) & (r["true"] < lo + 0.1)
            e = r["errors"][band]
            cells.append(f"{np.sqrt(np.mean(e**2)):.4f} ({len(e)})" if len(e) else "- (0)")
        lines.append(f"| {lo:.1f}-{lo + 0.1:.1f} | " + " | ".join(cells) + " |")
    print("\nopen-loop ramp (8 N, mu 0.5, 0 -> 3.8 N): estimation error by band of true phi\n"
          + "\n".join(lines))


def _noisy_hold(mu: float, load_n: float, noise_n: float, grip_follows: bool, seed: int = 1,
                seconds: float = 8.0) -> tuple[float, float, str, float, float]:
    """The history estimator alone (common.history_estimation) on the residual-load hold:
    a memoryless (Cattaneo-Mindlin) truth carrying ``load_n``, the template registered
    under it at 8 N, the grip then lowered to the feed-forward's start-up floor
    8 (0.5 - f_l) / 0.45 N, through the rig's 30 ms slider lag, for ``seconds``. The
    force sensor's samples (500 Hz, ``noise_n`` a sample on f_l and f_n) drive the bank
    between frames (25 fps), as the estimator service's path does; the camera's noise
    is 0.005 px. ``grip_follows``: the floor is taken from each noisy load sample (the
    controller's on_load), else from the true load. Returns (mu_hat, phi_std / phi,
    family, memory's and cattaneo's best score minus the other's)."""
    from common.history_estimation import FAMILIES, HistoryEstimator
    from common.mdr import cattaneo_displacement_m
    from common.physics import Finger, contact_radius_m, eccentricity_of_offset

    finger, ppm, noise_px, fps, rate_hz = Finger(), 3500.0, 0.005, 25.0, 500.0
    rng = np.random.default_rng(seed)
    est = HistoryEstimator(finger)
    grip = command = 8.0
    a0 = contact_radius_m(grip, finger)
    est.register(a0, load_n)
    e0 = eccentricity_of_offset(cattaneo_displacement_m(load_n, mu, a0, finger) / a0)
    lag = (1.0 / rate_hz) / (0.03 + 1.0 / rate_hz)
    last_a, last_fn = a0, grip
    r = None
    for i in range(1, int(seconds * fps)):
        path = []
        for _ in range(int(rate_hz / fps)):
            noise = float(rng.normal(0.0, noise_n))
            floor = 8.0 * (0.5 - (load_n + (noise if grip_follows else 0.0))) / 0.45
            command = max(floor, command - 50.0 / rate_hz)  # the release rate limit
            grip += lag * (command - grip)
            f_n = grip + float(rng.normal(0.0, noise_n))
            path.append((last_a * (f_n / last_fn) ** (1.0 / 3.0), load_n + noise))
        a = contact_radius_m(grip, finger)
        delta = cattaneo_displacement_m(load_n, mu, a, finger)
        e = eccentricity_of_offset(delta / a) - e0 + rng.normal(0.0, noise_px / (ppm * a) * 4 / math.pi)
        r = est.update(i / fps, a, path[-1][1], e, noise_px / ppm, 0.003, path[:-1])
        last_a, last_fn = a, grip + float(rng.normal(0.0, noise_n))
    assert r is not None
    best = (est.score + est._prior).min(axis=1)
    return (r.mu_hat, r.phi_std / r.phi, r.model, float(best[FAMILIES.index("memory")]),
            float(best[FAMILIES.index("cattaneo")]))


def test_a_noisy_load_under_a_standing_residual_load() -> None:
    """Why the hold under a residual load reads mu high (the table above, mu 0.8 and
    0.3 N): the estimator alone, the closed loop's grip replayed, three seeds each."""
    lines = ["| load noise [mN] | grip follows the noisy load | mu_hat (3 seeds) | phi_std / phi | family | "
             "memory - cattaneo best score |", "| --- | --- | --- | --- | --- | --- |"]
    for noise_mn in (0.0, 2.0, 5.0):
        for follows in (False, True):
            runs = [_noisy_hold(0.8, 0.3, noise_mn * 1e-3, follows, seed=s) for s in (1, 2, 3)]
            lines.append(f"| {noise_mn:.0f} | {'yes' if follows else 'no'} | "
                         + ", ".join(f"{r[0]:.3f}" for r in runs) + f" | {runs[0][1]:.2f} | "
                         + ", ".join(r[2] for r in runs) + " | "
                         + ", ".join(f"{r[3] - r[4]:+.1f}" for r in runs) + " |")
            print(lines[-1], flush=True)
    print("\nthe hold at 0.3 N, mu 0.8, the estimator alone\n" + "\n".join(lines))
