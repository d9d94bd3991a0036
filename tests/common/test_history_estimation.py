"""The history estimator against contacts with and without memory.

The truth is a finer MDR row (2000 springs, against the estimator's 600) or the
closed-form Cattaneo-Mindlin state; the camera is the exact disc relation with
noise of 0.01 px at 3500 px/m on the eccentricity. The per-frame inversion is
run on the same readings as the baseline.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from common.estimation import estimate_from_displacement
from common.history_estimation import HistoryEstimator
from common.mdr import SpringRows, cattaneo_displacement_m
from common.physics import Finger, contact_radius_m, eccentricity_of_offset, offset_of_eccentricity

FINGER = Finger()
PPM = 3500.0
NOISE_PX = 0.01
FPS = 25.0


def profile(*points: tuple[float, float]) -> Callable[[float], float]:
    ts, fs = zip(*points, strict=True)
    return lambda t: float(np.interp(t, ts, fs))


def run(mu: float, grip: Callable[[float], float], load: Callable[[float], float], *,
        memory: bool = True, duration_s: float = 30.0, registered_load_n: float = 0.0,
        finger_truth: Finger = FINGER, seed: int = 1) -> dict[str, np.ndarray]:
    """Feed the estimator a simulated history; returns per-frame truth and estimates."""
    rng = np.random.default_rng(seed)
    truth = SpringRows(finger_truth, [mu], springs=2000)
    est = HistoryEstimator(FINGER)
    a0 = contact_radius_m(grip(0.0), finger_truth)
    d0 = truth.step(a0, registered_load_n)[0] if memory else cattaneo_displacement_m(
        registered_load_n, mu, a0, finger_truth)
    est.register(a0, registered_load_n)
    e0 = eccentricity_of_offset(d0 / a0)
    out: dict[str, list[float]] = {k: [] for k in ("phi", "std", "true", "inv", "load", "chi2")}
    for i in range(int(duration_s * FPS)):
        t = i / FPS
        f_g, f_l = grip(t), load(t)
        a = contact_radius_m(f_g, finger_truth)
        d = truth.step(a, f_l)[0] if memory else cattaneo_displacement_m(f_l, mu, a, finger_truth)
        e = eccentricity_of_offset(d / a) - e0 + rng.normal(0.0, NOISE_PX / (PPM * a) * 4 / math.pi)
        r = est.update(t, a, f_l, e, NOISE_PX / PPM, 0.003)
        inv = estimate_from_displacement(a * offset_of_eccentricity(min(abs(e), 1.0)), a, f_l, FINGER)
        out["phi"].append(r.phi if r.phi_std <= 0.05 else math.nan)
        out["std"].append(r.phi_std)
        out["true"].append(f_l / (mu * f_g))
        out["inv"].append(inv.phi if inv.valid else math.nan)
        out["load"].append(f_l)
        out["chi2"].append(r.chi2_per_frame)
    return {k: np.array(v) for k, v in out.items()}


def errors(r: dict[str, np.ndarray], key: str = "phi") -> np.ndarray:
    err = r[key] - r["true"]
    return err[(r["load"] > 0.05) & np.isfinite(err)]


GRIP = 8.0


def cycles(mu: float) -> Callable[[float], float]:
    """Up, partly down, up again, down, up: fractions of mu f_g."""
    return profile((0, 0), (6, 0.6 * mu * GRIP), (12, 0.2 * mu * GRIP), (18, 0.6 * mu * GRIP),
                   (24, 0.3 * mu * GRIP), (30, 0.7 * mu * GRIP))


@pytest.mark.parametrize("mu", [0.3, 0.5, 0.8, 1.0])
def test_load_cycles_with_memory_are_tracked_where_the_inversion_fails(mu: float) -> None:
    r = run(mu, lambda t: GRIP, cycles(mu))
    err = errors(r)
    assert len(err) > 0.9 * np.count_nonzero(r["load"] > 0.05)  # almost every frame is estimated
    assert np.sqrt(np.mean(err**2)) <= 0.03
    assert np.max(np.abs(err)) <= 0.08
    inverted = errors(r, "inv")
    assert np.sqrt(np.mean(inverted**2)) > 0.2  # the per-frame inversion reads unloading as slip


@pytest.mark.parametrize("mu", [0.3, 0.5, 0.8, 1.0])
def test_a_grip_raised_and_lowered_under_load_is_not_read_as_slip(mu: float) -> None:
    grip = profile((0, GRIP), (10, GRIP), (15, 2 * GRIP), (20, 2 * GRIP), (25, GRIP))
    r = run(mu, grip, profile((0, 0), (5, 0.5 * mu * GRIP), (30, 0.5 * mu * GRIP)))
    err = errors(r)
    assert np.sqrt(np.mean(err**2)) <= 0.03
    doubled = (np.arange(len(r["true"])) / FPS >= 15) & (np.arange(len(r["true"])) / FPS < 20)
    # at twice the grip the true phi halves to 0.25; the estimate follows it down
    assert np.nanmax(np.abs(r["phi"][doubled] - 0.25)) < 0.03
    assert np.nanmin(r["inv"][doubled]) > 0.6  # where the inversion reads approaching slip


def test_a_contact_without_memory_is_recognised() -> None:
    """The paper's memoryless contact, with a grip change: the cattaneo family fits."""
    mu = 0.5
    grip = profile((0, GRIP), (10, GRIP), (15, 2 * GRIP), (20, 2 * GRIP), (25, GRIP))
    r = run(mu, grip, profile((0, 0), (5, 0.5 * mu * GRIP), (30, 0.5 * mu * GRIP)), memory=False)
    err = errors(r)
    assert np.sqrt(np.mean(err**2)) <= 0.03


@pytest.mark.parametrize("mu", [0.3, 0.8])
def test_a_residual_load_at_registration_is_compensated(mu: float) -> None:
    residual = 0.4
    r = run(mu, lambda t: GRIP, profile((0, residual), (10, residual), (15, 0.6 * mu * GRIP),
                                        (30, 0.6 * mu * GRIP)), registered_load_n=residual)
    err = errors(r)
    # while the load stands still at the template's own, nothing is known about mu:
    # the estimates say so (phi_std) instead of guessing
    still = np.arange(len(r["true"])) / FPS < 10
    assert np.all(r["std"][still] > 0.05)
    assert np.sqrt(np.mean(err**2)) <= 0.03


def test_phi_std_grows_when_the_model_and_the_data_disagree() -> None:
    """A finger 10 % stiffer than the estimator assumes: the fit is worse than the noise."""
    mu = 0.5
    load = profile((0, 0), (10, 0.7 * mu * GRIP), (20, 0.2 * mu * GRIP), (30, 0.7 * mu * GRIP))
    good = run(mu, lambda t: GRIP, load)
    stiff = run(mu, lambda t: GRIP, load, finger_truth=Finger(youngs_modulus_pa=55e3))
    assert stiff["chi2"][-1] > 10 * good["chi2"][-1]
    late = slice(-100, None)
    assert np.median(stiff["std"][late]) > 3 * np.median(good["std"][late])


RATE_HZ = 500.0  # the force sensor's samples between frames


def run_sampled(mu: float, grip_n: float, load: Callable[[float], float], *, noise_n: float,
                memory: bool, duration_s: float, seed: int = 1) -> dict[str, np.ndarray]:
    """As :func:`run` at a steady grip, with the force sensor's samples between frames
    (``noise_n`` on each, f_l and f_n) driving the bank through ``path``, as the
    estimator service does; the truth sees the load without the sensor's noise.
    The caller's ``force_noise_n`` is the service's default, 3 mN."""
    rng = np.random.default_rng(seed)
    truth = SpringRows(FINGER, [mu], springs=2000)
    est = HistoryEstimator(FINGER)
    a = contact_radius_m(grip_n, FINGER)
    est.register(a, 0.0)
    per_frame = int(RATE_HZ / FPS)
    out: dict[str, list[float]] = {k: [] for k in ("phi", "true", "load", "mu")}
    for i in range(1, int(duration_s * FPS)):
        t = i / FPS
        path = [(a * (1.0 + rng.normal(0.0, noise_n) / grip_n) ** (1.0 / 3.0),
                 load(t - (per_frame - j) / RATE_HZ) + rng.normal(0.0, noise_n)) for j in range(per_frame)]
        f_l = load(t)
        d = truth.step(a, f_l)[0] if memory else cattaneo_displacement_m(f_l, mu, a, FINGER)
        e = eccentricity_of_offset(d / a) + rng.normal(0.0, 0.005 / (PPM * a) * 4 / math.pi)
        r = est.update(t, a, f_l + rng.normal(0.0, noise_n), e, 0.005 / PPM, 0.003, path[:-1])
        out["phi"].append(r.phi if r.phi_std <= 0.05 else math.nan)
        out["true"].append(f_l / (mu * grip_n))
        out["load"].append(f_l)
        out["mu"].append(r.mu_hat)
    return {k: np.array(v) for k, v in out.items()}


def test_the_sensors_noise_on_a_held_load_is_not_read_as_reversals() -> None:
    """The demo's plateau (mu 0.5, 1.37 N on 13.7 N: phi 0.2) on a contact without
    memory, the load's samples with the real-time board's 4.7 mN of noise on f_l
    (docs/experiments.md) against the 3 mN the caller says; five seeds. Every down-up
    of the noise was an unloading and a reloading of the memory family, which
    remembered them: mu_hat 0.511 and a plateau bias of -0.0040 over the seeds (the
    size of the real-time demo's, which the closed loop's is not made of: see
    docs/experiments.md). Through the play the bank sees no reversal the noise makes."""
    mu, grip = 0.5, 13.7
    biases, mus = [], []
    for seed in range(1, 6):
        r = run_sampled(mu, grip, profile((0, 0), (1, 0), (1.2, 1.37), (20, 1.37)), noise_n=0.0047,
                        memory=False, duration_s=12.0, seed=seed)
        plateau = np.arange(1, len(r["phi"]) + 1) / FPS >= 2.2
        biases.append(float(np.nanmean(r["phi"][plateau] - r["true"][plateau])))
        mus.append(float(r["mu"][-1]))
    print("plateau bias " + ", ".join(f"{b:+.4f}" for b in biases) + "; mu_hat "
          + ", ".join(f"{m:.4f}" for m in mus) + f" (true {mu})")
    assert abs(np.mean(biases)) <= 0.0015
    assert abs(np.mean(mus) / mu - 1.0) <= 0.005


@pytest.mark.parametrize("mu", [0.3, 1.0])
def test_real_reversals_under_the_sensors_noise_are_kept(mu: float) -> None:
    """The load cycles on a contact with memory, the load's samples noisy (2 mN, the
    lockstep rig's): the reversals (hundreds of mN) pass the play, and the estimate
    tracks the memorised state as in the noise-free test above (RMS 0.0055 and
    0.0026 at mu 0.3 and 1.0 before the play, 0.0056 and 0.0027 with it)."""
    r = run_sampled(mu, GRIP, cycles(mu), noise_n=0.002, memory=True, duration_s=30.0)
    err = errors(r)
    assert len(err) > 0.9 * np.count_nonzero(r["load"] > 0.05)
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"mu {mu}: RMS {rms:.4f}, worst {np.max(np.abs(err)):.3f} over {len(err)} frames")
    assert rms <= 0.03
    assert np.max(np.abs(err)) <= 0.08
