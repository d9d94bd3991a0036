"""Bad input on every key the estimator and the controller subscribe, as real processes.

Random bytes, messages of another type, wrong field types, missing fields, frames whose
data does not match their size, NaN and infinities, vectors of the wrong or a huge
length: no service crashes, each counts exactly what it was sent in the ``rejected`` of
its Status, and each still answers good input afterwards.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import zenoh

from common import keys
from common.messages import (
    CurrentCommand,
    Frame,
    Message,
    SlipEstimate,
    Status,
    Wrench,
    decode,
    encode,
)
from tests.conftest import ProcessManager, wait_until
from tests.services.pipeline.test_processes import AliveWatcher, service_args

T_NS = 1_800_000_000_000_000_000


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def wire(msg: Message) -> dict[str, Any]:
    """The wire map of a good message, to spoil one field at a time."""
    out: dict[str, Any] = msgpack.unpackb(encode(msg), raw=False)
    return out


def spoilt(msg: Message, **changes: object) -> bytes:
    """``msg`` on the wire with fields changed; a change to ``...`` removes the field."""
    m = wire(msg)
    for name, value in changes.items():
        if value is ...:
            m.pop(name)
        else:
            m[name] = value
    return pack(m)


def common_garbage(rng: np.random.Generator) -> list[bytes]:
    """Bad for any message type."""
    return [
        b"",
        rng.bytes(1),
        rng.bytes(64),
        rng.bytes(100_000),
        b"\xc1",  # never used in msgpack
        pack([1, 2, 3]),
        pack("a string"),
        pack(42),
        pack(None),
        pack({}),
        pack({"v": 1}),
        pack({1: 2, b"seq": 3}),  # keys that are not str are ignored: then fields are missing
    ]


def good_frame(stamp_ns: int = T_NS) -> Frame:
    return Frame(seq=0, stamp_ns=stamp_ns, width=4, height=3, encoding="mono8", data=bytes(12))


def good_wrench(stamp_ns: int = T_NS) -> Wrench:
    return Wrench(seq=0, stamp_ns=stamp_ns, force_n=(0.0, 1.0, -8.0), torque_nm=(0.0, 0.0, 0.0), status=0,
                  valid=True)


def good_slip(stamp_ns: int = T_NS) -> SlipEstimate:
    return SlipEstimate(seq=0, stamp_ns=stamp_ns, phi=0.3, gamma=0.7, alpha=0.7, contact_radius_m=0.012,
                        eccentricity=(0.0, 0.1), displacement_m=0.001, tangential_force_n=1.0,
                        normal_force_n=8.0, valid=True, reason=None, frame_seq=0, wrench_skew_ns=0)


def bad_frames(rng: np.random.Generator) -> list[bytes]:
    f = good_frame()
    nan = float("nan")
    return [*common_garbage(rng),
            encode(good_wrench()),  # another message type
            spoilt(f, data=...), spoilt(f, width=...), spoilt(f, stamp_ns=...), spoilt(f, v=...),
            spoilt(f, v=2), spoilt(f, seq=-1), spoilt(f, stamp_ns=1.5), spoilt(f, stamp_ns=nan),
            spoilt(f, width="4"), spoilt(f, width=True), spoilt(f, data="x" * 12), spoilt(f, data=[0] * 12),
            spoilt(f, encoding="rgb8"), spoilt(f, encoding=None),
            spoilt(f, data=bytes(11)), spoilt(f, data=bytes(13)), spoilt(f, width=0, data=b""),
            spoilt(f, width=-4), spoilt(f, width=320, height=240, data=bytes(76_799)),
            spoilt(f, width=100_000, height=100_000, data=b""),  # over MAX_FRAME_PIXELS
            spoilt(f, width=2048, height=2048, data=bytes(4 * 1024 * 1024 + 1)),  # huge and wrong
            spoilt(f, width=2**63)]


def bad_wrenches(rng: np.random.Generator) -> list[bytes]:
    w = good_wrench()
    nan, inf = float("nan"), float("inf")
    return [*common_garbage(rng),
            encode(good_frame()),  # another message type
            spoilt(w, force_n=...), spoilt(w, torque_nm=...), spoilt(w, valid=...), spoilt(w, status=...),
            spoilt(w, force_n=[0.0, 1.0]), spoilt(w, force_n=[0.0, 1.0, 2.0, 3.0]),
            spoilt(w, force_n=[0.0] * 1_000_000), spoilt(w, force_n=[nan, 0.0, 0.0]),
            spoilt(w, force_n=[0.0, inf, 0.0]), spoilt(w, torque_nm=[0.0, 0.0, -inf]),
            spoilt(w, force_n=["0", 1.0, 2.0]), spoilt(w, force_n=1.0), spoilt(w, force_n={"x": 1.0}),
            spoilt(w, valid=1), spoilt(w, status=0.5), spoilt(w, status=None), spoilt(w, seq=-3),
            spoilt(w, seq=True)]


def bad_slips(rng: np.random.Generator) -> list[bytes]:
    s = good_slip()
    nan = float("nan")
    return [*common_garbage(rng),
            encode(good_wrench()),  # another message type
            spoilt(s, phi=...), spoilt(s, valid=...), spoilt(s, frame_seq=...), spoilt(s, eccentricity=...),
            spoilt(s, phi=nan), spoilt(s, tangential_force_n=nan), spoilt(s, phi=float("inf")),
            spoilt(s, valid=False, phi=float("-inf")), spoilt(s, phi="0.3"), spoilt(s, valid="yes"),
            spoilt(s, eccentricity=[0.0]), spoilt(s, eccentricity=[0.0] * 500_000),
            spoilt(s, reason=7), spoilt(s, wrench_skew_ns=0.5), spoilt(s, frame_seq=None)]


class Statuses:
    """The latest Status of each service on a rig (zenoh callback: decode and store)."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self._lock = threading.Lock()
        self.latest: dict[str, Status] = {}
        self._sub = session.declare_subscriber(f"{keys.prefix(rig)}/*/{keys.STATUS_SUFFIX}", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        status = decode(sample.payload.to_bytes(), Status)
        with self._lock:
            self.latest[status.service] = status

    def rate(self, service: str, label: str) -> float:
        with self._lock:
            s = self.latest.get(service)
        return 0.0 if s is None else s.rates_hz.get(label, 0.0)

    def rejected(self, service: str) -> int | None:
        with self._lock:
            s = self.latest.get(service)
        return None if s is None else s.rejected


def test_bad_input_is_counted_and_survived(
    processes: ProcessManager, zenoh_router: str, open_session: Callable[..., zenoh.Session], rig_name: str
) -> None:
    rng = np.random.default_rng(7)
    sent = {keys.FRAME: bad_frames(rng), keys.WRENCH: bad_wrenches(rng), keys.SLIP: bad_slips(rng)}
    for key, payloads in sent.items():  # each one really is rejected by decode
        cls = keys.message_type_for(key)
        assert cls is not None, key
        for p in payloads:
            try:
                decode(p, cls)
            except ValueError:
                continue
            raise AssertionError(f"{key}: {p[:80]!r} decodes")
    expected = {"estimator": len(sent[keys.FRAME]) + len(sent[keys.WRENCH]),
                "controller": len(sent[keys.SLIP]) + len(sent[keys.WRENCH])}

    session = open_session(connect=[zenoh_router])
    statuses = Statuses(session, rig_name)
    watcher = AliveWatcher(session, rig_name)
    commands: list[CurrentCommand] = []
    session.declare_subscriber(keys.full_key(rig_name, keys.CURRENT_CMD),
                               lambda s: commands.append(decode(s.payload.to_bytes(), CurrentCommand)))
    est = processes.python(*service_args("services.estimator", rig_name, zenoh_router), name="estimator")
    ctl = processes.python(*service_args("services.controller", rig_name, zenoh_router), name="controller")
    watcher.wait(["estimator", "controller"], [est, ctl])
    wait_until(lambda: statuses.rejected("estimator") == 0 and statuses.rejected("controller") == 0, 10.0,
               what="a first status of both")

    # Prove every route before the bad batch: a token seen is not a route from this
    # session to the service. A probe frame must come back as an estimate, a probe
    # slip as a command, a probe wrench in both services' rates. Probes are stamped
    # now: the services reject stamps more than 5 s from their clock (common.clock).
    estimates: list[SlipEstimate] = []
    session.declare_subscriber(keys.full_key(rig_name, keys.SLIP),
                               lambda s: estimates.append(decode(s.payload.to_bytes(), SlipEstimate)))
    probe_stamps: set[int] = set()

    def routes_up() -> bool:
        now = time.time_ns()
        probe_stamps.add(now)
        session.put(keys.full_key(rig_name, keys.WRENCH), encode(good_wrench(now)))
        session.put(keys.full_key(rig_name, keys.FRAME), encode(good_frame(now)))
        session.put(keys.full_key(rig_name, keys.SLIP), encode(good_slip(now)))
        return bool(estimates) and any(c.cause_stamp_ns in probe_stamps for c in commands) and all(
            statuses.rate(name, f"in:{keys.WRENCH}") > 0 for name in ("estimator", "controller"))

    wait_until(routes_up, 20.0, interval_s=0.2, what="probes on every key answered")

    for key, payloads in sent.items():
        for p in payloads:
            session.put(keys.full_key(rig_name, key), p, congestion_control=zenoh.CongestionControl.BLOCK)

    for name, count in expected.items():

        def all_rejected(name: str = name, count: int = count) -> bool:  # mypy infers no lambda with a default
            return statuses.rejected(name) == count

        wait_until(all_rejected, 15.0, what=f"{name} rejected == {count} (now {statuses.rejected(name)})")
    assert est.alive and ctl.alive

    # still working: a good frame gets an estimate (registering the template), and the
    # controller answers that estimate with a command caused by the frame
    frame = Frame.from_image(np.zeros((240, 320), np.uint8), time.time_ns(), seq=1)  # after the probes
    session.put(keys.full_key(rig_name, keys.WRENCH), encode(good_wrench(frame.stamp_ns)))
    session.put(keys.full_key(rig_name, keys.FRAME), encode(frame))
    wait_until(lambda: any(c.cause_stamp_ns == frame.stamp_ns for c in commands), 10.0,
               what="a command caused by the good frame")
    assert est.alive and ctl.alive
    assert statuses.rejected("estimator") == expected["estimator"]
    assert statuses.rejected("controller") == expected["controller"]
    assert est.stop(signal.SIGINT) == 0, est.output()
    assert ctl.stop(signal.SIGINT) == 0, ctl.output()
    for proc in (est, ctl):
        assert "Traceback" not in proc.output(), proc.output()



def test_bad_payloads_take_no_room_in_the_queue_of_a_busy_service(
    zenoh_router: str, open_session: Callable[..., zenoh.Session], rig_name: str
) -> None:
    """A flood of bad payloads while the service thread is busy: each is counted at
    once (decoded on zenoh's thread) and none pushes a good message out of the queue
    (issue 14: decoded on the service thread, behind a full queue, the estimator lost
    1,704 of 4,204 bad frames and wrenches from its count). One longer than
    ``max_payload_bytes`` is rejected unread."""
    from common.runtime import ZenohRuntime, max_payload_bytes
    from tests.conftest import loopback_config

    bad = bad_wrenches(np.random.default_rng(3)) * 20
    bad.append(spoilt(good_wrench(), force_n="x" * max_payload_bytes(Wrench)))  # sent last
    good = [Wrench(seq=100 + i, stamp_ns=T_NS + i, force_n=(0.0, 0.0, -1.0), torque_nm=(0.0, 0.0, 0.0),
                   status=0, valid=True) for i in range(4)]  # fmt: skip
    hold, blocked, release = threading.Event(), threading.Event(), threading.Event()
    got: list[int] = []

    def handler(w: Wrench) -> None:
        got.append(w.seq)
        if hold.is_set():
            blocked.set()
            release.wait(30.0)

    session = open_session(connect=[zenoh_router])
    key = keys.full_key(rig_name, keys.WRENCH)
    block = zenoh.CongestionControl.BLOCK
    with ZenohRuntime("flooded", rig_name, loopback_config(connect=[zenoh_router]), queue_size=4) as rt:
        rt.subscribe(keys.WRENCH, Wrench, handler)
        service = threading.Thread(target=rt.run, name="service")
        service.start()
        try:
            wait_until(lambda: session.put(key, encode(good_wrench())) or got, 10.0, 0.1, what="the route")
            hold.set()
            session.put(key, encode(good[0]), congestion_control=block)
            wait_until(blocked.is_set, 10.0, what="the service thread busy in the handler")
            for payload in [encode(g) for g in good[1:]] + bad:  # 3 good ones queued (bound 4), then the bad
                session.put(key, payload, congestion_control=block)
            wait_until(lambda: rt.rejected == len(bad), 20.0, what=f"rejected == {len(bad)} (now {rt.rejected})")
            assert rt.last_error is not None and "bytes, over the" in rt.last_error, rt.last_error
            release.set()
            wait_until(lambda: got[-1] == good[-1].seq, 10.0, what="the good ones handled")
        finally:
            release.set()
            rt.request_stop()
            service.join(10.0)
    assert rt.dropped == 0
    assert got[got.index(good[0].seq):] == [g.seq for g in good]
