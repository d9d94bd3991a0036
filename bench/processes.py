"""Processes the benchmarks start and wait on: a zenoh router, and the services alive.

One of each for the benches that start their own processes (``test_frame_shm``,
``test_growth``, ``test_pipeline_latency``), with the tests' ``ProcessManager``, so a
bench samples the router's CPU by its pid. ``slipgrip up`` and the tests' real-time
runs start theirs through ``services.launcher.ProcessGroup``.
"""

from __future__ import annotations

import socket
import time

import zenoh

from common import keys
from tests.conftest import ProcessManager, ServiceProcess, has_subscribers, wait_until


def start_router(manager: ProcessManager, endpoint: str) -> ServiceProcess:
    """A zenoh router process (``python -m common.transport``) listening on ``endpoint``
    (``tcp/127.0.0.1:PORT``), as ``slipgrip up`` starts one; returned once it accepts
    TCP connections (asserts, with its output, if it exits first; times out after 20 s)."""
    router = manager.python("-m", "common.transport", "--listen", endpoint, "--log-level", "WARNING", name="router")
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def accepting() -> bool:
        assert router.alive, router.output()
        with socket.socket() as sock:
            return sock.connect_ex((host, int(port))) == 0

    wait_until(accepting, 20.0, 0.05, what="the router listening")
    return router


def alive_services(session: zenoh.Session, rig: str) -> set[str]:
    """The services of ``rig`` whose liveliness token answers now (one query, 1 s at most)."""
    got = set()
    for reply in session.liveliness().get(f"{keys.prefix(rig)}/{keys.ALIVE}/*", timeout=1.0):
        if reply.ok is not None:
            got.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return got


def wait_matched(pub: zenoh.Publisher, timeout_s: float = 10.0) -> None:
    """Wait until a subscriber is known to match ``pub`` (so no first message is lost),
    ``timeout_s`` at most (a publisher then goes on regardless)."""
    deadline = time.monotonic() + timeout_s
    while not has_subscribers(pub) and time.monotonic() < deadline:
        time.sleep(0.01)
