"""The history estimator in short lockstep runs of the whole loop (camera, estimator,
controller, recorder code on the in-process runtime), off the ideal path: a load
from the first frame, and a contact with memory. The long tables are
bench/test_slip_history.py's."""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import math

import numpy as np
import pytest

from common import keys
from common.messages import SimTruth, SlipEstimate, decode
from services.recorder.mcapio import iter_messages
from services.sim.scenario import run
from services.sim.scenario_config import add_override_args, load_scenario


def _overrides(**values: object) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_override_args(p)
    # as flags: since 3dd6821 load_scenario reads only the flags the parser saw given
    return p.parse_args([a for k, v in values.items() for a in (f"--{k.replace('_', '-')}", str(v))])


def _errors(mcap) -> tuple[np.ndarray, list[SimTruth]]:
    """Estimated minus true phi at each valid estimate's stamp, and the truths."""
    truths: list[SimTruth] = []
    estimates: list[SlipEstimate] = []
    for m in iter_messages(mcap, keys="slipgrip/**"):
        if m.key.endswith("/" + keys.SIM_TRUTH):
            truths.append(decode(m.payload, SimTruth))
        elif m.key.endswith("/" + keys.SLIP):
            estimates.append(decode(m.payload, SlipEstimate))
    stamps = [t.stamp_ns for t in truths]
    errors = []
    for e in estimates:
        if e.valid:
            i = min(bisect.bisect_left(stamps, e.stamp_ns), len(truths) - 1)
            errors.append(e.phi - truths[i].phi)
    return np.array(errors), truths


def test_a_load_from_the_first_frame_is_estimated(tmp_path) -> None:
    """The user's case of issue 13: the load ramps from t = 0 (the old template,
    averaged under the ramp, put the estimate 0.12 below the truth all run)."""
    scn = load_scenario("paper-fig9", _overrides(law="feedforward", mu=0.55, duration=12.0,
                                                 load_profile="0:0,4:0.9,12:1.8"))
    result = run(scn, tmp_path / "ramp.mcap", lockstep=True, progress=False)
    errors, _ = _errors(result.mcap)
    assert len(errors) > 200
    rms = math.sqrt(float(np.mean(errors**2)))
    print(f"load from the first frame, mu 0.55: RMS {rms:.4f} over {len(errors)} valid estimates")
    assert rms <= 0.03
    # the summary's figures are over the scenario, before the closing estop lets go
    assert result.summary.gross_slip_events == 0
    assert max(st.peak_phi for st in result.summary.steps) <= 0.2 + 0.05


@pytest.mark.parametrize("mu", [0.55, 0.8])
def test_a_residual_load_at_registration_and_a_grip_lowered_under_it(tmp_path, mu: float) -> None:
    """0.3 N on the contact from the first frame: the template is registered under it
    and compensated, then the feed-forward law lowers the grip under the standing
    load, where a memoryless contact and one with memory read different mu from the
    same frames (scored alike): the estimate takes the lower mu, so the grip is
    enough when the load then ramps (before, true phi reached 0.286 at mu 0.55).
    At mu 0.8 the hold still reads mu 1.0-1.1 with phi_std a fifth of phi; the
    feed-forward reads mu at phi + phi_std, so the grip holds (0.252 at the estimate)."""
    scn = load_scenario("paper-fig9", _overrides(law="feedforward", mu=mu, duration=14.0,
                                                 load_profile="0:0.3,10:0.3,12:1.5"))
    result = run(scn, tmp_path / "residual.mcap", lockstep=True, progress=False)
    errors, _ = _errors(result.mcap)
    assert len(errors) > 200
    rms = math.sqrt(float(np.mean(errors**2)))
    peak = max(st.peak_phi for st in result.summary.steps)
    print(f"residual 0.3 N, mu {mu}: RMS {rms:.4f} over {len(errors)} valid estimates, peak phi {peak:.3f}")
    assert rms <= 0.03
    assert result.summary.gross_slip_events == 0
    assert peak <= 0.2 + 0.05


@pytest.mark.parametrize(("method", "bound"), [("history", 0.03), ("inversion", None)])
def test_a_load_cycle_on_a_contact_with_memory(tmp_path, method: str, bound: float | None) -> None:
    """Up to 2 N, down to 0.8 N, up again, on the memory contact in closed loop: the
    history estimate stays right; the per-frame inversion reads the unloading as slip."""
    scn = load_scenario("load-cycle", _overrides(duration=14.0, slip_method=method))
    result = run(scn, tmp_path / f"cycle-{method}.mcap", lockstep=True, progress=False)
    errors, _ = _errors(result.mcap)
    rms = math.sqrt(float(np.mean(errors**2))) if len(errors) else math.inf
    print(f"load-cycle, {method}: RMS {rms:.4f} over {len(errors)} valid estimates")
    if bound is not None:
        assert len(errors) > 200
        assert rms <= bound
        assert float(np.max(np.abs(errors))) <= 0.05
        assert result.summary.gross_slip_events == 0
    else:
        assert rms > 0.1  # the baseline the history method is measured against


@pytest.mark.parametrize(("axis", "offset_m"), [("y", 0.3e-3), ("y", -0.3e-3), ("x", 0.3e-3)])
def test_a_dot_drawn_off_the_apex_leaves_the_estimate_right(tmp_path, axis: str, offset_m: float) -> None:
    """A hand-drawn dot 0.3 mm off the finger's apex, along the load (y) or across it
    (x): the template is registered at the 5 N start-up grip, the load step comes at a
    larger contact, and the template's offset is subtracted in pixels, so the
    estimate does not read d0 (1 - a / a0) as displacement (with eqs. 14-15's
    normalised difference, at +0.3 mm along y: the grip ran to its 60 N ceiling, 4.4
    times the ideal, and no estimate on the plateau was valid; docs/experiments.md)."""
    scn = load_scenario("demo", _overrides(duration=9.0))
    camera = dataclasses.replace(scn.camera, **{f"dot_offset_{axis}_m": offset_m})
    scn = dataclasses.replace(scn, camera=camera)
    result = run(scn, tmp_path / f"dot-{axis}.mcap", lockstep=True, progress=False)
    errors, _ = _errors(result.mcap)
    assert len(errors) > 100
    rms = math.sqrt(float(np.mean(errors**2)))
    step = result.summary.steps[0]
    bias = step.plateau_bias
    ratio = step.final_grip_force_n / step.ideal_grip_force_n
    print(f"dot {offset_m * 1e3:+.1f} mm along {axis}: RMS {rms:.4f}, plateau bias {bias:+.4f}, f_g / ideal {ratio:.3f}")
    assert rms <= 0.03
    assert bias is not None and abs(bias) <= 0.015
    assert 0.9 <= ratio <= 1.1
    assert result.summary.gross_slip_events == 0
