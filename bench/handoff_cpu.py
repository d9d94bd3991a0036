"""CPU of one hand-off to a ZenohRuntime's service thread: ``call_soon`` from another
thread while the service thread waits, as a zenoh callback hands it each sample.

``.venv/bin/python bench/handoff_cpu.py TREE [TREE ...] [--rounds R] [--n N]`` runs,
for each TREE (a checkout or a ``git archive``; the child runs with ``PYTHONPATH=TREE``)
in turn, R times alternately (A B B A ...), a child process that opens a ZenohRuntime
(a peer on 127.0.0.1, no one else on it), runs its service thread, and from a second
thread calls ``call_soon`` N times, each once the previous one has run and 0.2 ms
have passed (the service thread is back waiting). The child prints its process CPU
(``resource.getrusage``) over the N hand-offs, less that of the same N sleeps without
hand-offs, per hand-off in us. A script, not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

CHILD = """
import resource, sys, threading, time
from common.runtime import ZenohRuntime
from common.transport import zenoh_config

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

n = int(sys.argv[1])
rt = ZenohRuntime("handoff", "benchhandoff", zenoh_config(), status_period_s=None)
ran = threading.Semaphore(0)
with rt:
    service = threading.Thread(target=rt.run)
    service.start()
    time.sleep(0.5)
    c0 = cpu()
    for _ in range(n):
        time.sleep(0.0002)
    sleeps = cpu() - c0
    c0 = cpu()
    for _ in range(n):
        time.sleep(0.0002)
        rt.call_soon(ran.release)
        ran.acquire()
    handoffs = cpu() - c0
    rt.request_stop()
    service.join()
print((handoffs - sleeps) / n * 1e6)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trees", nargs="+", type=Path)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--n", type=int, default=20_000)
    args = parser.parse_args()
    results: dict[Path, list[float]] = {tree: [] for tree in args.trees}
    for i in range(args.rounds):
        for tree in args.trees if i % 2 == 0 else reversed(args.trees):
            out = subprocess.run(
                [sys.executable, "-c", CHILD, str(args.n)], cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                capture_output=True, text=True, check=True, timeout=600,
            )  # fmt: skip
            us = float(out.stdout.split()[-1])
            results[tree].append(us)
            print(f"{tree}: {us:.1f} us CPU a hand-off", flush=True)
    for tree, figures in results.items():
        print(f"{tree}: median {statistics.median(figures):.1f} us over {len(figures)} "
              f"({', '.join(f'{f:.1f}' for f in figures)})")  # fmt: skip


if __name__ == "__main__":
    main()
