"""CPU of the force board's exchange on the two loopback CAN buses (docs/cpu.md).

``.venv/bin/python bench/can_exchange.py remote|udp N``: N requests, each answered
with two frames by a second process (as the simulated NETCANOEM board answers the
force service), over python-can-remote's server (``remote``) or the ``udp_loopback``
bus (``udp``). Prints the CPU of this process and of its children (the responder and
the server, start-up included: run it with N = 1 too and subtract) and the round
trip's p50 and p99. A script, not a test: nothing is asserted.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from common.canbus import LoopbackCanBus, LoopbackCanServer, open_bus  # noqa: E402

RESPONDER = """
import sys
import can
from common.canbus import CanSettings, open_bus
bus = open_bus(CanSettings(sys.argv[1], sys.argv[2]))
print("ready", flush=True)
while (msg := bus.recv(5.0)) is not None and msg.arbitration_id != 0x7FF:
    bus.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False))
bus.shutdown()
"""


def main(kind: str, n: int) -> None:
    bus_obj: LoopbackCanServer | LoopbackCanBus = LoopbackCanServer() if kind == "remote" else LoopbackCanBus()
    bus_obj.start()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    responder = subprocess.Popen(
        [sys.executable, "-c", RESPONDER, bus_obj.interface, bus_obj.channel],
        stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )
    assert responder.stdout is not None and responder.stdout.readline().strip() == "ready"
    bus = open_bus(bus_obj.settings)
    cpu0 = time.process_time()
    round_trips = []
    for _ in range(n):
        t = time.perf_counter()
        bus.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        if bus.recv(2.0) is None or bus.recv(2.0) is None:
            raise SystemExit("a reply was lost")
        round_trips.append(time.perf_counter() - t)
    client_s = time.process_time() - cpu0
    bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
    responder.wait(10.0)
    bus.shutdown()
    bus_obj.stop()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    children_s = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    round_trips.sort()
    print(
        f"{kind} {n} exchanges: this process {client_s:.2f} s + responder and server {children_s:.2f} s; "
        f"round trip p50 {round_trips[n // 2] * 1e6:.0f} us, p99 {round_trips[int(n * 0.99)] * 1e6:.0f} us"
    )


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
