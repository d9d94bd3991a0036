"""The demo's CPU per process, the sim's steady state apart, for trees run back to back.

    .venv/bin/python bench/sim_demo_cpu.py TREE [TREE ...] [--rounds 1] [--out-dir /tmp/a]

For each round and each tree in turn, runs ``python -m services.cli demo --quiet -o
OUT`` with the tree as its cwd and ``PYTHONPATH`` (a ``git archive`` of a commit, so
that each run is that commit's code and nothing else), samples ``/proc/<pid>/stat`` of
its process tree every ``--sample-s`` and prints, when it exits: every process's CPU
seconds (the last sample of each, so the final fraction of a second of a process is
missed alike in every run), the total, the wall time, the load average at the start,
and the sim's CPU per second of wall time between ``--steady`` seconds of its life
(default 10-30 s: the load profile running, start-up over). The demo's console
output (its summary, or why it failed) is kept beside the recording, which is deleted.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from proc_cpu import all_stats, descendants, process_name, read_cmdline  # noqa: E402


def run_demo(tree: Path, out: Path, sample_s: float, steady: tuple[float, float]) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree.resolve()))
    load = os.getloadavg()[0]
    t0 = time.monotonic()
    argv = [sys.executable, "-m", "services.cli", "demo", "--quiet", "-o", str(out)]
    console = out.with_suffix(".console.txt").open("wb")  # the demo's summary, or its error
    proc = subprocess.Popen(argv, cwd=tree, env=env, stdout=console, stderr=subprocess.STDOUT)
    cpu: dict[tuple[int, int], tuple[str, float]] = {}
    sim_series: list[tuple[float, float]] = []  # (s since the sim started, its CPU s)
    sim_key: tuple[int, int] | None = None
    sim_t0 = 0.0
    while proc.poll() is None:
        stats = all_stats()
        now = time.monotonic()
        for pid in descendants([proc.pid], stats):
            st = stats.get(pid)
            if st is None:
                continue
            key = (pid, st.start_ticks)
            name = process_name(read_cmdline(pid))
            if name == "?" and key in cpu:  # exited (a zombie has no argv): its name stays
                name = cpu[key][0]
            cpu[key] = (name, st.cpu_s)
            if name == "sim":
                if sim_key is None:
                    sim_key, sim_t0 = key, now
                if key == sim_key:
                    sim_series.append((now - sim_t0, st.cpu_s))
        time.sleep(sample_s)
    wall_s = time.monotonic() - t0
    console.close()
    totals: dict[str, float] = {}
    for name, cpu_s in cpu.values():
        totals[name] = totals.get(name, 0.0) + cpu_s
    inside = [(t, c) for t, c in sim_series if steady[0] <= t <= steady[1]]
    steady_cores = (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0]) if len(inside) > 1 else float("nan")
    return {"exit": float(proc.returncode), "wall_s": wall_s, "load": load, "total": sum(totals.values()),
            "sim_steady_cores": steady_cores, **totals}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trees", nargs="+", type=Path)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--out-dir", type=Path, default=Path("/tmp"))
    parser.add_argument("--sample-s", type=float, default=0.2)
    parser.add_argument("--steady", default="10,30", help="the sim's steady window, s of its life: A,B")
    args = parser.parse_args()
    steady = tuple(float(v) for v in args.steady.split(","))
    for r in range(args.rounds):
        for i, tree in enumerate(args.trees):
            out = args.out_dir / f"demo-{r}-{i}.mcap"
            res = run_demo(tree, out, args.sample_s, (steady[0], steady[1]))
            head = (f"round {r + 1} {tree}: exit {res.pop('exit'):.0f}, wall {res.pop('wall_s'):.1f} s, "
                    f"load {res.pop('load'):.1f}, total {res.pop('total'):.2f} CPU s, "
                    f"sim steady {res.pop('sim_steady_cores'):.3f} cores")
            print(head)
            print("   " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(res.items(), key=lambda kv: -kv[1])), flush=True)
            out.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
