"""CPU time of process trees over a window of wall-clock time, from /proc.

``CpuSampler(roots)`` samples, every ``period_s`` on a thread, the user + system CPU
time of each root pid and every descendant (by name: the process's argv, see
``process_name``). ``between(t0_ns, t1_ns)`` is the CPU each name spent between the two
CLOCK_REALTIME instants, from the samples nearest inside the window: a benchmark
takes the window of its steady state (after warm-up, before the end), so start-up
and shut-down are left out alike for every chain measured this way. A process that
exits inside the window loses its CPU since its last sample: the window should end
before the processes stop. Resolution: the kernel's clock tick (10 ms at 100 Hz).

The /proc readers here (``read_stat``, ``read_cmdline``, ``process_name``,
``descendants``) are also what ``bench/test_cpu.py`` accounts a whole run with.
"""

from __future__ import annotations

import bisect
import os
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Stat:
    """What this module reads of ``/proc/<pid>/stat`` (proc(5): fields 4, 14, 15, 22)."""

    ppid: int
    user_s: float
    system_s: float
    start_ticks: int  # since boot: with the pid, names one process (pids are reused)

    @property
    def cpu_s(self) -> float:
        return self.user_s + self.system_s


def read_stat(pid: int) -> Stat | None:
    """``pid``'s stat, None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # after the command's closing parenthesis: fields[0] is field 3 (state)
    fields = text.rsplit(")", 1)[1].split()
    return Stat(int(fields[1]), int(fields[11]) * TICK_S, int(fields[12]) * TICK_S, int(fields[19]))


def cpu_s(pid: int) -> float:
    """``pid``'s user + system CPU time, s; raises ProcessLookupError once it is gone."""
    stat = read_stat(pid)
    if stat is None:
        raise ProcessLookupError(pid)
    return stat.cpu_s


def read_cmdline(pid: int) -> list[str]:
    """``pid``'s argv, empty once it is gone (or for a kernel thread)."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [a for a in raw.decode(errors="replace").split("\0") if a]


def process_name(argv: list[str]) -> str:
    """A short name for a process from its argv: ``router`` for our zenoh router,
    ``can-bus`` for a python-can-remote server, the module after ``-m`` (its last
    part: ``force``, ``sim``; a ``common.standby``'s, its service's), ``dora-ROLE`` for a bench/dora node, ``dora-run`` for
    dora's CLI, ``controller`` for the publish probe run as the controller,
    ``SCRIPT:ARG`` for a script with an argument, else the program's base name
    (``-c`` for ``python -c``); ``?`` without an argv."""
    if "can_remote" in argv:
        return "can-bus"
    for i, arg in enumerate(argv):
        if arg == "-m" and i + 1 < len(argv):
            module = argv[i + 1]
            if module == "common.standby" and i + 2 < len(argv):  # a standby: of its service
                module = argv[i + 2]
            return "router" if module == "common.transport" else module.rsplit(".", 1)[-1]
        if arg.endswith("nodes.py") and i + 1 < len(argv):
            return "dora-" + argv[i + 1]
        if arg.endswith("publish_probe.py") and "services.controller" in argv:
            return "controller"
        if arg.endswith("/bin/dora"):
            return "dora-run"  # dora's CLI: the daemon of ``dora run``
        if arg.endswith(".py") and i + 1 < len(argv):
            return Path(arg).stem + ":" + argv[i + 1]
    if not argv:
        return "?"
    prog = Path(argv[0]).name
    if prog.startswith("python") and len(argv) > 1:
        prog = Path(argv[1]).name
    return prog


def all_stats() -> dict[int, Stat]:
    """The stat of every process now."""
    stats: dict[int, Stat] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit() and (st := read_stat(int(entry.name))) is not None:
            stats[int(entry.name)] = st
    return stats


def descendants(roots: Iterable[int], stats: dict[int, Stat] | None = None) -> set[int]:
    """``roots`` and every process below them (in ``stats``, by default read now)."""
    parent_of = {pid: st.ppid for pid, st in (all_stats() if stats is None else stats).items()}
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
            st = read_stat(pid)
            if st is None:
                continue
            # named again at every sample: a child seen between its fork and its exec
            # still has its parent's command line (a process gone meanwhile keeps its name)
            argv = read_cmdline(pid)
            if argv or pid not in self._names:
                self._names[pid] = process_name(argv) if argv else str(pid)
            cpu[pid] = st.cpu_s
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
