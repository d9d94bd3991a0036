"""CPU of one subscriber process per message it receives, through a zenoh router.

``.venv/bin/python bench/dispatch_cpu.py MODE TREE [TREE ...] [--runs N] [--window-s S]``
runs, in this process, a zenoh router on tcp/127.0.0.1 and a publisher, and in a
child process the subscriber of MODE, with the code of each TREE (a checkout or a
``git archive`` of one; the child runs with ``PYTHONPATH=TREE`` and that cwd):

- ``subscribe``: a ``ZenohRuntime`` client with one ``subscribe`` on ``force/wrench``
  (a Wrench at 500 Hz) and a handler that only counts: the per-message path every
  service has (zenoh's callback, decode, queue, the service thread's wake-up);
- ``recorder``: ``python -m services.recorder`` (client) on the rig's ``**``, fed four
  keys at 500 Hz each (2,000 messages a second, the small messages of the demo:
  wrench, current command, truth, grip), into an MCAP file under /tmp (deleted).

After the child is subscribed and ``--warmup-s`` have passed, the child's user +
system CPU (``/proc/<pid>/stat``) over ``--window-s`` of publishing, divided by the
messages published in that window, is the figure: us of CPU a message. The trees run
alternately (A B B A ...), so that the machine's load falls on both alike. A script,
not a test: nothing is asserted; it prints one line a run and the medians.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from bench.proc_cpu import read_stat  # noqa: E402
from common.messages import (  # noqa: E402
    CurrentCommand,
    GripCommand,
    Message,
    SimTruth,
    Wrench,
    encode,
)
from common.transport import zenoh_config  # noqa: E402

RIG = "benchdispatch"
RATE_HZ = 500.0

SUBSCRIBER = """
import signal, sys
from common.messages import Wrench
from common.runtime import ZenohRuntime
from common.transport import zenoh_config
count = [0]
rt = ZenohRuntime("benchsub", sys.argv[1], zenoh_config(mode="client", connect=[sys.argv[2]]))
signal.signal(signal.SIGINT, lambda *a: rt.request_stop(0))
signal.signal(signal.SIGTERM, lambda *a: rt.request_stop(0))
with rt:
    rt.subscribe("force/wrench", Wrench, lambda msg: count.__setitem__(0, count[0] + 1))
    rt.run()
print(count[0], flush=True)
"""


def messages(mode: str) -> list[tuple[str, Message]]:
    """(rig-relative key, message) for each key the publisher sends."""
    wrench = Wrench(stamp_ns=time.time_ns(), force_n=(0.1, -0.2, 4.7), torque_nm=(0.001, 0.002, 0.0),
                    status=0, valid=True)  # fmt: skip
    if mode == "subscribe":
        return [("force/wrench", wrench)]
    current = CurrentCommand(stamp_ns=time.time_ns(), current_a=0.31, grip_force_n=4.7,
                             cause_stamp_ns=time.time_ns())  # fmt: skip
    truth = SimTruth(stamp_ns=time.time_ns(), phi=0.2, mu=0.8, grip_force_n=4.7, load_force_n=0.2,
                     contact_radius_m=0.004, displacement_m=1e-5, gross_slip=False,
                     object_slip_m=0.0)  # fmt: skip
    grip = GripCommand(stamp_ns=time.time_ns(), grip_force_n=4.7, phi_target=0.2, phi=0.21,
                       law="feedforward", mu_hat=None)  # fmt: skip
    return [("force/wrench", wrench), ("motor/current_cmd", current), ("sim/truth", truth),
            ("controller/grip", grip)]  # fmt: skip


class Publisher:
    """Puts each message every 1/RATE_HZ s on its own thread, its seq one more each time
    (as a publisher's); ``sent`` counts puts."""

    def __init__(self, session: zenoh.Session, mode: str) -> None:
        self._pubs = [
            (session.declare_publisher(f"slipgrip/{RIG}/{key}"), msg) for key, msg in messages(mode)
        ]
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def matched(self) -> bool:
        return all(pub.matching_status.matching for pub, _ in self._pubs)  # type: ignore[attr-defined]

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        period_s = 1.0 / RATE_HZ
        due = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            for pub, msg in self._pubs:
                msg.seq = seq
                pub.put(encode(msg))
                self.sent += 1
            seq += 1
            due += period_s
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:  # far behind: no burst
                due = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        for pub, _ in self._pubs:
            pub.undeclare()


def cpu_s(pid: int) -> float:
    stat = read_stat(pid)
    if stat is None:
        raise RuntimeError(f"the subscriber {pid} is gone")
    return stat.cpu_s


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU s of each thread of ``pid`` by its name (threads of one name summed)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            stat = read_stat_path(task / "stat")
        except OSError:
            continue
        out[name] = out.get(name, 0.0) + stat
    return out


def read_stat_path(path: Path) -> float:
    fields = path.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one_run(mode: str, tree: Path, endpoint: str, session: zenoh.Session, args: argparse.Namespace) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out_dir = tempfile.mkdtemp(prefix="dispatch-cpu-")
    if mode == "subscribe":
        cmd = [sys.executable, "-c", SUBSCRIBER, RIG, endpoint]
    else:
        cmd = [sys.executable, "-m", "services.recorder", "-o", f"{out_dir}/run.mcap", "--rig", RIG,
               "--mode", "client", "--connect", endpoint, "--if-exists", "overwrite",
               "--log-level", "WARNING"]  # fmt: skip
    child = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE, text=True)
    pub = Publisher(session, mode)
    try:
        deadline = time.monotonic() + 60
        while not pub.matched():
            if time.monotonic() > deadline or child.poll() is not None:
                raise RuntimeError(f"{tree}: the subscriber did not subscribe")
            time.sleep(0.05)
        pub.start()
        time.sleep(args.warmup_s)
        cpu0, sent0, threads0 = cpu_s(child.pid), pub.sent, thread_cpu_s(child.pid)
        time.sleep(args.window_s)
        cpu1, sent1, threads1 = cpu_s(child.pid), pub.sent, thread_cpu_s(child.pid)
    finally:
        pub.stop()
        child.send_signal(signal.SIGINT)
        out, _ = child.communicate(timeout=60)
        for f in Path(out_dir).iterdir():
            f.unlink()
        os.rmdir(out_dir)
    us = (cpu1 - cpu0) / max(sent1 - sent0, 1) * 1e6
    got = f", child counted {out.strip()}" if mode == "subscribe" else ""
    print(f"{tree}: {us:.1f} us CPU/msg ({cpu1 - cpu0:.2f} CPU s, {sent1 - sent0} msgs{got})", flush=True)
    if args.threads:
        per = {name: threads1[name] - threads0.get(name, 0.0) for name in threads1}
        print("  threads, us/msg: " + ", ".join(
            f"{name} {cpu / max(sent1 - sent0, 1) * 1e6:.1f}"
            for name, cpu in sorted(per.items(), key=lambda kv: -kv[1]) if cpu > 0))  # fmt: skip
    return us


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=("subscribe", "recorder"))
    parser.add_argument("trees", nargs="+", type=Path)
    parser.add_argument("--runs", type=int, default=3, help="runs of each tree")
    parser.add_argument("--warmup-s", type=float, default=3.0)
    parser.add_argument("--window-s", type=float, default=10.0)
    parser.add_argument("--threads", action="store_true", help="also the CPU of each thread")
    args = parser.parse_args()
    results: dict[Path, list[float]] = {tree: [] for tree in args.trees}
    with socket.socket() as sock:  # a free port (the router binds it next)
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    router_config = zenoh_config(mode="router", listen=[endpoint])
    with zenoh.open(router_config), zenoh.open(zenoh_config(mode="client", connect=[endpoint])) as session:
        order = list(args.trees)
        for i in range(args.runs):
            for tree in order if i % 2 == 0 else reversed(order):
                results[tree].append(one_run(args.mode, tree, endpoint, session, args))
    for tree, figures in results.items():
        print(f"{tree}: median {statistics.median(figures):.1f} us CPU/msg over {len(figures)} runs "
              f"({', '.join(f'{f:.1f}' for f in figures)})")  # fmt: skip


if __name__ == "__main__":
    main()
