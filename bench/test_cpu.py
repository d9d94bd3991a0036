"""The demo's CPU budget (issue 16): CPU seconds of every process of ``slipgrip demo``.

Runs ``slipgrip demo`` (as ``make demo`` does, its output in a temporary directory)
and samples ``/proc/<pid>/stat`` (utime + stime, read by ``bench/proc_cpu.py``) of every process of its tree
every ``SAMPLE_S`` until it exits: per process its CPU seconds, its share of one
core over its own lifetime and over the whole run. The whole tree's total,
start-up and shut-down included, is the kernel's own account of the demo and all
the processes it waited for (``os.wait4``'s rusage), not the sum of the samples
(which misses the last ``SAMPLE_S`` of each process). CPU seconds are what load
does not inflate much; wall-clock shares are printed with the load average beside
them. Printed as a table, written to ``bench/cpu-results.json``, with the demo's
summary figures (settling, estimation error, gross slip) for comparison.

Target of the issue: the total at most 0.8 of one core averaged over the run.
Nothing is asserted (``make bench``, not a test): the figures are the result.
Run: ``.venv/bin/python -m pytest -q -s -m bench bench/test_cpu.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import pytest

from bench.proc_cpu import all_stats, descendants, process_name, read_cmdline

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "cpu-results.json"
SAMPLE_S = 0.1
TARGET_CORES = 0.8


@dataclass
class ProcessCpu:
    """One process of the tree: its CPU seconds as last sampled."""

    name: str
    pid: int
    cpu_s: float
    user_s: float
    system_s: float
    first_seen_s: float  # since the run started
    last_seen_s: float

    @property
    def lifetime_s(self) -> float:
        return max(self.last_seen_s - self.first_seen_s, SAMPLE_S)


@dataclass
class TreeCpu:
    """The CPU account of one command and every process it started."""

    argv: list[str]
    exit_code: int
    wall_s: float
    total_cpu_s: float  # rusage of the command and its waited-for descendants
    total_user_s: float
    total_system_s: float
    loadavg_start: list[float]
    loadavg_end: list[float]
    processes: list[ProcessCpu] = field(default_factory=list)

    @property
    def cores(self) -> float:
        """The whole tree's CPU averaged over the run, in cores."""
        return self.total_cpu_s / self.wall_s if self.wall_s > 0 else 0.0

    def by_name(self) -> dict[str, float]:
        """CPU seconds per process name (several processes of one name are added)."""
        out: dict[str, float] = {}
        for p in self.processes:
            out[p.name] = out.get(p.name, 0.0) + p.cpu_s
        return out

    def as_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["cores"] = self.cores
        sampled = sum(p.cpu_s for p in self.processes)
        doc["sampled_cpu_s"] = sampled
        doc["unsampled_cpu_s"] = self.total_cpu_s - sampled
        for proc_doc, p in zip(doc["processes"], self.processes, strict=True):
            proc_doc["share_of_own_lifetime"] = p.cpu_s / p.lifetime_s
            proc_doc["share_of_run"] = p.cpu_s / self.wall_s if self.wall_s > 0 else 0.0
        return doc


def measure_tree(
    argv: list[str],
    *,
    sample_s: float = SAMPLE_S,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    stdout: Any = subprocess.DEVNULL,
    timeout_s: float = 600.0,
) -> TreeCpu:
    """Run ``argv`` and account the CPU of it and every descendant until it exits.

    Raises ``subprocess.TimeoutExpired`` (after killing the command) if it runs
    longer than ``timeout_s``."""
    loadavg_start = list(os.getloadavg())
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=stdout, stderr=subprocess.STDOUT)
    seen: dict[tuple[int, int], ProcessCpu] = {}
    rusage = None
    status = 0
    while True:
        now = time.monotonic() - t0
        stats = all_stats()
        for pid in descendants([proc.pid], stats):
            if (st := stats.get(pid)) is None:
                continue
            key = (pid, st.start_ticks)
            # named again at every sample: a child seen between its fork and its exec
            # has its parent's command line (the controller was once "slipgrip")
            argv = read_cmdline(pid)
            record = seen.get(key)
            if record is None:
                record = seen[key] = ProcessCpu(process_name(argv), pid, 0.0, 0.0, 0.0, now, now)
            elif argv:
                record.name = process_name(argv)
            record.user_s, record.system_s, record.cpu_s = st.user_s, st.system_s, st.cpu_s
            record.last_seen_s = now
        pid_done, status, rusage = os.wait4(proc.pid, os.WNOHANG)
        if pid_done == proc.pid:
            break
        if now > timeout_s:
            proc.kill()
            proc.wait()
            raise subprocess.TimeoutExpired(argv, timeout_s)
        time.sleep(sample_s)
    wall_s = time.monotonic() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4 above
    assert rusage is not None
    return TreeCpu(
        argv=list(argv),
        exit_code=proc.returncode,
        wall_s=wall_s,
        total_cpu_s=rusage.ru_utime + rusage.ru_stime,
        total_user_s=rusage.ru_utime,
        total_system_s=rusage.ru_stime,
        loadavg_start=loadavg_start,
        loadavg_end=list(os.getloadavg()),
        processes=sorted(seen.values(), key=lambda p: -p.cpu_s),
    )


def format_table(run: TreeCpu) -> str:
    """The per-process table and the total, as printed by the bench."""
    lines = [
        f"{'process':<14} {'pid':>7} {'cpu s':>7} {'user s':>7} {'sys s':>7} "
        f"{'life s':>7} {'% own life':>10} {'% of run':>8}"
    ]
    for p in run.processes:
        lines.append(
            f"{p.name:<14} {p.pid:>7} {p.cpu_s:7.2f} {p.user_s:7.2f} {p.system_s:7.2f} "
            f"{p.lifetime_s:7.1f} {100 * p.cpu_s / p.lifetime_s:10.1f} "
            f"{100 * p.cpu_s / run.wall_s:8.1f}"
        )
    sampled = sum(p.cpu_s for p in run.processes)
    lines.append(
        f"total (kernel, whole tree) {run.total_cpu_s:.2f} CPU s over {run.wall_s:.1f} s wall = "
        f"{run.cores:.3f} cores averaged (target <= {TARGET_CORES}); sampled {sampled:.2f} s, "
        f"unsampled {run.total_cpu_s - sampled:.2f} s"
    )
    lines.append(
        "load average at start {:.2f} {:.2f} {:.2f}, at end {:.2f} {:.2f} {:.2f}".format(
            *run.loadavg_start, *run.loadavg_end
        )
    )
    return "\n".join(lines)


def _git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def demo_summary(summary_json: Path) -> dict[str, Any]:
    """The figures of a demo run to compare before and after: per load step the
    settling time, RMS estimation error and gross slips."""
    doc = json.loads(summary_json.read_text())
    steps = [
        {k: s.get(k) for k in ("load_n", "settling_time_s", "peak_phi", "rms_phi_error",
                               "gross_slip_events", "plateau_bias")}
        for s in doc.get("steps", [])
    ]
    return {
        "steps": steps,
        "frames": doc.get("frames"),
        "valid_estimates": doc.get("valid_estimates"),
        "rms_phi_error": doc.get("rms_phi_error"),
        "gross_slip_events": doc.get("gross_slip_events"),
    }


def run_demo(out_dir: Path) -> tuple[TreeCpu, dict[str, Any]]:
    """``slipgrip demo`` into ``out_dir``, measured; returns the account and the summary."""
    slipgrip = Path(sys.executable).with_name("slipgrip")
    argv = [str(slipgrip), "demo", "--quiet", "-o", str(out_dir / "demo.mcap")]
    with open(out_dir / "demo.out", "wb") as out:
        run = measure_tree(argv, cwd=REPO, stdout=out)
    summary_json = out_dir / "demo.summary.json"
    summary = demo_summary(summary_json) if summary_json.exists() else {}
    return run, summary


@pytest.mark.bench
def test_demo_cpu() -> None:
    with tempfile.TemporaryDirectory(prefix="slipgrip-cpu-") as tmp:
        run, summary = run_demo(Path(tmp))
        output = (Path(tmp) / "demo.out").read_text(errors="replace")
    print()
    print(format_table(run))
    print(output.strip())
    doc = {
        "commit": _git_commit(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": sys.platform},
        "target_cores": TARGET_CORES,
        "demo": run.as_dict(),
        "cpu_s_by_name": run.by_name(),
        "summary": summary,
    }
    RESULTS.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"written {RESULTS}")
