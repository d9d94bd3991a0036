"""The CPU floor of the demo's traffic: the same messages at the same rates between the
same processes, with nothing done with them.

The real-time demo (``slipgrip demo``) moves, per second: a wrench (117 B) 500 times
from the force service to three subscribers (estimator, controller, recorder), the
sim's truth (182 B) 500 times to two (camera, recorder), a current command (93 B) 500
times to two (motor, recorder), a grip command 100 times and the motor's state 100
times, 25 frames of 76.8 kB to two (estimator, recorder) and 25 estimates; and on two
CAN loopback buses the ATI board's 500 requests a second with their two reply frames
each, and the drive's RPDO and SYNC at 100 Hz with two TPDOs after each SYNC. Sizes and
rates are a demo recording's (``mcap``'s statistics, 2026-12-17).

This script runs that traffic as bare zenoh-python (every process a client of one
router on 127.0.0.1, as in the demo) and python-can's ``udp_multicast`` bus kept to
loopback (``common.canbus.LoopbackCanBus``, the demo's CAN buses), one process per
role, with each subscriber only copying the payload out and each reply only sent. No
physics, rendering, estimation, decoding or recording: what is left is what any
implementation of this pipeline in Python pays for its plumbing at these rates. The
router here has no access control (the demo's has), so the floor is a lower bound.

    .venv/bin/python -m bench.cpu_floor [--seconds 20] [--no-can] [--peers] [--json PATH]

It prints each role's CPU (user + system, /proc) over the window after a warm-up, as
a share of one core, and the total against the demo's budget of 0.8 of one core.
Not a test: a figure for docs/cpu.md.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can
import zenoh

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.proc_cpu import read_stat  # noqa: E402
from common.canbus import LOOPBACK_UDP_INTERFACE, CanSettings, LoopbackCanBus, open_bus  # noqa: E402
from common.transport import free_loopback_port  # noqa: E402

PREFIX = "slipgrip/rig0/"
WRENCH_HZ, TRUTH_HZ, COMMAND_HZ, MOTOR_HZ, FRAME_HZ = 500, 500, 500, 100, 25
SIZES = {
    "wrench": 117,
    "truth": 182,
    "current_cmd": 93,
    "grip": 112,
    "state": 105,
    "frame": 76_871,
    "slip": 296,
}
ROLES = ("force", "sim", "controller", "motor", "camera", "estimator", "recorder")
DEMO_BUDGET_CORES = 0.8


def _config(router: str, listen: str | None) -> zenoh.Config:

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"' if listen else '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    if listen:  # a peer: finds the others through the router (gossip) and links to them
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _every(hz: float, stop: threading.Event, fn: Callable[[], None]) -> None:
    """Call ``fn`` at ``hz`` on this thread, by deadline (no drift), until ``stop``."""
    period = 1.0 / hz
    due = time.monotonic() + period
    while not stop.is_set():
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        fn()
        due += period
        if due < time.monotonic():  # fell behind: no burst
            due = time.monotonic() + period


def _worker(
    stop: threading.Event,
) -> tuple[queue.SimpleQueue[Callable[[], None]], threading.Thread]:
    """A thread that runs the callables handed to it: zenoh's callbacks only hand off."""
    work: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()

    def run() -> None:
        while not stop.is_set():
            try:
                fn = work.get(timeout=0.2)
            except queue.Empty:
                continue
            fn()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return work, thread


def _can_bus(channel: str) -> can.BusABC:
    return open_bus(CanSettings(interface=LOOPBACK_UDP_INTERFACE, channel=channel))


def run_role(
    role: str, router: str, ft_channel: str | None, drive_channel: str | None, listen: str | None
) -> None:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    payload = {name: os.urandom(size) for name, size in SIZES.items()}
    threads: list[threading.Thread] = []
    buses = []

    received = [0]  # samples taken in (a += on zenoh's threads: a count, not exact under races)

    def take(sample: zenoh.Sample) -> None:  # a subscriber that only copies out
        sample.payload.to_bytes()
        received[0] += 1

    with zenoh.open(_config(router, listen)) as session:
        pub = {
            name: session.declare_publisher(PREFIX + key)
            for name, key in (
                ("wrench", "force/wrench"),
                ("truth", "sim/truth"),
                ("current_cmd", "motor/current_cmd"),
                ("grip", "controller/grip"),
                ("state", "motor/state"),
                ("frame", "camera/frame"),
                ("slip", "estimator/slip"),
            )
        }
        subs = []

        def spawn(target: Callable[..., None], *args: Any) -> None:
            thread = threading.Thread(target=target, args=args, daemon=True)
            thread.start()
            threads.append(thread)

        if role == "force":
            if ft_channel is not None:
                bus = _can_bus(ft_channel)
                buses.append(bus)
                request = can.Message(arbitration_id=0x01, data=b"", is_extended_id=False)

                def poll() -> None:
                    bus.send(request)
                    for _ in range(2):
                        if bus.recv(0.05) is None:
                            break
                    pub["wrench"].put(payload["wrench"])

                spawn(_every, WRENCH_HZ, stop, poll)
            else:
                spawn(_every, WRENCH_HZ, stop, lambda: pub["wrench"].put(payload["wrench"]))
        elif role == "sim":
            spawn(_every, TRUTH_HZ, stop, lambda: pub["truth"].put(payload["truth"]))
            if ft_channel is not None:
                board = _can_bus(ft_channel)
                buses.append(board)
                replies = [
                    can.Message(arbitration_id=0x02, data=bytes(8), is_extended_id=False)
                ] * 2

                def answer() -> None:
                    while not stop.is_set():
                        if board.recv(0.2) is not None:
                            for reply in replies:
                                board.send(reply)

                spawn(answer)
            if drive_channel is not None:
                drive = _can_bus(drive_channel)
                buses.append(drive)
                tpdos = [
                    can.Message(arbitration_id=0x180 + 1, data=bytes(8), is_extended_id=False),
                    can.Message(arbitration_id=0x280 + 1, data=bytes(8), is_extended_id=False),
                ]

                def drive_loop() -> None:
                    while not stop.is_set():
                        msg = drive.recv(0.2)
                        if msg is not None and msg.arbitration_id == 0x80:  # SYNC
                            for tpdo in tpdos:
                                drive.send(tpdo)

                spawn(drive_loop)
        elif role == "controller":
            work, thread = _worker(stop)
            threads.append(thread)
            count = [0]

            def command() -> None:
                pub["current_cmd"].put(payload["current_cmd"])
                count[0] += 1
                if count[0] % (COMMAND_HZ // 100) == 0:
                    pub["grip"].put(payload["grip"])

            def on_wrench(sample: zenoh.Sample) -> None:
                take(sample)
                work.put(command)

            subs.append(session.declare_subscriber(PREFIX + "force/wrench", on_wrench))
            subs.append(session.declare_subscriber(PREFIX + "estimator/slip", take))
            subs.append(session.declare_subscriber(PREFIX + "motor/state", take))
        elif role == "motor":
            subs.append(session.declare_subscriber(PREFIX + "motor/current_cmd", take))
            if drive_channel is not None:
                master = _can_bus(drive_channel)
                buses.append(master)
                rpdo = can.Message(arbitration_id=0x200 + 1, data=bytes(6), is_extended_id=False)
                sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)

                def cycle() -> None:
                    master.send(rpdo)
                    master.send(sync)
                    pub["state"].put(payload["state"])

                def feedback() -> None:
                    while not stop.is_set():
                        master.recv(0.2)

                spawn(_every, MOTOR_HZ, stop, cycle)
                spawn(feedback)
            else:
                spawn(_every, MOTOR_HZ, stop, lambda: pub["state"].put(payload["state"]))
        elif role == "camera":
            subs.append(session.declare_subscriber(PREFIX + "sim/truth", take))
            spawn(_every, FRAME_HZ, stop, lambda: pub["frame"].put(payload["frame"]))
        elif role == "estimator":
            work, thread = _worker(stop)
            threads.append(thread)

            def on_frame(sample: zenoh.Sample) -> None:
                take(sample)
                work.put(lambda: pub["slip"].put(payload["slip"]))

            subs.append(session.declare_subscriber(PREFIX + "force/wrench", take))
            subs.append(session.declare_subscriber(PREFIX + "camera/frame", on_frame))
        elif role == "recorder":
            subs.append(session.declare_subscriber(PREFIX + "**", take))
        else:
            raise SystemExit(f"unknown role {role!r}")
        print("ready", flush=True)
        while not stop.is_set():
            stop.wait(0.5)
        for thread in threads:
            thread.join(1.0)
        for sub in subs:
            sub.undeclare()
    for bus in buses:
        bus.shutdown()
    print(json.dumps({"received": received[0]}), flush=True)


def run_router(listen: str) -> None:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):
        print("ready", flush=True)
        while not stop.is_set():
            stop.wait(0.5)


def _start(args: list[str]) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.cpu_floor", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"{args}: did not start ({line!r})")
    return proc


@dataclass(frozen=True)
class Floor:
    """One window's figures: each process's share of a core, by role."""

    window_s: float
    can: bool
    mode: str  # "client" (as the demo) or "peer"
    cores: dict[str, float]
    total_cores: float
    received: dict[str, int]  # samples each subscribing role took in, over its whole run
    load_average: tuple[float, float, float]
    budget_cores: float = DEMO_BUDGET_CORES

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def measure(seconds: float, warmup_s: float, can_buses: bool, peers: bool) -> Floor:
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    procs: dict[str, subprocess.Popen[str]] = {}
    with LoopbackCanBus() as ft, LoopbackCanBus() as drive:
        can_args = ["--ft", ft.channel, "--drive", drive.channel] if can_buses else []
        try:
            procs["router"] = _start(["--router", router])
            for role in ROLES:
                listen = ["--listen", f"tcp/127.0.0.1:{free_loopback_port()}"] if peers else []
                procs[role] = _start(["--role", role, "--connect", router, *can_args, *listen])
            time.sleep(warmup_s)
            before = {name: read_stat(p.pid) for name, p in procs.items()}
            t0 = time.monotonic()
            time.sleep(seconds)
            after = {name: read_stat(p.pid) for name, p in procs.items()}
            elapsed = time.monotonic() - t0
        finally:
            for proc in procs.values():
                proc.terminate()
            received: dict[str, int] = {}
            for name, proc in procs.items():
                try:
                    out, _ = proc.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    continue
                lines = out.strip().splitlines()
                if name != "router" and lines:
                    received[name] = json.loads(lines[-1])["received"]
    cores: dict[str, float] = {}
    for name in procs:
        b, a = before[name], after[name]
        if a is None or b is None:
            raise RuntimeError(f"{name} exited during the window")
        cores[name] = (a.cpu_s - b.cpu_s) / elapsed
    return Floor(
        window_s=round(elapsed, 2),
        can=can_buses,
        mode="peer" if peers else "client",
        cores={k: round(v, 4) for k, v in cores.items()},
        total_cores=round(sum(cores.values()), 4),
        received=received,
        load_average=os.getloadavg(),
    )


def format_floor(result: Floor) -> str:
    lines = [
        f"the demo's traffic, bare (window {result.window_s} s, CAN {'on' if result.can else 'off'}, "
        f"zenoh {result.mode}s, load average {result.load_average[0]:.2f}):"
    ]
    lines += [f"  {name:11s} {value:6.3f} of a core" for name, value in result.cores.items()]
    lines.append(
        f"  {'total':11s} {result.total_cores:6.3f} cores (the demo's budget: "
        f"{result.budget_cores} averaged over the run, start-up included)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measuring window (default 20)")
    parser.add_argument(
        "--warmup", type=float, default=3.0, help="seconds before the window (default 3)"
    )
    parser.add_argument("--no-can", action="store_true", help="zenoh traffic only")
    parser.add_argument(
        "--peers",
        action="store_true",
        help="every role a peer linked to the others (the router for discovery only)",
    )
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--role", choices=ROLES, help=argparse.SUPPRESS)
    parser.add_argument("--router", help=argparse.SUPPRESS)
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    parser.add_argument("--ft", help=argparse.SUPPRESS)
    parser.add_argument("--drive", help=argparse.SUPPRESS)
    parser.add_argument("--listen", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.router:
        run_router(args.router)
        return 0
    if args.role:
        run_role(args.role, args.connect, args.ft, args.drive, args.listen)
        return 0
    result = measure(args.seconds, args.warmup, not args.no_can, args.peers)
    print(format_floor(result))
    if args.json:
        args.json.write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
