"""``sim/stats``: the latest truth and the scenario time, asked by the real-time run's
progress line instead of taking every ``sim/truth``. The rig's own code on the
in-process bus (the reply against the truth it published), and a real sim process
on a real zenoh session (the progress line's ``truth_line``)."""

from __future__ import annotations

import json
import re
import signal

import zenoh

from common import keys
from common.inprocess import InProcessBus
from common.messages import SimTruth
from services.sim.realtime import truth_line
from services.sim.rig import STATS_KEY, RigService, RigSimSettings
from services.sim.world import LoadProfile
from tests.conftest import ProcessManager, wait_until


def test_stats_reply_is_the_latest_truth_and_the_scenario_time() -> None:
    truths: list[SimTruth] = []
    with InProcessBus(status_period_s=None) as bus:
        bus.add(RigService(RigSimSettings(load=LoadProfile(((0.0, 0.0), (1.0, 0.2))), start_on_query=True)))
        bus.runtime("listener").subscribe(keys.SIM_TRUTH, SimTruth, truths.append)
        bus.run_for(0.2)
        before = json.loads(bus.query(STATS_KEY))
        assert before["started"] is False and before["scenario_time_s"] == 0.0
        bus.query("sim/start")
        bus.run_for(0.5)
        doc = json.loads(bus.query(STATS_KEY))
    assert doc["started"] is True and 0.49 <= doc["scenario_time_s"] <= 0.51
    last = truths[-1]
    truth = doc["truth"]
    # the reply describes the world after the last step; the last truth the step before
    assert truth["stamp_ns"] >= last.stamp_ns
    assert truth["mu"] == last.mu and truth["gross_slip"] is last.gross_slip is False
    assert abs(truth["load_force_n"] - last.load_force_n) < 0.001 and truth["load_force_n"] > 0.09
    assert abs(truth["grip_force_n"] - last.grip_force_n) < 0.001
    assert abs(truth["phi"] - last.phi) < 0.01 and 0 < truth["phi"] < 1


def test_truth_line_asks_a_running_sim(processes: ProcessManager, zenoh_router: str,
                                       zenoh_session: zenoh.Session, rig_name: str) -> None:
    assert truth_line(zenoh_session, rig_name, timeout_s=0.2) == ""  # no sim: no line, no error
    sim = processes.python("-m", "services.sim", "--rig", rig_name, "--connect", zenoh_router,
                           "--devices", "direct", name="sim")
    line = wait_until(lambda: truth_line(zenoh_session, rig_name, timeout_s=0.5) or not sim.alive,
                      30.0, what="a truth line from the sim")
    assert sim.alive, sim.output()
    assert isinstance(line, str) and re.fullmatch(r"phi +[0-9.]+  f_g +[0-9.]+ N  f_l +[0-9.]+ N", line), line
    assert sim.stop(signal.SIGTERM, timeout_s=10.0) == 0, sim.output()
