"""CPU time of process trees over a window of wall-clock time, from /proc.

``CpuSampler(roots)`` samples, every ``period_s`` on a thread, the user + system CPU
time of each root pid and every descendant (by name: the process's argv, see
``_name``). ``between(t0_ns, t1_ns)`` is the CPU each name spent between the two
CLOCK_REALTIME instants, from the samples nearest inside the window: a benchmark
takes the window of its steady state (after warm-up, before the end), so start-up
and shut-down are left out alike for every chain measured this way. A process that
exits inside the window loses its CPU since its last sample: the window should end
before the processes stop. Resolution: the kernel's clock tick (10 ms at 100 Hz).
"""

from __future__ import annotations

import bisect
import os
import threading
import time
from collections.abc import Iterable
from pathlib import Path

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> tuple[int, float] | None:
    """(parent pid, utime + stime in s) of ``pid``, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), (int(fields[11]) + int(fields[12])) * TICK_S


def _name(pid: int) -> str:
    """A short name from argv: the module after ``-m`` (its last part), ``dora-ROLE``
    for a bench/dora node, ``dora-run`` for dora's CLI, ``SCRIPT:ARG`` for a script
    with an argument, else the program's base name."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return str(pid)
    argv = [a for a in argv if a]
    for i, arg in enumerate(argv):
        if arg == "-m" and i + 1 < len(argv):
            return argv[i + 1].rsplit(".", 1)[-1] if argv[i + 1] != "services.controller" else "controller"
        if arg.endswith("nodes.py") and i + 1 < len(argv):
            return "dora-" + argv[i + 1]
        if arg.endswith("publish_probe.py") and "services.controller" in argv:
            return "controller"
        if arg.endswith("/bin/dora"):
            return "dora-run"  # dora's CLI: the daemon of ``dora run``
        if arg.endswith(".py") and i + 1 < len(argv):
            return Path(arg).stem + ":" + argv[i + 1]
    return Path(argv[0]).name if argv else str(pid)


def descendants(roots: Iterable[int]) -> set[int]:
    """``roots`` and every process below them."""
    parent_of: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            st = _stat(int(entry.name))
            if st is not None:
                parent_of[int(entry.name)] = st[0]
    found = set(roots)
    grew = True
    while grew:
        grew = False
        for pid, ppid in parent_of.items():
            if ppid in found and pid not in found:
                found.add(pid)
                grew = True
    return found


class CpuSampler:
    """Samples the CPU time of process trees; use as a context manager."""

    def __init__(self, roots: Iterable[int] = (), period_s: float = 0.25) -> None:
        self._roots = set(roots)
        self._period_s = period_s
        self._names: dict[int, str] = {}
        self._times: list[int] = []  # CLOCK_REALTIME ns of each sample
        self._samples: list[dict[int, float]] = []  # pid -> CPU s, per sample
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)
        self._lock = threading.Lock()

    def add(self, pid: int) -> None:
        """Watch ``pid``'s tree too (a process started after the sampler)."""
        with self._lock:
            self._roots.add(pid)

    def sample(self) -> None:
        """Take one sample now."""
        with self._lock:
            roots = set(self._roots)
        now = time.time_ns()
        cpu: dict[int, float] = {}
        for pid in descendants(roots):
            st = _stat(pid)
            if st is None:
                continue
            # named again at every sample: a child seen between its fork and its exec
            # still has its parent's command line (a process gone meanwhile keeps its name)
            name = _name(pid)
            if name != str(pid) or pid not in self._names:
                self._names[pid] = name
            cpu[pid] = st[1]
        with self._lock:
            self._times.append(now)
            self._samples.append(cpu)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self._period_s)

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def between(self, t0_ns: int, t1_ns: int) -> tuple[float, dict[str, float]]:
        """(seconds of wall clock, CPU seconds per process name) between the first
        sample at or after ``t0_ns`` and the last at or before ``t1_ns``; two
        processes of one name add up. Raises ValueError without two samples in the window."""
        with self._lock:
            i = bisect.bisect_left(self._times, t0_ns)
            j = bisect.bisect_right(self._times, t1_ns) - 1
            if j <= i:
                raise ValueError("fewer than two CPU samples in the window")
            first, last = self._samples[i], self._samples[j]
            wall_s = (self._times[j] - self._times[i]) / 1e9
        per_name: dict[str, float] = {}
        for pid, end in last.items():
            start = first.get(pid)
            if start is None:
                continue  # started inside the window: not a process of the steady state
            name = self._names.get(pid, str(pid))
            per_name[name] = per_name.get(name, 0.0) + end - start
        return wall_s, per_name
