"""CPU of ``Epos4Master.set_current``, the working tree against an earlier commit's.

``.venv/bin/python bench/motor_setpoint_cpu.py [--against REV] [--rounds R] [--n N]``:
a simulated EPOS4 and the master on a python-can ``virtual`` bus in one process (the
drive's canopen traffic on its own threads); the master takes ``N`` set-points, one
per mille in two new (0.1 A + 1 mA steps), as the motor service does on each
``CurrentCommand``. Two copies of the tree alternate, one process a round each: the
working tree ("after") and the same with ``services/motor/master.py`` as it was at
``REV`` (default HEAD; "before"). Prints the median of the calling thread's CPU per
set-point (``time.thread_time``: the drive's threads left out). A script, not a test:
nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.trees import tree_before  # noqa: E402

FILES = ("services/motor/master.py",)

WORKER = """
import statistics, sys, time, uuid
import can, canopen
from services.motor.master import Epos4Master, MasterConfig
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
channel = f"bench-{uuid.uuid4().hex[:8]}"
def network():
    net = canopen.Network(can.Bus(interface="virtual", channel=channel))
    net.NOTIFIER_CYCLE = 0.05
    net.connect()
    return net
drive = SimulatedEpos4(network(), SimulatedDriveConfig(current_time_constant_s=0.002))
drive.start()
master = Epos4Master(network(), MasterConfig(max_current_a=2.0))
master.start()
def run(n):
    t0 = time.thread_time()
    for i in range(n):
        master.set_current(0.1 + (i % 500) * 0.001, valid_for_s=0.2)
    return (time.thread_time() - t0) / n * 1e6
run(500)
print(statistics.median(run(int(sys.argv[1])) for _ in range(5)))
master.close()
drive.stop()
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", default="HEAD")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--n", type=int, default=3000, help="set-points per sample (5 samples a round)")
    args = parser.parse_args()
    times: dict[str, list[float]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"before": tree_before(args.against, Path(tmp), FILES), "after": ROOT}
        for _ in range(args.rounds):
            for label, tree in trees.items():  # alternating, back to back
                out = subprocess.run([sys.executable, "-c", WORKER, str(args.n)], cwd=tree,
                                     env=dict(os.environ, PYTHONPATH=str(tree)),
                                     check=True, capture_output=True, text=True).stdout
                times[label].append(float(out.split()[-1]))
                print(f"{label}: {times[label][-1]:.1f} us a set-point", flush=True)
    b, a = statistics.median(times["before"]), statistics.median(times["after"])
    print(f"against {args.against}, {args.rounds} rounds: median CPU us a set-point before {b:.1f}, "
          f"after {a:.1f}, after/before {a / b:.2f}")


if __name__ == "__main__":
    main()
