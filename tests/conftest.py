"""Shared fixtures: free loopback ports, zenoh sessions on 127.0.0.1, service processes.

Everything a fixture starts, it stops. A process a test leaves running fails that
test (after being killed); zenoh sessions opened through ``open_session`` are closed
at teardown. Helpers importable by tests: ``find_free_port``, ``wait_until``,
``has_subscribers``, ``loopback_config``, ``ServiceProcess``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Literal, TypeVar

import pytest
import zenoh

from common.runtime import STACK_DUMP_SIGNAL
from common.transport import free_loopback_port as find_free_port
from common.transport import zenoh_config

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable

T = TypeVar("T")


def wait_until(
    condition: Callable[[], T | Literal[False, "", 0] | None],
    timeout_s: float = 5.0,
    interval_s: float = 0.01,
    what: str = "",
) -> T:
    """Poll ``condition()`` until it returns something truthy, and return that.

    Raises AssertionError after ``timeout_s`` naming ``what`` (or the condition). The
    value returned is never the condition's None, False, "" or 0, and its type says so:
    ``wait_until(lambda: peer.last_state())`` is a MotorState, not a MotorState | None."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            name = what or getattr(condition, "__name__", repr(condition))
            raise AssertionError(f"timed out after {timeout_s} s waiting for {name}")
        time.sleep(interval_s)


def has_subscribers(publisher: zenoh.Publisher) -> bool:
    """Whether some subscriber matches ``publisher`` (so a first message is not lost)."""
    return bool(publisher.matching_status.matching)  # type: ignore[attr-defined]  # zenoh 1.x's stub says bool; the property returns a MatchingStatus


def loopback_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer"
) -> zenoh.Config:
    """A zenoh config on 127.0.0.1 with multicast scouting off (common.transport's defaults)."""
    return zenoh_config(mode=mode, connect=list(connect), listen=list(listen) or None)


@pytest.fixture(autouse=True, scope="session")
def _state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Services keep state under $XDG_STATE_HOME (the estimator's template store): the
    processes tests start keep it in a directory of the test session, not the user's."""
    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old


@pytest.fixture
def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return find_free_port()


@pytest.fixture
def open_session() -> Iterator[Callable[..., zenoh.Session]]:
    """Factory ``open_session(listen=(), connect=(), mode="peer") -> zenoh.Session`` on
    loopback; every session it opened is closed at teardown."""
    sessions: list[zenoh.Session] = []

    def factory(
        listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer"
    ) -> zenoh.Session:
        session = zenoh.open(loopback_config(listen, connect, mode))
        sessions.append(session)
        return session

    yield factory
    for session in reversed(sessions):
        session.close()


@pytest.fixture
def zenoh_router(free_port: int) -> Iterator[str]:
    """A zenoh router in this process listening on tcp/127.0.0.1:<free port>; yields the
    endpoint for ``--connect``. Closed at teardown."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    with zenoh.open(loopback_config(listen=[endpoint], mode="router")):
        yield endpoint


@pytest.fixture
def zenoh_session(zenoh_router: str, open_session: Callable[..., zenoh.Session]) -> zenoh.Session:
    """A peer session connected to ``zenoh_router``."""
    return open_session(connect=[zenoh_router])


@pytest.fixture
def rig_name() -> str:
    """A rig name unique to this test, so tests running side by side never cross-talk."""
    return f"t{uuid.uuid4().hex[:12]}"


class ServiceProcess:
    """A child process with its stdout and stderr in one log file."""

    def __init__(self, args: Sequence[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.args = list(args)
        self.log_path = log_path
        full_env = dict(os.environ)
        full_env["PYTHONPATH"] = os.pathsep.join([str(REPO), full_env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env.update(env or {})
        self._log = open(log_path, "wb")  # noqa: SIM115 -- closed in wait()/kill()
        self.popen = subprocess.Popen(
            self.args,
            cwd=REPO,
            env=full_env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # a Ctrl-C of pytest must not reach it behind our back
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        """Everything the process wrote so far."""
        return self.log_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout_s: float = 10.0) -> None:
        """Wait until ``text`` appears in the output; AssertionError on timeout or exit."""

        def seen() -> bool:
            if text in self.output():
                return True
            if not self.alive:
                raise AssertionError(f"process exited ({self.popen.returncode}) before {text!r}:\n{self.output()}")
            return False

        wait_until(seen, timeout_s, 0.02, what=f"{text!r} in the output of {self.args}")

    def wait(self, timeout_s: float) -> int:
        """Wait for the exit; its return code. Raises subprocess.TimeoutExpired."""
        code = self.popen.wait(timeout=timeout_s)
        self._log.close()
        return code

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 5.0) -> int:
        """Send ``sig`` and wait for the exit; its return code. If it does not exit in
        ``timeout_s``, ask it for its threads' stacks (a slipgrip program writes them
        to its log on SIGUSR2), kill it and raise AssertionError with its log."""
        if self.alive:
            self.popen.send_signal(sig)
        try:
            return self.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(STACK_DUMP_SIGNAL)
            with contextlib.suppress(AssertionError):  # a program without the handler just dies
                wait_until(lambda: "most recent call first" in self.output(), 1.0, 0.05, what="the stack dump")
            self.kill()
            raise AssertionError(f"{self.args} did not exit within {timeout_s} s of {sig!r}:\n{self.output()}") from None

    def kill(self) -> None:
        if self.alive:
            self.popen.kill()
        self.popen.wait(timeout=10)
        self._log.close()


class ProcessManager:
    """Starts processes for one test; see the ``processes`` fixture."""

    def __init__(self, tmp_path: Path) -> None:
        self._tmp_path = tmp_path
        self.started: list[ServiceProcess] = []

    def start(self, args: Sequence[str], name: str = "proc", env: dict[str, str] | None = None) -> ServiceProcess:
        """Start ``args`` (cwd the repository, PYTHONPATH including it)."""
        proc = ServiceProcess(args, self._tmp_path / f"{name}-{len(self.started)}.log", env)
        self.started.append(proc)
        return proc

    def python(self, *args: str, name: str = "proc", env: dict[str, str] | None = None) -> ServiceProcess:
        """Start ``python ARGS...`` with this interpreter (e.g. ``"-m", "services.camera"``)."""
        return self.start([PYTHON, *args], name=name, env=env)


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[ProcessManager]:
    """Start processes with ``processes.python("-m", "pkg.mod", ...)``. The test must stop
    them (``proc.stop()``); one still running at teardown is killed and fails the test."""
    manager = ProcessManager(tmp_path)
    yield manager
    leaked: list[str] = []
    for proc in manager.started:
        if proc.alive:
            leaked.append(f"{proc.args} (pid {proc.pid})\n{proc.output()[-2000:]}")
            proc.kill()
        else:
            proc.kill()  # reaps and closes the log file
    if leaked:
        pytest.fail("test left processes running (killed now):\n" + "\n".join(leaked))


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MiB, from /proc; None once the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def children(parent: int) -> dict[str, int]:
    """The processes ``parent`` started (a ProcessGroup, ``slipgrip up``), by name:
    router, can-<port>, or the service's module name."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if ppid != parent:
            continue
        if "can_remote" in argv:
            name = "can-" + argv[argv.index("-p") + 1] if "-p" in argv else "can"
        else:
            module = next((a for a in argv if a.startswith(("services.", "common."))), argv[0])
            name = "router" if module == "common.transport" else module.rsplit(".", 1)[-1]
        found[name] = int(entry.name)
    return found
