"""Scenarios in lockstep: outputs, determinism, overrides, the closed loop's behaviour."""

import json
import math

import pytest

from common.errors import ConfigError
from services.recorder.mcapio import iter_messages
from services.sim.scenario import _load_label, main, run
from services.sim.scenario_config import load_scenario
from services.sim.world import LoadProfile


def _overrides(**kw):
    import argparse

    base = dict(mu=None, load_profile=None, law=None, gain=None, duration=None, seed=None,
                rig_youngs_modulus_pa=None, estimator_youngs_modulus_pa=None, reflex_gain=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_overrides_and_errors():
    s = load_scenario("paper-fig8", _overrides(mu=0.8, law="normalized", duration=5, load_profile="0:0,1:1"))
    assert s.model.mu == 0.8 and s.controller.control.law == "normalized"
    assert s.controller.control.gain == 2.5  # the law's default gain, not the file's paper gain
    assert s.duration_s == 5 and s.load.at(2) == 1.0
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("nope")
    with pytest.raises(ConfigError, match="load-profile"):
        load_scenario("demo", _overrides(load_profile="a:b"))


@pytest.fixture(scope="module")
def short_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo.mcap"
    scn = load_scenario("demo", _overrides(duration=7.0, load_profile="0:0,2:0,2.2:1.37,5:1.37,5.2:2.74"))
    return scn, run(scn, out, lockstep=True, progress=False)


def test_lockstep_writes_mcap_png_and_summary(short_demo):
    scn, result = short_demo
    assert result.png.stat().st_size > 10_000
    doc = json.loads(result.summary_json.read_text())
    assert doc["scenario"] == "demo" and len(doc["steps"]) == 2
    keys = {m.key.split("/", 2)[2] for m in iter_messages(result.mcap)}
    for k in ("camera/frame", "force/wrench", "estimator/slip", "controller/grip", "motor/current_cmd",
              "motor/state", "sim/truth"):
        assert k in keys


def test_feedforward_holds_phi_near_target_without_gross_slip(short_demo):
    _, result = short_demo
    s = result.summary
    assert s.gross_slip_events == 0
    assert s.rms_phi_error is not None and s.rms_phi_error < 0.03
    for step in s.steps:
        assert step.peak_phi < 0.25
        assert step.settling_time_s is not None and step.settling_time_s <= 0.5


def test_same_lockstep_run_twice_is_identical(short_demo, tmp_path):
    scn, first = short_demo
    second = run(scn, tmp_path / "again.mcap", lockstep=True, progress=False)
    a = [(m.key, m.payload, m.log_time_ns) for m in iter_messages(first.mcap)]
    b = [(m.key, m.payload, m.log_time_ns) for m in iter_messages(second.mcap)]
    assert a == b
    assert first.summary == second.summary


def test_cli_bad_scenario_exits_2(capsys):
    assert main(["nope", "--lockstep"]) == 2
    assert "unknown scenario" in capsys.readouterr().err


@pytest.mark.parametrize("reflex", [0.0, 0.5])
def test_gross_slip_reflex_stops_the_slide(tmp_path, reflex):
    from common.messages import SimTruth, decode

    scn = load_scenario("slip", _overrides(reflex_gain=reflex))
    result = run(scn, tmp_path / "slip.mcap", lockstep=True, progress=False)
    truths = [decode(m.payload, SimTruth) for m in iter_messages(result.mcap, keys="slipgrip/rig0/sim/truth")]
    assert result.summary.gross_slip_events >= 1
    if reflex:
        assert not truths[-1].gross_slip and truths[-1].object_slip_m < 0.1
        assert truths[-1].grip_force_n > 2.0 / 0.3
    else:
        assert truths[-1].gross_slip and truths[-1].object_slip_m > 1.0


def test_a_long_load_profile_is_named_by_its_size_in_the_figure_title() -> None:
    short = LoadProfile.parse("0:0,4:1.37,12:2.74")
    assert _load_label(short) == f"{short.text()} (t:N)"
    points = tuple((t * 0.35, 2.0 + math.sin(t)) for t in range(5000))  # a long sine
    label = _load_label(LoadProfile(points))
    assert label == f"5000 points, {min(f for _, f in points):g} to {max(f for _, f in points):g} N over 1749.65 s"
