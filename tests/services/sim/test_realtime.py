"""The real-time, multi-process scenario: every process, the CAN protocols, the recording.

One short run (about 20 s of wall time) checked for: every key of the contract in
the MCAP, clean exits, no gross slip, and `slipgrip estimate` over the recording
reproducing the live estimates bit for bit.
"""

import argparse
import math
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest

from common import keys
from common.estimation import estimate_slip
from common.messages import SlipEstimate, decode
from common.physics import contact_radius_m, displacement_m
from common.vision import Template
from services.camera.camera import SimCameraConfig
from services.camera.sim_source import render_truth
from services.estimator.offline import live_estimates
from services.estimator.offline import main as estimate_main
from services.estimator.service import EstimatorSettings
from services.recorder.mcapio import check_file, iter_messages
from services.sim.realtime import LOOPBACK_WRENCH_LATENCY_MS, TEMPLATE_FRAMES, _estimator_args
from services.sim.scenario import run
from services.sim.scenario_config import load_scenario

CONTRACT_KEYS = ("camera/frame", "force/wrench", "estimator/slip", "controller/grip", "motor/current_cmd",
                 "motor/state", "sim/truth", "estop")
SERVICES = ("camera", "force", "motor", "estimator", "controller", "recorder", "sim")


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rt") / "demo.mcap"
    overrides = argparse.Namespace(mu=None, load_profile="0:0,2:0,2.2:1.37", law=None, gain=None, duration=6.0,
                                   seed=None, rig_youngs_modulus_pa=None, estimator_youngs_modulus_pa=None,
                                   reflex_gain=None)
    scn = load_scenario("demo", overrides)
    return run(scn, out, lockstep=False, progress=False)


def test_every_contract_key_is_recorded(realtime_run):
    check = check_file(realtime_run.mcap)
    assert check.complete
    recorded = {k.split("/", 2)[2] for k in check.message_counts}
    for key in CONTRACT_KEYS:
        assert key in recorded, key
    for service in SERVICES:
        assert f"{service}/status" in recorded, service


def test_the_loop_holds_the_load(realtime_run):
    s = realtime_run.summary
    assert s.gross_slip_events == 0
    assert s.valid_estimates > 50
    (step,) = s.steps
    assert step.peak_phi < 0.3
    assert step.final_grip_force_n == pytest.approx(step.ideal_grip_force_n, rel=0.15)


def _offline(realtime_run, out, *extra: str) -> tuple[list[bytes], list[bytes]]:
    # the live estimator's settings (the runner compensates the loopback bus's latency)
    assert estimate_main([str(realtime_run.mcap), "-o", str(out), "--wrench-latency-ms",
                          repr(LOOPBACK_WRENCH_LATENCY_MS), "--template-frames", str(TEMPLATE_FRAMES),
                          *extra]) == 0
    frames = {m.seq for m in iter_messages(realtime_run.mcap) if m.key.endswith("/" + keys.FRAME)}
    live = live_estimates(str(realtime_run.mcap))
    # frames still in flight to the recorder when it stopped have their live estimates
    # in the file but are not there themselves; the offline run can answer only the
    # rest. A frame lost before the last recorded one would be a real loss.
    recorded = [p for p in live if decode(p, SlipEstimate).frame_seq in frames]
    unrecorded = [decode(p, SlipEstimate).frame_seq for p in live if p not in recorded]
    assert len(recorded) > 100 and all(seq > max(frames) for seq in unrecorded), unrecorded
    offline = [m.payload for m in iter_messages(out)]
    # the recorder stops first, so the live estimate of the last recorded frame may
    # not be in the file
    assert 0 <= len(offline) - len(recorded) <= 1
    return recorded, offline


def _differences(live: list[bytes], offline: list[bytes]) -> list[tuple[dict, dict]]:
    out = []
    for a, b in zip(live, offline, strict=False):
        if a != b:
            out.append((asdict(decode(a, SlipEstimate)), asdict(decode(b, SlipEstimate))))
    return out


def test_offline_estimate_reproduces_the_live_one(realtime_run, tmp_path):
    live, offline = _offline(realtime_run, tmp_path / "est.mcap")
    for la, lb in _differences(live, offline):
        diff = {k: (la[k], lb[k]) for k in la if repr(la[k]) != repr(lb[k])}
        raise AssertionError(f"frame {la['frame_seq']} differs, live vs offline: {diff}")


def test_offline_estimate_by_the_recorders_times_differs_only_in_timeouts(realtime_run, tmp_path):
    """The recorder's receive times stand in for the estimator's: a frame may time
    out in one and not the other (a stall of one process), nothing else differs up to
    the first such frame. After it the history estimator (--slip-method history) has
    been fed one frame more in one run than in the other, so its state, and every
    later estimate's figures, may differ: only the frames answered must still match."""
    live, offline = _offline(realtime_run, tmp_path / "est.mcap", "--timeouts", "recorded")
    diverged = False
    for la, lb in _differences(live, offline):
        assert la["frame_seq"] == lb["frame_seq"]
        if not diverged:
            assert "wrench_timeout" in (la["reason"], lb["reason"]), (la, lb)
            diverged = True


def test_the_template_is_averaged_over_enough_frames_for_the_plateau_bias():
    """The template's image noise is one displacement error that every estimate of
    the run inherits: a plateau bias, not noise. Over the frames the runner has the
    estimator average, with the demo's camera, its one sigma in phi on the first
    plateau must be at most 0.0015, half the demo's target of 0.003 (the estimator's
    default of 10 frames gives 0.006, the bias the real-time demo had).

    One sigma of an N-frame template is that of a one-frame template over sqrt(N)
    (checked by Monte Carlo over whole templates, docs/experiments.md)."""
    scn = load_scenario("demo")
    args = _estimator_args(scn)
    n = int(args[args.index("--template-frames") + 1]) if "--template-frames" in args \
        else EstimatorSettings().template_frames
    finger, mu, phi_d, cam = scn.model.finger, scn.model.mu, scn.phi_target, scn.camera
    noisy = SimCameraConfig(fps=cam.fps, pixels_per_m=cam.pixels_per_m, noise_std=cam.noise_std,
                            blur_px=cam.blur_px)
    clean = SimCameraConfig(fps=cam.fps, pixels_per_m=cam.pixels_per_m, noise_std=0.0, blur_px=cam.blur_px)
    rng = np.random.default_rng(1)
    _, _, load_n = scn.load.steps()[0]
    grip_n = load_n / (mu * phi_d)  # where the loop holds the first plateau
    neutral = SimpleNamespace(contact_radius_m=contact_radius_m(scn.controller.initial_grip_force_n, finger),
                              displacement_m=0.0, object_slip_m=0.0)
    plateau = SimpleNamespace(contact_radius_m=contact_radius_m(grip_n, finger),
                              displacement_m=displacement_m(phi_d, mu, grip_n, finger), object_slip_m=0.0)
    target = Template.from_frames([render_truth(plateau, clean, rng)])

    def phi_against(template: Template) -> float:
        ex, ey = template.eccentricity(target.measurement)
        radius_m = target.measurement.contact_radius_px / cam.pixels_per_m
        return estimate_slip(ex, ey, radius_m, load_n, finger).phi

    reference = phi_against(Template.from_frames([render_truth(neutral, clean, rng)]))
    one_frame = [phi_against(Template.from_frames([render_truth(neutral, noisy, rng)])) - reference
                 for _ in range(60)]
    sigma = float(np.std(one_frame)) / math.sqrt(n)
    assert sigma <= 0.0015, f"{n} template frames: one sigma of the plateau bias {sigma:.4f}"
