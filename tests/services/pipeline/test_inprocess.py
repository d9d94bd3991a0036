"""Estimator and controller on the in-process runtime: the rendered sequence, frames at
30 fps and wrench at 500 Hz on a simulated clock."""

from __future__ import annotations

import numpy as np
import pytest

from common import keys
from common.inprocess import InProcessBus
from common.messages import CurrentCommand, Frame, SlipEstimate, Wrench, encode
from services.controller.service import ControllerService, ControllerSettings
from services.estimator.service import EstimatorService, EstimatorSettings
from tests.services.pipeline import case

T0_NS = 1_700_000_000_000_000_000


def run_inprocess(frames: list[Frame], wrenches: list[Wrench], until_ns: int):
    """Feed recorded inputs at their stamps through estimator + controller; returns outputs."""
    out_slip: list[SlipEstimate] = []
    out_cmd: list[CurrentCommand] = []
    with InProcessBus(start_ns=min(frames[0].stamp_ns, wrenches[0].stamp_ns) - 1_000_000) as bus:
        bus.add(EstimatorService(EstimatorSettings()))
        # no drive on this bus to resume from: no wait for motor/state
        bus.add(ControllerService(ControllerSettings(resume_wait_ms=0.0)))
        probe = bus.runtime("probe")
        probe.subscribe(keys.SLIP, SlipEstimate, out_slip.append)
        probe.subscribe(keys.CURRENT_CMD, CurrentCommand, out_cmd.append)
        feeder = bus.runtime("feeder")
        events = sorted(
            [(m.stamp_ns, 1, m) for m in wrenches] + [(m.stamp_ns, 0, m) for m in frames],
            key=lambda e: (e[0], e[1]),
        )
        for stamp, kind, msg in events:
            bus.run_until(max(stamp, bus.now_ns))
            # raw, so the recorded seq and stamp go through unchanged
            feeder.publish_raw(keys.full_key(feeder.rig, keys.FRAME if kind == 0 else keys.WRENCH), encode(msg))
        bus.run_until(until_ns)
    return out_slip, out_cmd


def synthetic_inputs(count: int):
    frames = [Frame.from_image(case.render_frame(k), T0_NS + int(k / case.FPS * 1e9), seq=k) for k in range(count)]
    wrenches = []
    t_end = count / case.FPS + 0.1
    for i in range(int(t_end * 500)):
        t = i / 500.0
        wrenches.append(Wrench(seq=i, stamp_ns=T0_NS + int(t * 1e9), force_n=case.wrench_force(t),
                               torque_nm=(0.0, 0.0, 0.0), status=0, valid=True))
    return frames, wrenches


@pytest.fixture(scope="module")
def run():
    count = case.n_frames()
    frames, wrenches = synthetic_inputs(count)
    slip, cmd = run_inprocess(frames, wrenches, wrenches[-1].stamp_ns + 100_000_000)
    return frames, slip, cmd


def test_one_estimate_per_frame_and_phi_matches_truth(run):
    frames, slip, _ = run
    assert [s.frame_seq for s in slip] == [f.seq for f in frames]
    loaded = [s for s in slip if case.phi_at((s.stamp_ns - T0_NS) / 1e9) >= 0.2]
    assert len(loaded) > 60
    assert all(s.valid for s in loaded)
    err = [abs(s.phi - case.phi_at((s.stamp_ns - T0_NS) / 1e9)) for s in loaded]
    assert np.median(err) < 0.02 and max(err) < 0.05


def test_current_follows_the_load(run):
    _, slip, cmd = run
    by_cause = {c.cause_stamp_ns: c.current_a for c in cmd}
    stamps = [s.stamp_ns for s in slip]
    currents = [by_cause[t] for t in stamps]
    t = [(s - T0_NS) / 1e9 - case.T_NEUTRAL_S for s in stamps]
    rising = [c for ti, c in zip(t, currents, strict=True) if 1.0 < ti < 2.5]
    falling = [c for ti, c in zip(t, currents, strict=True) if ti > 3.8]
    assert rising[-1] > rising[0]
    assert falling[-1] < falling[0]


def test_same_inputs_twice_are_bit_identical():
    frames, wrenches = synthetic_inputs(40)
    end = wrenches[-1].stamp_ns + 50_000_000
    a = run_inprocess(frames, wrenches, end)
    frames2, wrenches2 = synthetic_inputs(40)
    b = run_inprocess(frames2, wrenches2, end)
    assert [encode(m) for m in a[0]] == [encode(m) for m in b[0]]
    assert [encode(m) for m in a[1]] == [encode(m) for m in b[1]]
