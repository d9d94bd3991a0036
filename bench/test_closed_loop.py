"""Closed-loop experiments on the simulated rig, lockstep (prints the tables of issue 6).

Run with `make bench` or `pytest -s -m bench bench/test_closed_loop.py`.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from dataclasses import replace
from pathlib import Path

import pytest

from services.sim.calibrate import fit_from_recording, run_sim_calibration
from services.sim.scenario import run
from services.sim.scenario_config import load_scenario

pytestmark = pytest.mark.bench

NOTES_SETTLING_S = {1.0: "12", 0.8: "15", 0.5: "24", 0.3: "> 34"}  # docs/physics.md (calc), load doubled


def _o(**kw):
    base = dict(mu=None, load_profile=None, law=None, gain=None, duration=None, seed=None,
                rig_youngs_modulus_pa=None, estimator_youngs_modulus_pa=None, reflex_gain=None)
    base.update(kw)
    return argparse.Namespace(**base)


def _fmt(x, spec=".2f", none="never"):
    return none if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _run(name, tmp, load_lead_ms=None, **overrides):
    scn = load_scenario(name, _o(**overrides))
    if load_lead_ms is not None:
        scn = replace(scn, controller=replace(scn.controller, load_lead_ms=load_lead_ms))
    tag = "-".join(f"{k}{v}" for k, v in sorted(overrides.items()))
    return scn, run(scn, Path(tmp) / f"{name}-{tag}.mcap", lockstep=True, progress=False)


def test_paper_figures_and_laws_over_mu():
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mu in (0.3, 0.5, 0.8, 1.0):
            # the feed-forward law as the demo runs it: 30 ms of load lead
            for law, extra in (("paper", {}), ("feedforward", {"gain": 0.5, "load_lead_ms": 30.0})):
                _, res = _run("paper-fig8", tmp, mu=mu, law=law, **extra)
                rows.append((mu, law, res.summary, res.wall_s))
    print("\n\npaper-fig8 timeline (loads 1.37 N at 23 s, 2.74 N at 57 s, 80 s), lockstep")
    print("| mu | law | step | settle true [s] | settle est. [s] | peak phi | slips | f_g / ideal [N] | RMS err | notes (calc) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for mu, law, s, _ in rows:
        for i, st in enumerate(s.steps, 1):
            note = NOTES_SETTLING_S.get(mu, "") if (law == "paper" and i == 2) else ""
            print(f"| {mu} | {law} | {i} | {_fmt(st.settling_time_s)} | {_fmt(st.settling_time_estimated_s)} | "
                  f"{st.peak_phi:.3f} | {st.gross_slip_events} | {st.final_grip_force_n:.2f} / "
                  f"{st.ideal_grip_force_n:.2f} | {_fmt(st.rms_phi_error, '.4f', 'n/a')} | {note} |")
    print("| | | all | | | | | | RMS over the run | wall [s] |")
    for mu, law, s, wall in rows:
        print(f"| {mu} | {law} | - | | | | {s.gross_slip_events} | | {_fmt(s.rms_phi_error, '.4f', 'n/a')} | {wall:.1f} |")
    for mu, law, s, _ in rows:
        assert s.gross_slip_events == 0, (mu, law)
        if law == "feedforward":
            for st in s.steps:
                assert st.peak_phi <= 0.25 and st.settling_time_s is not None and st.settling_time_s <= 0.5


def test_compliance_calibration_before_and_after():
    with tempfile.TemporaryDirectory() as tmp:
        cal = Path(tmp) / "cal.mcap"
        run_sim_calibration(cal, rig_youngs_modulus_pa=60_000.0)
        fit = fit_from_recording(cal, 0.48)
        results = {}
        for label, e_est in (("nominal 50 kPa", None), (f"calibrated {fit.youngs_modulus_pa:.0f} Pa", fit.youngs_modulus_pa),
                             ("true 60 kPa", 60_000.0)):
            _, res = _run("demo", tmp, rig_youngs_modulus_pa=60_000.0, estimator_youngs_modulus_pa=e_est)
            results[label] = res.summary
    print("\n\nrig finger E = 60 kPa (G 20 % above the estimator's nominal), demo scenario, lockstep")
    print(f"calibration: E_eff = {fit.youngs_modulus_pa:.1f} Pa from {fit.frames} frames")
    print("| estimator's E | valid estimates | RMS(phi_hat - phi) | gross slips |")
    print("|---|---|---|---|")
    for label, s in results.items():
        print(f"| {label} | {s.valid_estimates} / {s.frames} | {_fmt(s.rms_phi_error, '.4f', 'n/a')} | {s.gross_slip_events} |")
    calibrated = [s for k, s in results.items() if k.startswith("calibrated")][0]
    assert calibrated.rms_phi_error is not None and calibrated.rms_phi_error < 0.03


def test_ramp_and_sine_without_gross_slip():
    from common.messages import SimTruth, decode
    from services.recorder.mcapio import iter_messages

    print("\n\nramp and sine loads, feed-forward law, lockstep")
    print("| scenario | gross slips | max true phi | RMS err |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("ramp", "sine"):
            scn, res = _run(name, tmp)
            truths = [decode(m.payload, SimTruth) for m in iter_messages(res.mcap, keys="slipgrip/rig0/sim/truth")]
            end_ns = truths[0].stamp_ns + int(scn.duration_s * 1e9)  # the closing estop is not the scenario
            phis = [t.phi for t in truths if t.stamp_ns <= end_ns]
            print(f"| {name} | {res.summary.gross_slip_events} | {max(phis):.3f} | {_fmt(res.summary.rms_phi_error, '.4f', 'n/a')} |")
            assert res.summary.gross_slip_events == 0
