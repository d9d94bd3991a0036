"""`slipgrip estimate`: offline over a recording reproduces the live estimates bit for bit."""

import argparse
import csv

import pytest

from services.estimator.offline import live_estimates, main
from services.recorder.mcapio import check_file, iter_messages
from services.sim.scenario import run
from services.sim.scenario_config import load_scenario


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "demo.mcap"
    overrides = argparse.Namespace(mu=None, load_profile="0:0,1.5:0,1.7:1.37", law=None, gain=None,
                                   duration=4.0, seed=None, rig_youngs_modulus_pa=None,
                                   estimator_youngs_modulus_pa=None)
    run(load_scenario("demo", overrides), out, lockstep=True, progress=False)
    return out


def test_reproduces_live_estimates_bit_for_bit(recording, tmp_path, capsys):
    out = tmp_path / "est.mcap"
    assert main([str(recording), "-o", str(out), "--csv", str(tmp_path / "est.csv")]) == 0
    assert "x real time" in capsys.readouterr().out
    live = live_estimates(str(recording))
    offline = [m.payload for m in iter_messages(out)]
    assert len(live) == 100 and offline == live
    check = check_file(out)  # CRCs validated
    assert check.complete and check.message_counts == {"slipgrip/rig0/estimator/slip": 100}
    rows = list(csv.DictReader((tmp_path / "est.csv").open()))
    assert len(rows) == 100 and sum(r["valid"] == "1" for r in rows) > 40


def test_changed_settings_change_the_estimates(recording, tmp_path):
    out = tmp_path / "est-linear.mcap"
    assert main([str(recording), "-o", str(out), "--eccentricity", "linear", "--remap", "estimator/slip_linear"]) == 0
    msgs = list(iter_messages(out))
    assert {m.key for m in msgs} == {"slipgrip/rig0/estimator/slip_linear"}
    assert [m.payload for m in msgs] != live_estimates(str(recording))


def test_bad_input_exits_2(tmp_path, capsys):
    assert main([str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "o.mcap")]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert main([str(tmp_path / "junk.mcap"), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "slipgrip estimate:" in capsys.readouterr().err
