"""Fixtures of the recorder tests: zenoh sessions connected to a service process, on top
of the shared fixtures and helpers of tests/conftest.py."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import zenoh

from tests.conftest import has_subscribers, wait_until


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture
def procs(processes):
    """``procs(argv, name)``: ``python ARGV`` through the shared ``processes`` fixture,
    which fails a test that leaves one running."""

    def start(argv: list[str], name: str = "proc"):
        return processes.python(*argv, name=name)

    return start


@pytest.fixture
def session_to(open_session: Callable[..., zenoh.Session]) -> Callable[..., zenoh.Session]:
    """``session_to(port, listen_port=None)``: a session connected to tcp/127.0.0.1:port,
    from the shared ``open_session`` fixture (closed at the end)."""

    def connect(port: int, listen_port: int | None = None) -> zenoh.Session:
        listen = (endpoint(listen_port),) if listen_port is not None else ()
        return open_session(connect=(endpoint(port),), listen=listen)

    return connect


def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 20.0) -> None:
    """Wait until some subscriber matches ``publisher`` (the process under test is up)."""
    wait_until(lambda: has_subscribers(publisher), timeout_s, what="a matching subscriber")
