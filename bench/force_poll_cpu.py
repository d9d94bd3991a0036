"""CPU of the force service per poll, the working tree against an earlier commit's.

``.venv/bin/python bench/force_poll_cpu.py [--against REV] [--rounds R] [--seconds S]``:
a simulated Net CAN OEM board (``python -m services.force.simulated``, the working
tree's) answers on a ``udp_loopback`` CAN bus, and a zenoh session here listens on
127.0.0.1 and counts ``force/wrench``. Each round runs ``python -m services.force`` at
500 Hz (no tare store) from two copies of the tree, one after the other: the working
tree ("after"), and the same with ``services/force/service.py`` and
``services/force/device.py`` as they were at ``REV`` (default HEAD; "before"), so the
others' uncommitted work is in both. Once the first wrench is in and ``--warmup-s``
more have passed, the service's CPU (``/proc/PID/stat``, every thread, user + system)
and the wrenches received are taken over ``S`` seconds. Prints each run and the median
of CPU us per wrench; each run also prints its force/stats (missed polls, skipped
slots, the latest poll: whether the poll kept its schedule). A script, not a test:
nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from bench.proc_cpu import read_stat  # noqa: E402
from bench.trees import tree_before  # noqa: E402
from common.canbus import LoopbackCanBus  # noqa: E402
from common.transport import free_loopback_port, zenoh_config  # noqa: E402

FILES = ("services/force/service.py", "services/force/device.py")


class Counter:
    def __init__(self) -> None:
        self.n = 0
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.n += 1

    def value(self) -> int:
        with self.lock:
            return self.n


def cpu_s(pid: int) -> float:
    stat = read_stat(pid)
    if stat is None:
        raise SystemExit(f"process {pid} is gone")
    return stat.cpu_s


def run_once(tree: Path, can_args: list[str], port: int, session: zenoh.Session, count: Counter,
             warmup_s: float, seconds: float) -> tuple[float, int, dict[str, Any]]:
    """(CPU s, wrenches) of one service run from ``tree`` over the window, and its stats."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.force", *can_args, "--connect", f"tcp/127.0.0.1:{port}",
         "--rate-hz", "500", "--tare-store", "none", "--startup-timeout-ms", "2000", "--log-level", "WARNING"],
        cwd=tree, env=dict(os.environ, PYTHONPATH=str(tree)), stdin=subprocess.DEVNULL,
    )
    try:
        start = count.value()
        deadline = time.monotonic() + 60
        while count.value() == start:  # the first wrench: connected, tared
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the force service from {tree} published nothing")
            time.sleep(0.05)
        time.sleep(warmup_s)
        cpu0, n0 = cpu_s(proc.pid), count.value()
        time.sleep(seconds)
        cpu1, n1 = cpu_s(proc.pid), count.value()
        stats = query_stats(session)
    finally:
        proc.terminate()
        proc.wait(10)
    return cpu1 - cpu0, n1 - n0, stats


def query_stats(session: zenoh.Session) -> dict[str, Any]:
    """The service's ``force/stats`` (its whole run: start-up included)."""
    for reply in session.get("slipgrip/rig0/force/stats", timeout=5.0):
        if reply.ok is not None:
            out: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return out
    return {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", default="HEAD")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--warmup-s", type=float, default=2.0)
    args = parser.parse_args()

    can_bus = LoopbackCanBus().start()
    can_args = ["--can-interface", can_bus.interface, "--can-channel", can_bus.channel]
    board = subprocess.Popen([sys.executable, "-m", "services.force.simulated", *can_args, "--log-level", "WARNING"],
                             cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdin=subprocess.DEVNULL)
    port = free_loopback_port()
    per_wrench: dict[str, list[float]] = {"before": [], "after": []}
    try:
        with tempfile.TemporaryDirectory() as tmp, \
                zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])) as session:
            count = Counter()
            sub = session.declare_subscriber("slipgrip/rig0/force/wrench", count)
            trees = {"before": tree_before(args.against, Path(tmp), FILES), "after": ROOT}
            for _ in range(args.rounds):
                for label, tree in trees.items():  # alternating, back to back
                    cpu, n, stats = run_once(tree, can_args, port, session, count, args.warmup_s, args.seconds)
                    per_wrench[label].append(cpu / max(n, 1) * 1e6)
                    print(f"{label}: {cpu:.2f} CPU s, {n} wrenches ({n / args.seconds:.0f} Hz), "
                          f"{per_wrench[label][-1]:.0f} us a wrench; whole run: "
                          + ", ".join(f"{k} {stats.get(k)}" for k in ("polls", "missed", "skipped_slots", "late_max_us")),
                          flush=True)
            sub.undeclare()
    finally:
        board.terminate()
        board.wait(10)
        can_bus.stop()
    b, a = statistics.median(per_wrench["before"]), statistics.median(per_wrench["after"])
    print(f"against {args.against}, {args.rounds} rounds of {args.seconds} s: median CPU us a wrench "
          f"before {b:.0f}, after {a:.0f}, after/before {a / b:.2f}")


if __name__ == "__main__":
    main()
