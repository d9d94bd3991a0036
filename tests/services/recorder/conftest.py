"""Fixtures of the recorder tests: free loopback ports, a zenoh session connected to
a service process, service processes that are always stopped."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

REPO = Path(__file__).resolve().parents[3]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_conf(listen_port: int | None = None, connect_port: int | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen_port is not None:
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen_port}"]))
    else:
        conf.insert_json5("listen/endpoints", "[]")
    if connect_port is not None:
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect_port}"]))
    return conf


def wait_for(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    """Poll ``cond`` until true; fail the test with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


class Proc:
    """A service process started by a test; ``stop()`` ends it (and is always called)."""

    def __init__(self, argv: list[str], log_path: Path) -> None:
        self.argv = argv
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 -- closed in stop()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.popen = subprocess.Popen(
            [sys.executable, *argv], cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT,
            env=env,
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def signal(self, signum: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signum)

    def wait(self, timeout_s: float) -> int:
        return self.popen.wait(timeout=timeout_s)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=10)
        self._log.close()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Callable[..., Proc]]:
    """Start processes with ``procs(argv)``; every one is stopped at the end."""
    started: list[Proc] = []

    def start(argv: list[str], name: str = "proc") -> Proc:
        proc = Proc(argv, tmp_path / f"{name}-{len(started)}.log")
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.stop()


@pytest.fixture
def session_to() -> Iterator[Callable[[int], zenoh.Session]]:
    """``session_to(port)``: a zenoh session connected to tcp/127.0.0.1:port, closed at the end."""
    sessions: list[zenoh.Session] = []

    def open_session(port: int, listen_port: int | None = None) -> zenoh.Session:
        s = zenoh.open(zenoh_conf(listen_port=listen_port, connect_port=port))
        sessions.append(s)
        return s

    yield open_session
    for s in sessions:
        with contextlib.suppress(Exception):
            s.close()


def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 20.0) -> None:
    """Wait until some subscriber matches ``publisher`` (the process under test is up)."""
    wait_for(lambda: publisher.matching_status.matching, timeout_s, "a matching subscriber")
