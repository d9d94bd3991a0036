"""Faults on the whole simulated rig under ``slipgrip up --profile sim`` (every process real).

The force service SIGKILLed during the demo's 2.74 N hold: ``slipgrip up`` restarts it
(compose's ``restart: on-failure``), it restores its stored tare instead of taring the
load away, and the object stays held. Slow (a minute on two shared cores): ``make
test-all``. The recovery figures are printed, not asserted (see docs/faults.md).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest
import zenoh

from common.messages import CurrentCommand, MotorState, SimTruth, SlipEstimate, Wrench, decode
from common.standby import STANDBY_READY
from common.transport import zenoh_config
from tests.conftest import ProcessManager, loopback_config, wait_until

T = TypeVar("T")
HOLD_N = 2.74  # the demo's second load step (scenarios/demo.toml)


class _Rig:
    """sim/truth, force/wrench, estimator/slip, motor/current_cmd and motor/state as they
    arrive (callbacks only append)."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.session = session
        #: another session on the rig as a given zenoh user (``_held`` sets it)
        self.open_as: Callable[[str], zenoh.Session] = lambda user: session
        self.lock = threading.Lock()
        self.truths: list[tuple[float, SimTruth]] = []
        self.wrenches: list[tuple[float, Wrench]] = []
        self.estimates: list[tuple[float, SlipEstimate]] = []
        self.commands: list[tuple[float, CurrentCommand]] = []
        self.states: list[tuple[float, MotorState]] = []
        self.subs = [
            session.declare_subscriber(f"slipgrip/{rig}/sim/truth", self._on(self.truths, SimTruth)),
            session.declare_subscriber(f"slipgrip/{rig}/force/wrench", self._on(self.wrenches, Wrench)),
            session.declare_subscriber(
                f"slipgrip/{rig}/estimator/slip", self._on(self.estimates, SlipEstimate)
            ),
            session.declare_subscriber(
                f"slipgrip/{rig}/motor/current_cmd", self._on(self.commands, CurrentCommand)
            ),
            session.declare_subscriber(f"slipgrip/{rig}/motor/state", self._on(self.states, MotorState)),
        ]

    def _on(self, into: list[tuple[float, Any]], cls: type[Any]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            msg: Any = decode(sample.payload.to_bytes(), cls)
            with self.lock:
                into.append((time.monotonic(), msg))

        return callback

    def since(self, what: list[tuple[float, T]], t: float) -> list[tuple[float, T]]:
        with self.lock:
            return [(ts, m) for ts, m in what if ts >= t]


def _session_config(up: Any, router: str, user: str) -> zenoh.Config:
    """A session on ``up``'s router as ``user``: with the credentials ``up`` printed
    when it runs with access control (common.access), else a plain loopback one."""
    creds = re.search(r"access control on, credentials (\S+)", up.output())
    if creds is None:
        return loopback_config(connect=[router])
    return zenoh_config(mode="peer", connect=[router], credentials=creds.group(1), user=user)


@contextlib.contextmanager
def _held(processes: ProcessManager, tmp_path: Path, rig_name: str) -> Iterator[tuple[Any, _Rig]]:
    """``slipgrip up --profile sim`` in the demo's 2.74 N hold (a second of it, with valid
    estimates); yields
    (the ``up`` process, the rig's streams). Stops ``up`` with SIGINT after (also when
    the test fails). ``rig.open_as(user)`` opens another session, closed at the end."""
    env = {"SLIPGRIP_RECORDING": str(tmp_path / "up.mcap"), "XDG_STATE_HOME": str(tmp_path / "state")}
    # --timeout-s: a service's start-up took more than the default 30 s at load average 25
    up = processes.python(
        "-m", "services.cli", "up", "--profile", "sim", "--rig", rig_name,
        "--log-dir", str(tmp_path / "logs"), "--timeout-s", "120", name="up", env=env,
    )  # fmt: skip
    try:
        found = wait_until(
            lambda: re.search(r"router +(tcp/127\.0\.0\.1:\d+)", up.output()), 60.0, 0.05, "the router"
        )
        assert found is not None
        router = found.group(1)
        others: list[zenoh.Session] = []

        def open_as(user: str) -> zenoh.Session:
            others.append(zenoh.open(_session_config(up, router, user)))
            return others[-1]

        with zenoh.open(_session_config(up, router, "operator")) as session:
            rig = _Rig(session, rig_name)
            rig.open_as = open_as
            try:
                up.wait_for_output("all alive", timeout_s=180)
                t0 = time.monotonic()
                wait_until(
                    lambda: (h := rig.since(rig.truths, time.monotonic() - 1.0))
                    and all(t.load_force_n >= HOLD_N - 0.01 for _, t in h)
                    and time.monotonic() - t0 > 1.0,
                    120.0,
                    0.1,
                    "the 2.74 N hold",
                )
                # the loop closed before the fault: a valid estimate within the last second
                # (at load average 28 one run had none at all: every frame wrench_skew_exceeded,
                # wrench_timeout or mu_not_observed; a test of the loop's return means nothing then)
                wait_until(
                    lambda: any(e.valid for _, e in rig.since(rig.estimates, time.monotonic() - 1.0)),
                    60.0,
                    0.1,
                    "valid estimates in the hold",
                )
                yield up, rig
            finally:
                for sub in rig.subs:
                    sub.undeclare()
                for other in others:
                    other.close()
    except BaseException:
        with contextlib.suppress(AssertionError):  # the test failed: stop the rig, keep its error
            up.stop(signal.SIGINT, timeout_s=60)
        raise
    assert up.stop(signal.SIGINT, timeout_s=60) == 0, up.output()


def _standby_ready(up: Any, tmp_path: Path, service: str) -> None:
    """Wait for the standby that ``slipgrip up`` keeps of ``service`` to have its imports
    done (the default ``--standby``: the control loop's services, one at a time)."""
    up.wait_for_output(f"{service:<12} standby started", timeout_s=90)
    log = tmp_path / "logs" / f"{service}.log"
    wait_until(lambda: STANDBY_READY in log.read_text(), 60.0, 0.05, f"the {service} standby's imports")


def _kill(up: Any, service: str) -> float:
    """SIGKILL a service of ``up`` by the pid it printed; returns when (monotonic)."""
    alive = re.search(rf"{service} +alive \(pid (\d+)\)", up.output())
    assert alive is not None, up.output()
    killed = time.monotonic()
    os.kill(int(alive.group(1)), signal.SIGKILL)
    return killed


@pytest.mark.slow
def test_the_force_service_killed_in_a_hold_is_restarted_and_keeps_the_load(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    with _held(processes, tmp_path, rig_name) as (up, rig):
        _standby_ready(up, tmp_path, "force")
        with rig.lock:
            before = rig.wrenches[-1][1]
        killed = _kill(up, "force")
        up.wait_for_output("force        woke its standby", timeout_s=60)
        up.wait_for_output("force        alive again", timeout_s=60)

        def resumed() -> list[tuple[float, Wrench]]:
            """The wrenches after the gap the kill made (the longest silence since
            just before it), once 50 have come."""
            ws = rig.since(rig.wrenches, killed - 0.5)
            if len(ws) < 2:
                return []
            gap = max(range(1, len(ws)), key=lambda i: ws[i][0] - ws[i - 1][0])
            return ws[gap:] if ws[gap][0] > killed and len(ws) - gap >= 50 else []

        after = wait_until(resumed, 30.0, 0.05, "wrenches from the restarted force service")
        back = wait_until(
            lambda: [e for e in rig.since(rig.estimates, after[0][0]) if e[1].valid],
            30.0,
            0.05,
            "a valid estimate after the restart",
        )
        truths = rig.since(rig.truths, killed - 1.0)

    # The restarted service reads the load it came back under, not ~0 N.
    first = after[0][1]
    assert math.hypot(*first.force_n[:2]) == pytest.approx(HOLD_N, abs=0.1), first
    assert abs(first.force_n[2]) == pytest.approx(abs(before.force_n[2]), rel=0.2), (first, before)
    assert not any(t.gross_slip for _, t in truths)
    assert max(t.phi for _, t in truths) < 0.5
    assert "tare: stored, age" in (tmp_path / "logs" / "force.log").read_text()
    grips = [t.grip_force_n for ts, t in truths if ts >= killed]
    print(
        f"\nforce SIGKILLed in the {HOLD_N} N hold: wrenches back {after[0][0] - killed:.2f} s later "
        f"(first fy {first.force_n[1]:.3f} N, fz {first.force_n[2]:.3f} N; before "
        f"{before.force_n[1]:.3f}, {before.force_n[2]:.3f}); a valid estimate "
        f"{back[0][0] - killed:.2f} s after the kill; grip {min(grips):.2f}-{max(grips):.2f} N; "
        f"true phi at most {max(t.phi for _, t in truths):.3f}"
    )


@pytest.mark.slow
def test_the_estimator_killed_in_a_hold_takes_up_its_template_and_the_grip_stays(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    """Issue 13: valid estimates again after the restart (within 2 s of the kill is the
    target: the time is printed, not asserted), no change of grip beyond 5 %, no gross slip."""
    log = tmp_path / "logs" / "estimator.log"
    with _held(processes, tmp_path, rig_name) as (up, rig):
        _standby_ready(up, tmp_path, "estimator")
        grip_before = [t.grip_force_n for _, t in rig.since(rig.truths, time.monotonic() - 0.5)]
        killed = _kill(up, "estimator")
        up.wait_for_output("estimator    woke its standby", timeout_s=60)
        up.wait_for_output("estimator    alive again", timeout_s=60)
        alive_again = time.monotonic()
        # 0.3 s after the kill: the killed process's last estimates still in flight are
        # not the restarted one's
        back = wait_until(
            lambda: [e for e in rig.since(rig.estimates, killed + 0.3) if e[1].valid],
            30.0,
            0.05,
            "a valid estimate from the restarted estimator",
        )
        # the grip over the next 3 s of the rig's own truth
        wait_until(lambda: rig.since(rig.truths, back[0][0] + 3.0), 30.0, 0.05, "3 s of the rig since")
        truths = rig.since(rig.truths, killed)
        after = rig.since(rig.estimates, back[0][0])
    reference = sum(grip_before) / len(grip_before)
    grips = [t.grip_force_n for _, t in truths]
    change = max(abs(g / reference - 1.0) for g in grips)
    valid = sum(1 for _, e in after if e.valid) / max(len(after), 1)
    print(
        f"\nestimator SIGKILLed in the {HOLD_N} N hold: a valid estimate {back[0][0] - alive_again:.2f} s after "
        f"it was alive again ({back[0][0] - killed:.2f} s after the kill); grip {min(grips):.2f}-"
        f"{max(grips):.2f} N against {reference:.2f} N ({100 * change:.1f} %); {100 * valid:.0f} % valid since; "
        f"true phi at most {max(t.phi for _, t in truths):.3f} (load average {os.getloadavg()[0]:.1f})"
    )
    assert change <= 0.05
    assert not any(t.gross_slip for _, t in truths)
    assert max(t.phi for _, t in truths) < 0.5
    assert "template taken up from" in log.read_text()
    assert "attaching" in log.read_text().split("its standby ---", 1)[1]
