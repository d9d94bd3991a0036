"""Benchmark: the force service polling the simulated board over the loopback CAN bus.

Separate processes (python-can-remote server, simulated board, force service) and a
zenoh subscriber here. Prints, for the sustained run (default 60 s at 500 Hz): the
achieved rate, the jitter of the sample stamps (|interval - period|, p50/p99/max),
the missed polls, zenoh gaps, and the CPU each process used; then a short sweep of
higher rates and the highest one sustained with at most 0.1 % missed polls.

    make bench            # or: .venv/bin/python -m pytest -s -m bench bench/test_force.py
    FORCE_BENCH_SECONDS=20 FORCE_BENCH_SWEEP=1000,2000 make bench   # shorter
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from bench.proc_cpu import cpu_s
from common.canbus import LoopbackCanServer
from common.messages import Wrench, decode
from common.transport import free_loopback_port, zenoh_config
from tests.conftest import wait_until

REPO = Path(__file__).resolve().parents[1]
SECONDS = float(os.environ.get("FORCE_BENCH_SECONDS", "60"))
SWEEP_HZ = [float(v) for v in os.environ.get("FORCE_BENCH_SWEEP", "1000,1500,2000").split(",") if v]
SWEEP_SECONDS = float(os.environ.get("FORCE_BENCH_SWEEP_SECONDS", "5"))


@contextmanager
def _process(args: list[str], log_dir: Path, name: str) -> Iterator[subprocess.Popen[bytes]]:
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    with open(log_dir / f"{name}.log", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            yield proc
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


@contextmanager
def _started(log_path: Path, text: str, timeout_s: float = 30.0) -> Iterator[None]:
    """Wait until ``text`` is in the log (the process is up), then go on."""
    wait_until(
        lambda: log_path.exists() and text in log_path.read_text(errors="replace"), timeout_s, what=text
    )
    yield


@dataclass
class RunResult:
    rate_hz: float
    achieved_hz: float
    samples: int
    missed: int
    skipped_slots: int
    zenoh_gaps: int
    jitter_p50_us: float
    jitter_p99_us: float
    jitter_max_us: float
    cpu: dict[str, float]

    @property
    def missed_fraction(self) -> float:
        expected = max(1, self.samples + self.missed + self.skipped_slots)
        return (self.missed + self.skipped_slots) / expected


def _run(rate_hz: float, seconds: float, log_dir: Path) -> RunResult:
    rig = f"bench{os.getpid()}"
    port = free_loopback_port()
    # The subscriber listens and the service connects to it: the link is up before
    # the service publishes anything.
    with (
        zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])) as session,
        LoopbackCanServer() as server,
        _process(
            ["-m", "services.force.simulated", *server.args], log_dir, f"board-{rate_hz:g}"
        ) as board,
        _started(log_dir / f"board-{rate_hz:g}.log", "simulated Net CAN OEM board"),
        _process(
            [
                "-m",
                "services.force",
                *server.args,
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--rig",
                rig,
                "--rate-hz",
                str(rate_hz),
                "--tare-samples",
                "50",
                "--startup-timeout-ms",
                "2000",
                "--log-level",
                "WARNING",
            ],
            log_dir,
            f"force-{rate_hz:g}",
        ) as service,
    ):
        lock = threading.Lock()
        got: list[tuple[int, int]] = []
        recording = threading.Event()

        def on_wrench(sample: zenoh.Sample) -> None:
            if recording.is_set():
                msg = decode(sample.payload.to_bytes(), Wrench)
                with lock:
                    got.append((msg.seq, msg.stamp_ns))

        def stats() -> dict[str, Any] | None:
            for reply in session.get(f"slipgrip/{rig}/force/stats", timeout=2.0):
                if reply.ok is not None:
                    result: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
                    return result
            return None

        sub = session.declare_subscriber(f"slipgrip/{rig}/force/wrench", on_wrench)
        try:
            wait_until(lambda: (s := stats()) and s["published"] > 100, 60.0, what="the service publishing")
        except AssertionError:
            for name in (f"force-{rate_hz:g}", f"board-{rate_hz:g}"):
                print(f"--- {name} log:\n{(log_dir / f'{name}.log').read_text()[-3000:]}")
            raise
        pids = {"can server": server.pid, "board": board.pid, "force": service.pid}
        cpu0 = {k: cpu_s(p) for k, p in pids.items() if p is not None}
        before = stats()
        t0 = time.monotonic()
        recording.set()
        time.sleep(seconds)  # the measurement window itself, not a wait for a peer
        recording.clear()
        elapsed = time.monotonic() - t0
        after = stats()
        cpu1 = {k: cpu_s(p) for k, p in pids.items() if p is not None}
        sub.undeclare()
    assert before is not None and after is not None
    with lock:
        seqs = np.array([s for s, _ in got])
        stamps = np.array([t for _, t in got], dtype=np.int64)
    period_ns = 1e9 / rate_hz
    intervals = np.diff(stamps)
    jitter_us = np.abs(intervals - period_ns) / 1e3
    return RunResult(
        rate_hz=rate_hz,
        achieved_hz=(len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9),
        samples=len(stamps),
        missed=after["missed"] - before["missed"],
        skipped_slots=after["skipped_slots"] - before["skipped_slots"],
        zenoh_gaps=int(np.sum(np.diff(seqs) - 1)),
        jitter_p50_us=float(np.percentile(jitter_us, 50)),
        jitter_p99_us=float(np.percentile(jitter_us, 99)),
        jitter_max_us=float(jitter_us.max()),
        cpu={k: 100.0 * (cpu1[k] - cpu0[k]) / elapsed for k in cpu1},
    )


def _print(result: RunResult, seconds: float) -> None:
    cpu = ", ".join(f"{k} {v:.0f} %" for k, v in result.cpu.items())
    print(
        f"  {result.rate_hz:g} Hz for {seconds:g} s: achieved {result.achieved_hz:.1f} Hz, "
        f"{result.samples} samples, missed polls {result.missed} + skipped slots "
        f"{result.skipped_slots} ({100 * result.missed_fraction:.3f} %), zenoh gaps "
        f"{result.zenoh_gaps}; jitter |dt - period| p50 {result.jitter_p50_us:.0f} us, "
        f"p99 {result.jitter_p99_us:.0f} us, max {result.jitter_max_us:.0f} us; CPU of a core: {cpu}"
    )


@pytest.mark.bench
def test_force_rate_and_jitter() -> None:
    print(f"\nforce benchmark (load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores):")
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(tmp)
        sustained = _run(500.0, SECONDS, log_dir)
        _print(sustained, SECONDS)
        highest = sustained.achieved_hz if sustained.missed_fraction <= 0.001 else 0.0
        for rate in SWEEP_HZ:
            result = _run(rate, SWEEP_SECONDS, log_dir)
            _print(result, SWEEP_SECONDS)
            if result.missed_fraction <= 0.001 and result.achieved_hz > 0.98 * rate:
                highest = max(highest, result.achieved_hz)
        print(f"  highest rate sustained with <= 0.1 % missed polls: {highest:.0f} Hz")
    assert sustained.samples > 0
