"""Compliance calibration: the fit recovers known constants; on the simulated rig it
finds the finger's true E, and the estimator then meets its accuracy."""

import numpy as np
import pytest

from common.errors import ConfigError
from common.physics import Finger, compliance_m_per_n
from services.sim.calibrate import fit_compliance, main


def test_fit_recovers_slope_despite_offset_and_curvature():
    f_l = np.linspace(0.03, 0.5, 80)
    finger = Finger(youngs_modulus_pa=62_000)
    a = 0.014
    c = compliance_m_per_n(a, finger)
    delta = 2e-6 + c * f_l * (1 + f_l / (6 * 0.5 * 15.0)) + np.random.default_rng(1).normal(0, 1e-7, f_l.size)
    fit = fit_compliance(f_l, delta, np.full_like(f_l, a), finger.poisson_ratio)
    assert fit.shear_modulus_pa == pytest.approx(finger.shear_modulus_pa, rel=2e-3)
    assert fit.youngs_modulus_pa == pytest.approx(62_000, rel=2e-3)


def test_fit_needs_data():
    with pytest.raises(ConfigError, match="usable frames"):
        fit_compliance(np.array([0.1]), np.array([1e-4]), np.array([0.01]), 0.48)


def test_sim_calibration_finds_the_true_modulus(tmp_path, capsys):
    toml = tmp_path / "rig.toml"
    assert main(["compliance", "--sim", "--rig-youngs-modulus-pa", "60000", "--write", str(toml)]) == 0
    out = capsys.readouterr().out
    e_eff = float(out.split("E_eff = ")[1].split(" Pa")[0])
    assert e_eff == pytest.approx(60000, rel=0.005)
    assert f"youngs_modulus_pa = {e_eff:.1f}" in toml.read_text()


def test_bad_calls_exit_2(tmp_path, capsys):
    assert main(["compliance"]) == 2
    assert main(["compliance", str(tmp_path / "missing.mcap")]) == 2
    assert "slipgrip calibrate:" in capsys.readouterr().err
