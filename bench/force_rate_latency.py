"""The force-rate path's latency: a wrench's stamp to the CurrentCommand it caused,
under the feed-forward law, against bare zenoh's small message in the same run.

Processes on loopback zenoh, through a zenoh router process (``python -m
common.transport``, as ``slipgrip up`` runs the rig):

- a wrench publisher (this file, ``wrenches``): a constant load at the force rate, each
  Wrench stamped with the clock just before it is put, as the force service stamps a
  sample when it has it;
- the controller (``--law feedforward``, its defaults otherwise) under
  ``publish_probe.py``, which notes when each CurrentCommand was put;
- this process: it feeds the controller a valid SlipEstimate every 40 ms (the
  estimator's part: the feed-forward law steps on every wrench once an estimate has
  been heard) and notes when each CurrentCommand arrives (one more hop of a small
  message).

A command whose ``cause_stamp_ns`` is a wrench's stamp is wrench-caused; those caused
by the estimates fed here are left out, and only the last ``seconds`` of wrenches
count (the ``warmup_s`` before them cover the controller's wait for ``motor/state``
and its start-up grip). In the same run a bare publisher
(``bare``) puts payloads of a Wrench's encoded size at the same rate through the router
to a bare subscriber here, stamped the same way: the floor a small message costs to
move at all. Issue 16 asks for the published p99 at most 3x the bare p99.

Run: ``.venv/bin/python -m pytest -s -m bench bench/test_force_rate_latency.py``
(``make bench``); ``measure`` is what the bench and its short check in ``make test``
call.
"""

from __future__ import annotations

import argparse
import signal
import struct
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from bench.pacing import paced
from bench.processes import alive_services, start_router, wait_matched
from common import keys
from common.messages import CurrentCommand, SlipEstimate, Wrench, decode, encode
from common.transport import add_common_args, zenoh_config_from_args
from tests.conftest import (
    ProcessManager,
    find_free_port,
    loopback_config,
    wait_until,
)

PROBE = Path(__file__).with_name("publish_probe.py")
LOAD_N = 1.0  # the constant tangential load, N
NORMAL_N = 25.0  # and the normal force, N
ESTIMATE_PERIOD_S = 0.04  # the estimates fed to the controller: the demo camera's 25 fps
BARE_KEY = "bench/bare_small"


def _wrench(seq: int, stamp_ns: int) -> Wrench:
    return Wrench(seq=seq, stamp_ns=stamp_ns, force_n=(0.0, LOAD_N, NORMAL_N), torque_nm=(0.0, 0.0, 0.0),
                  status=0, valid=True)


def _estimate(seq: int, stamp_ns: int) -> SlipEstimate:
    phi = 0.2
    return SlipEstimate(seq=seq, stamp_ns=stamp_ns, phi=phi, gamma=1.0 - phi, alpha=0.9, contact_radius_m=0.01,
                        eccentricity=(0.0, 0.01), displacement_m=1e-3, tangential_force_n=LOAD_N,
                        normal_force_n=NORMAL_N, valid=True, reason=None, frame_seq=seq, wrench_skew_ns=0,
                        phi_std=0.005)


# ---------------------------------------------------------------------------- publishers


def publish_wrenches(args: argparse.Namespace) -> None:
    with zenoh.open(zenoh_config_from_args(args)) as session:
        pub = session.declare_publisher(keys.full_key(args.rig, keys.WRENCH), encoding="application/msgpack")
        wait_matched(pub)
        for i in paced(args.rate_hz, args.count):
            pub.put(encode(_wrench(i, time.time_ns())))  # stamped just before it is put
        pub.undeclare()


def publish_bare(args: argparse.Namespace) -> None:
    payload = bytearray(len(encode(_wrench(0, time.time_ns()))))  # a Wrench's size
    with zenoh.open(zenoh_config_from_args(args)) as session:
        pub = session.declare_publisher(keys.full_key(args.rig, BARE_KEY), encoding="application/msgpack")
        wait_matched(pub)
        for i in paced(args.rate_hz, args.count):
            struct.pack_into("<qq", payload, 0, time.time_ns(), i)
            pub.put(bytes(payload))
        pub.undeclare()


def main(argv: list[str]) -> int:
    parser = add_common_args(argparse.ArgumentParser(description="publishers of the force-rate latency bench"))
    parser.add_argument("kind", choices=("wrenches", "bare"))
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--count", type=int, default=1000)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        (publish_wrenches if args.kind == "wrenches" else publish_bare)(args)
    except KeyboardInterrupt:
        return 0
    return 0


# ---------------------------------------------------------------------------- the measurement


@dataclass
class ForceRateFigures:
    """One run's figures: ms, and how many samples each is over."""

    rate_hz: float
    seconds: float
    published: list[int]  # wrench stamp -> its CurrentCommand put by the controller, ns
    received: list[int]  # ... -> that command received here, ns
    bare: list[int]  # bare small message: put -> received here, ns
    wrenches_sent: int

    @staticmethod
    def _p50_p99_ms(values_ns: list[int]) -> tuple[float, float]:
        if not values_ns:
            return float("nan"), float("nan")
        arr = np.asarray(values_ns, dtype=np.float64) / 1e6
        return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))

    def as_dict(self) -> dict[str, object]:
        u50, u99 = self._p50_p99_ms(self.published)
        r50, r99 = self._p50_p99_ms(self.received)
        b50, b99 = self._p50_p99_ms(self.bare)
        return {"rate_hz": self.rate_hz, "seconds": self.seconds, "wrenches_sent": self.wrenches_sent,
                "published": {"n": len(self.published), "p50_ms": u50, "p99_ms": u99},
                "received": {"n": len(self.received), "p50_ms": r50, "p99_ms": r99},
                "bare": {"n": len(self.bare), "p50_ms": b50, "p99_ms": b99},
                "published_over_bare_p99": u99 / b99 if b99 > 0 else float("nan")}

    def describe(self) -> str:
        d = self.as_dict()
        u, r, b = d["published"], d["received"], d["bare"]
        assert isinstance(u, dict) and isinstance(r, dict) and isinstance(b, dict)
        return (f"  force rate {self.rate_hz:.0f} Hz, {self.seconds:.0f} s: wrench stamp -> CurrentCommand published "
                f"p50 {u['p50_ms']:.2f} p99 {u['p99_ms']:.2f} ms (n={u['n']}) | received p50 {r['p50_ms']:.2f} "
                f"p99 {r['p99_ms']:.2f} ms | bare {b['n']} small messages p50 {b['p50_ms']:.2f} p99 "
                f"{b['p99_ms']:.2f} ms | published/bare p99 {d['published_over_bare_p99']:.2f}x (target at most 3x)")


def _publisher(manager: ProcessManager, kind: str, rig: str, endpoint: str, rate_hz: float, count: int):
    return manager.python(__file__, kind, "--rig", rig, "--connect", endpoint, "--rate-hz", str(rate_hz),
                          "--count", str(count), "--log-level", "WARNING", name=kind)


def _bare(manager: ProcessManager, endpoint: str, rate_hz: float, count: int, skip: int) -> list[int]:
    rig = f"b{uuid.uuid4().hex[:10]}"
    latencies: list[int] = []

    def on_sample(sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        sent_ns, i = struct.unpack_from("<qq", sample.payload.to_bytes())
        if i >= skip:
            latencies.append(recv_ns - sent_ns)  # list.append: atomic

    with zenoh.open(loopback_config(connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.full_key(rig, BARE_KEY), on_sample)
        proc = _publisher(manager, "bare", rig, endpoint, rate_hz, count)
        assert proc.wait(count / rate_hz + 30) == 0, proc.output()
        wait_until(lambda: len(latencies) >= count - skip - 2, 5.0, what="bare samples")
        sub.undeclare()
    return latencies


def _chain(manager: ProcessManager, endpoint: str, rate_hz: float, count: int, seconds: float,
           tmp: Path) -> tuple[list[int], list[int]]:
    rig = f"b{uuid.uuid4().hex[:10]}"
    commands: list[tuple[int, bytes]] = []  # (recv_ns, payload): decoded after the run
    estimate_stamps: set[int] = set()
    stop = threading.Event()
    published_log = tmp / f"published-{rig}.txt"

    def on_cmd(sample: zenoh.Sample) -> None:
        commands.append((time.time_ns(), sample.payload.to_bytes()))

    with zenoh.open(loopback_config(connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.full_key(rig, keys.CURRENT_CMD), on_cmd)
        estimates = session.declare_publisher(keys.full_key(rig, keys.SLIP), encoding="application/msgpack")
        controller = manager.python(str(PROBE), str(published_log), keys.CURRENT_CMD, "-m", "services.controller",
                                    "--rig", rig, "--connect", endpoint, "--log-level", "WARNING",
                                    "--law", "feedforward", name="controller")
        wait_until(lambda: "controller" in alive_services(session, rig), 30.0, 0.1, what="the controller alive")

        def feed() -> None:
            seq = 0
            while not stop.wait(ESTIMATE_PERIOD_S):
                stamp = time.time_ns()
                estimate_stamps.add(stamp)
                estimates.put(encode(_estimate(seq, stamp)))
                seq += 1

        feeder = threading.Thread(target=feed, name="estimates", daemon=True)
        feeder.start()
        wrenches = _publisher(manager, "wrenches", rig, endpoint, rate_hz, count)
        first_ns = time.time_ns()
        try:
            assert wrenches.wait(count / rate_hz + 30) == 0, wrenches.output()
        finally:
            stop.set()
            feeder.join(5.0)
        # the last commands on their way: wait until none has come for 0.1 s
        wait_until(lambda: commands and time.time_ns() - commands[-1][0] > 100_000_000, 10.0, 0.02,
                   what="the controller's last commands")
        assert controller.stop(signal.SIGINT) == 0, controller.output()
        sub.undeclare()
        estimates.undeclare()
    # the last ``seconds`` of wrenches: the publisher sent warmup_s more before them,
    # which cover the controller's wait for motor/state and its start-up grip
    causes = [decode(p, CurrentCommand).cause_stamp_ns for _, p in commands]
    last_ns = max((c for c in causes if c >= first_ns and c not in estimate_stamps), default=first_ns)
    from_ns = last_ns - int(seconds * 1e9)

    def wrench_caused(payload: bytes) -> int | None:
        cause = decode(payload, CurrentCommand).cause_stamp_ns
        return cause if cause > from_ns and cause not in estimate_stamps else None

    received = [recv - c for recv, p in commands if (c := wrench_caused(p)) is not None]
    published = []
    for line in published_log.read_text().splitlines():
        t_ns, hex_payload = line.split()
        if (c := wrench_caused(bytes.fromhex(hex_payload))) is not None:
            published.append(int(t_ns) - c)
    return published, received


def measure(seconds: float, tmp: Path, rate_hz: float = 500.0, warmup_s: float = 2.5) -> ForceRateFigures:
    """One run: the bare small message, then the chain, each ``warmup_s`` + ``seconds``
    at ``rate_hz``; ``tmp`` holds the processes' logs."""
    manager = ProcessManager(tmp)
    endpoint = f"tcp/127.0.0.1:{find_free_port()}"
    count = int((warmup_s + seconds) * rate_hz)
    try:
        start_router(manager, endpoint)
        bare = _bare(manager, endpoint, rate_hz, count, skip=int(warmup_s * rate_hz))
        published, received = _chain(manager, endpoint, rate_hz, count, seconds, tmp)
    finally:
        for p in manager.started:
            p.kill()
    return ForceRateFigures(rate_hz=rate_hz, seconds=seconds, published=published, received=received, bare=bare,
                            wrenches_sent=count)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
