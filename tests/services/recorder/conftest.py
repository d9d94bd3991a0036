"""Fixtures of the recorder tests: free loopback ports, zenoh sessions connected to a
service process; processes come from the shared ``processes`` fixture (tests/conftest.py)."""

from __future__ import annotations

import contextlib
import json
import socket
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh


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


@pytest.fixture
def procs(processes):
    """``procs(argv, name)``: ``python ARGV`` through the shared ``processes`` fixture,
    which fails a test that leaves one running."""

    def start(argv: list[str], name: str = "proc"):
        return processes.python(*argv, name=name)

    return start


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
