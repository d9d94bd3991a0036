"""Under the feed-forward law every valid wrench is a CurrentCommand (the force-rate
path), and its GripCommand, a report, goes out at most once per
``GRIP_REPORT_PERIOD_NS`` of the wrenches' stamps; every estimate is reported. The
controller's own code on the in-process bus, on the simulated clock."""

from __future__ import annotations

from dataclasses import replace

from common import keys
from common.control import ControlSettings
from common.inprocess import InProcessBus
from common.messages import CurrentCommand, GripCommand, MotorState, SlipEstimate, Wrench
from services.controller.service import GRIP_REPORT_PERIOD_NS, ControllerService, ControllerSettings

WRENCH_PERIOD_S = 0.002  # the force rate, 500 Hz
FRAME_PERIOD_S = 0.04  # 25 fps
FRAME_AGE_NS = 1_000_000  # a frame's stamp is older than its estimate's arrival


def _estimate(stamp_ns: int) -> SlipEstimate:
    return SlipEstimate(stamp_ns=stamp_ns, phi=0.2, gamma=0.8, alpha=0.0, contact_radius_m=0.005,
                        eccentricity=(0.0, 0.0), displacement_m=0.0, tangential_force_n=1.0,
                        normal_force_n=5.0, valid=True, reason=None, frame_seq=0, wrench_skew_ns=0)


def test_feedforward_commands_every_wrench_and_reports_the_grip_at_a_bounded_rate() -> None:
    settings = ControllerSettings(control=replace(ControlSettings(), law="feedforward", gain=0.5),
                                  resume_wait_ms=0.0)
    wrench_stamps: list[int] = []
    estimate_stamps: list[int] = []
    currents: list[CurrentCommand] = []
    grips: list[GripCommand] = []
    with InProcessBus(status_period_s=None) as bus:
        bus.add(ControllerService(settings))
        listener = bus.runtime("listener")
        listener.subscribe(keys.CURRENT_CMD, CurrentCommand, currents.append)
        listener.subscribe(keys.GRIP, GripCommand, grips.append)
        feeder = bus.runtime("feeder")
        feeder.publish(keys.MOTOR_STATE, MotorState(stamp_ns=bus.now_ns, current_a=0.0, position_m=0.0,
                                                    velocity_m_s=0.0, enabled=True))
        bus.run_for(0.01)

        def wrench() -> None:
            n = len(wrench_stamps)
            wrench_stamps.append(bus.now_ns)
            load_n = 1.0 + 0.5 * n / 500  # a ramp: the grip changes at every wrench
            feeder.publish(keys.WRENCH, Wrench(stamp_ns=bus.now_ns, force_n=(0.0, load_n, -5.0),
                                               torque_nm=(0.0, 0.0, 0.0), status=0, valid=True))

        def estimate() -> None:
            estimate_stamps.append(bus.now_ns - FRAME_AGE_NS)
            feeder.publish(keys.SLIP, _estimate(estimate_stamps[-1]))

        feeder.every(FRAME_PERIOD_S, estimate)
        feeder.every(WRENCH_PERIOD_S, wrench)
        bus.run_for(1.0)

    assert len(estimate_stamps) >= 20 and len(wrench_stamps) >= 450
    # the force-rate path: a CurrentCommand for every wrench after the first estimate
    # (the first wrench only starts the load's rate)
    after_first = [s for s in wrench_stamps[1:] if s > estimate_stamps[0]]
    current_causes = {c.cause_stamp_ns for c in currents}
    assert set(after_first) <= current_causes
    # every estimate reported
    grip_stamps = [g.stamp_ns for g in grips]
    assert set(estimate_stamps) <= set(grip_stamps)
    # the wrench-driven reports: one per report period of the wrenches' stamps, no more,
    # and none missed (the next wrench at or after the period is reported)
    # (after the first estimate's arrival: before it, start-up ticks stamped now)
    first_arrival_ns = estimate_stamps[0] + FRAME_AGE_NS
    load_reports = [s for s in grip_stamps if s not in set(estimate_stamps) and s > first_arrival_ns]
    assert set(load_reports) <= set(after_first)
    gaps = [b - a for a, b in zip(load_reports, load_reports[1:], strict=False)]
    assert gaps and all(GRIP_REPORT_PERIOD_NS <= g < GRIP_REPORT_PERIOD_NS + WRENCH_PERIOD_S * 1e9 for g in gaps)
    assert len(load_reports) < len(after_first) / 4
    # a report carries the grip its CurrentCommand carried
    by_cause = {c.cause_stamp_ns: c.grip_force_n for c in currents if c.cause_stamp_ns > first_arrival_ns}
    assert all(g.grip_force_n == by_cause[g.stamp_ns] for g in grips if g.stamp_ns in set(load_reports))
