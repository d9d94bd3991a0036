"""Stamps from the wrong clock (issue 14): a frame, a wrench or an estimate stamped an
hour ahead (or behind) is rejected, counted and reported, and the data after it are
used as if it had not come. In-process runtime, the services' own subscriptions."""

from __future__ import annotations

from common import keys
from common.clock import STAMP_IN_FUTURE, STAMP_TOO_OLD, StampCheck, stamp_problem
from common.inprocess import InProcessBus
from common.messages import CurrentCommand, Frame, SlipEstimate, Wrench
from common.physics import Finger, displacement_m, grip_force_for_radius_n
from common.render import render_contact
from services.controller.service import ControllerService, ControllerSettings
from services.estimator.service import EstimatorService, EstimatorSettings

T0 = 1_800_000_000_000_000_000
MS = 1_000_000
HOUR = 3600 * 1_000_000_000
PPM, A_PX = 3500.0, 45.0
GRIP_N = grip_force_for_radius_n(A_PX / PPM, Finger())


def test_the_bound() -> None:
    assert stamp_problem(T0 + HOUR, T0) == STAMP_IN_FUTURE
    assert stamp_problem(T0 - HOUR, T0) == STAMP_TOO_OLD
    assert stamp_problem(T0 + 4_000 * MS, T0) is None


def test_a_stream_that_keeps_another_clock_is_taken_after_a_run_of_it() -> None:
    """A recording replayed with its own stamps (a day old), or a host's clock off: after
    REANCHOR_AFTER messages in a row at one offset the stream's offset is taken (and
    reported); an outlier among them is still rejected."""
    check, said = StampCheck(), list[str]()
    day = 24 * HOUR
    verdicts = [check.reject("frame", T0 - day + i * 40 * MS, T0 + i * 40 * MS, said.append) for i in range(40)]
    n = StampCheck.REANCHOR_AFTER
    assert verdicts == [True] * (n - 1) + [False] * (40 - n + 1)
    assert check.rejected == {"frame:stamp_too_old": n - 1}
    assert check.offsets_s["frame"] == -day * 1e-9
    assert any("taken as the stream's offset" in text for text in said)
    assert check.reject("frame", T0 + 41 * 40 * MS, T0 + 41 * 40 * MS, said.append)  # now the outlier
    assert not check.reject("wrench", T0, T0, said.append)  # each stream its own


def test_the_lag_says_the_skew_a_receiver_sees() -> None:
    """A sender 30 ms ahead with 2-5 ms of latency: the least lag is -28 ms, the skew
    a user of two hosts reads in estimator/stats; a rejected message is not in it."""
    check = StampCheck()
    for i in range(100):
        now = T0 + i * 40 * MS
        assert not check.reject("frame", now + 30 * MS - (2 + i % 4) * MS, now, print)
    assert check.reject("frame", T0 + HOUR, T0 + 100 * 40 * MS, print)
    lag = check.lags_s["frame"]
    assert abs(lag["min_s"] - (-0.028)) < 1e-9 and abs(lag["last_s"] - (-0.025)) < 1e-9
    assert "wrench" not in check.lags_s


def _wrench(stamp_ns: int, load_n: float) -> Wrench:
    return Wrench(stamp_ns=stamp_ns, force_n=(0.0, load_n, -GRIP_N), torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)


def test_an_estimator_takes_the_frames_after_one_stamped_an_hour_ahead() -> None:
    phi, mu = 0.3, 0.5
    load = phi * mu * GRIP_N
    d_px = displacement_m(phi, mu, GRIP_N, Finger()) * PPM
    out: list[SlipEstimate] = []
    with InProcessBus(start_ns=T0) as bus:
        est = EstimatorService(EstimatorSettings(template_frames=3))
        bus.add(est)
        bus.runtime("probe").subscribe(keys.SLIP, SlipEstimate, out.append)
        feeder = bus.runtime("feeder")
        for i in range(30 * 20 + 20):
            bus.run_until(T0 + i * 2 * MS)
            loaded = i >= 5 * 20
            feeder.publish(keys.WRENCH, _wrench(bus.now_ns, load if loaded else 0.0))
            if i == 10 * 20 + 7:  # one of each, an hour ahead, then an hour behind
                feeder.publish(keys.WRENCH, _wrench(bus.now_ns + HOUR, load))
                feeder.publish(keys.FRAME, Frame.from_image(render_contact(radius_px=A_PX), bus.now_ns + HOUR))
                feeder.publish(keys.FRAME, Frame.from_image(render_contact(radius_px=A_PX), bus.now_ns - HOUR))
            if i % 20 == 0 and i // 20 < 30:
                img = render_contact(radius_px=A_PX, offset_px=(0.0, d_px if loaded else 0.0), noise_sigma=2.0, rng=i)
                feeder.publish(keys.FRAME, Frame.from_image(img, bus.now_ns))
        bus.run_for(0.1)
    assert est.stamps.rejected == {"wrench:stamp_in_future": 1, "frame:stamp_in_future": 1,
                                   "frame:stamp_too_old": 1}
    assert len(out) == 30  # every rightly stamped frame answered, none of the others
    late = [e for e in out if e.frame_seq > 12]
    assert late and all(e.valid and abs(e.phi - phi) < 0.03 for e in late)


def test_a_controller_steps_on_after_an_estimate_stamped_an_hour_ahead() -> None:
    commands: list[CurrentCommand] = []
    with InProcessBus(start_ns=T0) as bus:
        ctl = ControllerService(ControllerSettings(resume_wait_ms=0.0))
        bus.add(ctl)
        bus.runtime("probe").subscribe(keys.CURRENT_CMD, CurrentCommand, commands.append)
        feeder = bus.runtime("feeder")

        def estimate(stamp_ns: int, phi: float) -> SlipEstimate:
            return SlipEstimate(stamp_ns=stamp_ns, phi=phi, gamma=1 - phi, alpha=0.7, contact_radius_m=0.01,
                                eccentricity=(0.0, 0.1), displacement_m=1e-4, tangential_force_n=1.0,
                                normal_force_n=5.0, valid=True, reason=None, frame_seq=0, wrench_skew_ns=0,
                                phi_std=0.01, dot_shift_m=0.0)

        bus.run_for(0.05)
        feeder.publish(keys.SLIP, estimate(bus.now_ns + HOUR, 0.9))
        for _ in range(10):
            bus.run_for(0.04)
            feeder.publish(keys.SLIP, estimate(bus.now_ns, 0.5))
        bus.run_for(0.05)
    assert ctl.stamps.rejected == {"estimate:stamp_in_future": 1}
    # the paper's law grips harder on each of the ten phi 0.5 estimates
    grips = [c.current_a for c in commands]
    assert grips[-1] > grips[0]
    assert ctl.core.grip_force_n > ctl.settings.initial_grip_force_n + 10 * 0.3 * 0.2
