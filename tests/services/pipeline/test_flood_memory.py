"""Two rounds of 10,000 malformed payloads on the whole simulated rig: counted, survived, bounded.

``slipgrip up --profile sim`` (every process real), then two rounds of 10,000 bad
payloads, sent as fast as zenoh takes them (congestion control BLOCK, a blocked put
waiting up to 300 s, not zenoh's 5 s after which it closes the link and loses what it
held), on the seven keys a service subscribes
(camera/frame, force/wrench, estimator/slip, motor/state, motor/current_cmd, estop,
sim/truth), cycling through the bad payloads of tests/services/pipeline/test_bad_input.py
and a few for the other message types (random bytes, wrong types, missing fields,
NaN, huge lists and strings). Every process stays alive, each service's ``rejected``
is exactly what it was sent, and each process's RSS (/proc/PID/status VmRSS) after
the second round is within 10 % of after the first (issue 14). The RSS figures are
printed; docs/faults.md ("Bad input and memory") has them. Slow (minutes on two
shared cores): ``make test-all``.

The accounting is exact because nothing between the flood's put and a service's
count may lose a bad payload unseen: a service decodes every sample on zenoh's
thread before anything is queued (``Runtime.subscribe``; ``subscribe_latest`` too,
the camera's sim/truth), so the runtime's bounded queue (``dropped``) and the
estimator's frame filters (``dropped_*`` of estimator/stats) only ever see good
messages; what zenoh itself could lose is a link closed under congestion, or sent
on while the peers' links were still forming. So the flood starts once this session
has a direct link to every peer of the rig, and every link that closes during a
round is named in the failure: ``rejected`` must equal what was sent, per service.
"""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from common import keys
from common.messages import CurrentCommand, Estop, MotorState, SimTruth, Status, decode
from common.runtime import query
from tests.conftest import ProcessManager, ServiceProcess, children, loopback_config, wait_until
from tests.conftest import rss_mb as procfs_rss_mb
from tests.services.pipeline.test_bad_input import (
    T_NS,
    bad_frames,
    bad_slips,
    bad_wrenches,
    common_garbage,
    spoilt,
)

ROUND = 10_000
ROUNDS = 2
GROWTH_BOUND = 0.10  # RSS after round 2 within 10 % of after round 1
SETTLED_BYTES = 1 << 20  # the recorder's backlog counts as written below 1 MiB: see where it is waited for
# Who rejects what: the keys each service of the sim profile subscribes.
SUBSCRIBED = {
    "camera": (keys.SIM_TRUTH,),
    "estimator": (keys.FRAME, keys.WRENCH),
    "controller": (keys.SLIP, keys.WRENCH, keys.MOTOR_STATE),
    "motor": (keys.CURRENT_CMD, keys.ESTOP),
}


def bad_others(rng: np.random.Generator) -> dict[str, list[bytes]]:
    """Bad payloads for the keys test_bad_input does not cover."""
    nan = float("nan")
    cmd = CurrentCommand(seq=0, stamp_ns=T_NS, current_a=0.1, grip_force_n=1.0, cause_stamp_ns=T_NS)
    state = MotorState(seq=0, stamp_ns=T_NS, current_a=0.1, position_m=0.0, velocity_m_s=0.0, enabled=True)
    truth = SimTruth(seq=0, stamp_ns=T_NS, phi=0.1, mu=1.0, grip_force_n=1.0, load_force_n=0.0,
                     contact_radius_m=0.01, displacement_m=0.0, gross_slip=False, object_slip_m=0.0)
    estop = Estop(seq=0, stamp_ns=T_NS, reason="test")
    return {
        keys.CURRENT_CMD: [*common_garbage(rng), spoilt(cmd, current_a=...), spoilt(cmd, current_a=nan),
                           spoilt(cmd, current_a="1"), spoilt(cmd, cause_stamp_ns=0.5),
                           spoilt(cmd, grip_force_n=[0.0] * 100_000)],
        keys.MOTOR_STATE: [*common_garbage(rng), spoilt(state, enabled=...), spoilt(state, position_m=nan),
                           spoilt(state, fault=3), spoilt(state, velocity_m_s="x" * 100_000)],
        keys.SIM_TRUTH: [*common_garbage(rng), spoilt(truth, phi=...), spoilt(truth, mu=nan),
                         spoilt(truth, gross_slip="no"), spoilt(truth, load_force_n=[1.0] * 100_000)],
        keys.ESTOP: [*common_garbage(rng), spoilt(estop, reason=...), spoilt(estop, reason=5),
                     spoilt(estop, reason=b"x" * 100_000)],
    }  # fmt: skip


def flood_round(total: int = ROUND) -> list[tuple[str, bytes]]:
    """``total`` (key, bad payload) pairs, cycling through every bad payload of every key;
    each is checked to fail ``decode``."""
    rng = np.random.default_rng(7)
    sent = {keys.FRAME: bad_frames(rng), keys.WRENCH: bad_wrenches(rng), keys.SLIP: bad_slips(rng),
            **bad_others(rng)}  # fmt: skip
    flat = []
    for key, payloads in sent.items():
        cls = keys.message_type_for(key)
        assert cls is not None, key
        for p in payloads:
            with pytest.raises(ValueError):
                decode(p, cls)
            flat.append((key, p))
    return [flat[i % len(flat)] for i in range(total)]


def rss_mb(pid: int) -> float:
    """VmRSS of ``pid`` in MB (MiB); the process must be alive."""
    mb = procfs_rss_mb(pid)
    if mb is None:
        raise AssertionError(f"no VmRSS for pid {pid}")
    return mb


class Rejections:
    """The latest ``rejected`` of each service's Status."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self._lock = threading.Lock()
        self.latest: dict[str, int] = {}
        self.sub = session.declare_subscriber(f"{keys.prefix(rig)}/*/{keys.STATUS_SUFFIX}", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        status = decode(sample.payload.to_bytes(), Status)
        with self._lock:
            self.latest[status.service] = status.rejected

    def now(self) -> dict[str, int | None]:
        with self._lock:
            return {name: self.latest.get(name) for name in SUBSCRIBED}


def stats(session: zenoh.Session, rig: str, service: str) -> dict[str, Any]:
    """A service's counters (its ``<service>/stats`` queryable)."""
    reply: dict[str, Any] = json.loads(query(session, keys.full_key(rig, f"{service}/stats"), timeout_s=5.0))
    return reply


class Links:
    """The transports this session opens and closes (zenoh's transport events)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.closed: list[str] = []
        self.listener = session.info.declare_transport_events_listener(self._on)

    def _on(self, event: zenoh.TransportEvent) -> None:
        if event.kind == zenoh.SampleKind.DELETE:
            with self._lock:
                self.closed.append(f"{event.transport.whatami} {event.transport.zid}")

    def closes(self) -> list[str]:
        with self._lock:
            return list(self.closed)


def flood_config(router: str) -> zenoh.Config:
    """A peer of the rig whose blocked put waits (up to 300 s) instead of closing the link."""
    config = loopback_config(connect=[router])
    config.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", "300000000")
    return config


@pytest.fixture
def rig_up(processes: ProcessManager, tmp_path: Path, rig_name: str) -> Iterator[tuple[ServiceProcess, str]]:
    """``slipgrip up --profile sim`` with every service alive; yields it and its router.
    Without access control: the flood is of payloads every service must survive from
    any publisher the access lists let through (with them on, the router drops the
    anonymous flood before any service sees it, tests/common/test_access.py)."""
    env = {"SLIPGRIP_RECORDING": str(tmp_path / "up.mcap"), "XDG_STATE_HOME": str(tmp_path / "state")}
    up = processes.python(
        "-m", "services.cli", "up", "--profile", "sim", "--rig", rig_name, "--no-access-control",
        "--log-dir", str(tmp_path / "logs"), name="up", env=env,
    )  # fmt: skip
    found = wait_until(
        lambda: re.search(r"router +(tcp/127\.0\.0\.1:\d+)", up.output()), 60.0, 0.05, "the router"
    )
    assert found is not None
    up.wait_for_output("all alive", timeout_s=240)
    yield up, found.group(1)
    assert up.stop(signal.SIGINT, timeout_s=60) == 0, up.output()[-4000:]


@pytest.mark.slow
def test_two_floods_of_bad_payloads_are_counted_and_memory_stays_bounded(
    rig_up: tuple[ServiceProcess, str], rig_name: str, tmp_path: Path
) -> None:
    up, router = rig_up
    procs = children(up.pid)
    assert set(SUBSCRIBED) <= set(procs), procs
    flood = flood_round()
    per_round = {name: sum(1 for key, _ in flood if key in subscribed) for name, subscribed in SUBSCRIBED.items()}
    # every service is a peer, and so is slipgrip up's own session
    peers = sum(1 for name in procs if name != "router" and not name.startswith("can")) + 1
    with zenoh.open(flood_config(router)) as session:
        links = Links(session)
        rejections = Rejections(session, rig_name)
        def every_status() -> dict[str, int | None] | None:
            now = rejections.now()
            return None if None in now.values() else now

        base = wait_until(every_status, 30.0, 0.1, "a status of every service")
        # gossip's direct links to every peer, before the flood: a put sent while the
        # routes change from through-the-router to direct can be lost
        wait_until(lambda: len(session.info.peers_zid()) >= peers, 60.0, 0.1,
                   what=f"a link to each of the {peers} peers (now {session.info.peers_zid()})")  # fmt: skip
        rss = [{name: rss_mb(pid) for name, pid in procs.items()}]
        expected: dict[str, int | None] = dict(base or {})
        for n in range(1, ROUNDS + 1):
            for name in expected:
                expected[name] = (expected[name] or 0) + per_round[name]
            closed_before = len(links.closes())
            started = time.monotonic()
            for key, payload in flood:
                session.put(keys.full_key(rig_name, key), payload, congestion_control=zenoh.CongestionControl.BLOCK)
            sent_s = time.monotonic() - started
            try:
                wait_until(lambda: rejections.now() == expected, 180.0, 0.2, what=f"round {n}: rejected")
            except AssertionError:
                closed = links.closes()[closed_before:]
                raise AssertionError(
                    f"round {n}: rejected {rejections.now()}, sent {expected}; links closed meanwhile "
                    f"(what they held was lost unseen): {closed or 'none'}; the estimator's counters: "
                    f"{stats(session, rig_name, 'estimator')}"
                ) from None
            counted_s = time.monotonic() - started
            closed = links.closes()[closed_before:]
            assert not closed, f"round {n}: links closed during the flood (counts exact by chance?): {closed}"
            # The recorder writes all of it: wait for its writer's backlog to drain, down to
            # what the rig's own traffic leaves between two of the writer's takes (it takes
            # what was queued every WRITER_POLL_S, 0.1 s: some 0.2 MB at the rig's 2 MB/s,
            # so a status seldom reads 0 exactly, and round 2 waited 180 s for one).
            rec = wait_until(lambda: (st := stats(session, rig_name, "recorder"))["queued_bytes"] <= SETTLED_BYTES
                             and st, 180.0, 0.5, what=f"round {n}: the recorder's backlog written")  # fmt: skip
            est = stats(session, rig_name, "estimator")
            # The allocator hands memory back at idle (the runtime's malloc_trim, every
            # 5 s at most): wait for each RSS to stop falling (no new low, by 1 MB or
            # more, in the last 6 s). Not "steady within 1 MB": the recorder's RSS swings
            # some 6 MB with its chunks and backlog (122.8-128.5 MB measured) and never
            # is. The RSS after the round is the highest of those 6 s (the swing's peak).
            readings: list[dict[str, float]] = []

            def falling(k: str) -> bool:
                last, before = readings[-7:], readings[:-7]  # noqa: B023
                return min(r[k] for r in last) < min(r[k] for r in before) - 1.0

            def settled() -> bool:
                readings.append({name: rss_mb(pid) for name, pid in procs.items()})  # noqa: B023
                return len(readings) >= 10 and not any(falling(k) for k in procs)  # noqa: B023

            try:
                wait_until(settled, 120.0, 1.0, what=f"round {n}: RSS settled")
            except AssertionError:
                moving = {k: [round(r[k], 1) for r in readings[-10:]] for k in procs if falling(k)}
                raise AssertionError(f"round {n}: RSS still falling after 120 s (MB): {moving}") from None
            rss.append({k: max(r[k] for r in readings[-7:]) for k in procs})
            swing = {k: max(r[k] for r in readings[-7:]) - min(r[k] for r in readings[-7:]) for k in procs}
            print(f"\nround {n}: {ROUND} bad payloads sent in {sent_s:.1f} s, all counted {counted_s:.1f} s "
                  f"after the start: rejected {dict(rejections.now())} (sent {expected}); "
                  f"the recorder wrote {rec['written']}, dropped {rec['overflow_dropped']} "
                  f"(its backlog full) and {rec['dropped']}; the estimator's good work dropped "
                  f"{est['queue_dropped']} (runtime queue), {est['dropped_other_publisher']} "
                  f"(another publisher), {est['dropped_duplicate']} (repeats), {est['dropped_too_old']} (too old); "
                  f"RSS swing over the last 6 s (MB): { {k: round(v, 1) for k, v in swing.items()} }")  # fmt: skip
        rejections.sub.undeclare()
        links.listener.undeclare()
    dead = [name for name, pid in procs.items() if not Path(f"/proc/{pid}").exists()]
    assert not dead, f"died: {dead}"
    print("RSS MB (warm, then each round's peak of its last 6 s):")
    for name in procs:
        print(f"  {name:12s} " + " -> ".join(f"{r[name]:.1f}" for r in rss))
    grown = {name: (rss[2][name], rss[1][name]) for name in procs if rss[2][name] > rss[1][name] * (1 + GROWTH_BOUND)}
    assert not grown, f"RSS after round 2 over 110 % of round 1 (MB): {grown}"
    for log in (tmp_path / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log
    assert os.path.exists(tmp_path / "up.mcap")
