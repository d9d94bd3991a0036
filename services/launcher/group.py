"""``ProcessGroup``: a zenoh router, services and loopback CAN buses as child processes.

``ProcessGroup`` starts a zenoh router on a free loopback port, the services as
``python -m MODULE ... --rig RIG --connect ROUTER`` child processes (each with its
output in ``<log_dir>/<name>.log``), and loopback CAN buses (``LoopbackCanServer``);
it waits for their liveliness tokens and stops everything, in reverse start order,
when it is closed::

    with ProcessGroup(rig="rig0") as group:
        group.start_router()
        can = group.can_server("can0")
        group.start("force-board", "services.force.simulated", can.args, zenoh=False)
        group.start("force", "services.force", can.args)
        group.wait_alive(["force"], timeout_s=20)
        ...  # group.session: a zenoh session connected to the router
    # every process is stopped here, also after an exception

``group.restart(name)`` starts an exited process again with the same command (its
output appended to the same log); ``services.supervision.Supervisor`` decides when.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import keys
from common.canbus import LoopbackCanServer
from common.children import die_with_parent
from common.errors import SlipgripError
from common.process import STACK_DUMP_SIGNAL
from common.standby import GO as STANDBY_GO
from common.transport import free_loopback_port, zenoh_config

log = logging.getLogger(__name__)

#: the directory that holds the ``services`` and ``common`` packages (the source tree,
#: or site-packages of an installed wheel): on the PYTHONPATH of every child
REPO = Path(__file__).resolve().parents[2]
ROUTER = "router"
LOG_TAIL_BYTES = 2000
ROUTER_START_TIMEOUT_S = 15.0
ROUTER_ATTEMPTS = 3
POLL_S = 0.05  # poll interval of the conditions waited on (never a wait for the other side)
STACK_DUMP_WAIT_S = 0.5  # for a process that does not stop to write its stacks, before SIGTERM


class ServiceStartError(SlipgripError, RuntimeError):
    """A process of a ProcessGroup did not come up: it exited, or its liveliness
    token did not appear in time. The message names the services and carries the
    tail of their logs."""


#: the niceness ``slipgrip up`` and the real-time runner give the rig's processes, all
#: of them: the control chain's deadlines (the motor's command timeout, the drive's
#: feedback, the force service's poll replies) and the recorder's intake are kept ahead
#: of whatever else the machine runs. Without it, in the soak at a load average of
#: 12-14 from other work on 2 cores, the force service missed its poll replies and the
#: motor its commands; with the recorder left at 0, zenoh dropped messages on their
#: way to it (docs/faults.md, "Priority")
RIG_NICE = -10
#: what a standby runs (``ProcessGroup.start_standby``)
STANDBY_MODULE = "common.standby"
#: how long a standby is given to go at each step of its stop (the end of its stdin,
#: SIGTERM, SIGKILL)
STANDBY_STOP_S = 1.0


@dataclass
class _Entry:
    name: str
    proc: subprocess.Popen[bytes] | None = None
    can: LoopbackCanServer | None = None
    log_path: Path | None = None
    #: how to start the process again (``ProcessGroup.restart``)
    module: str = ""
    argv: tuple[str, ...] = ()
    env: dict[str, str] | None = None
    #: its niceness (``ProcessGroup``'s ``nice``)
    nice: int = 0
    #: a process waiting, its imports done, to take over a restart (``start_standby``)
    standby: subprocess.Popen[bytes] | None = None


def _child_setup(nice: int) -> Callable[[], None] | None:
    """The ``preexec_fn`` of a child: SIGTERM when the launcher dies, and niceness
    ``nice`` (absolute) before it runs, so every thread it starts has it. Without the
    right to raise a priority (CAP_SYS_NICE, RLIMIT_NICE) the child keeps the
    launcher's; ``ProcessGroup`` reads it back and says so."""
    die = die_with_parent()
    if nice == 0:
        return die

    def setup() -> None:
        if die is not None:
            die()
        with contextlib.suppress(OSError):  # refused: the parent reads it back and logs
            os.setpriority(os.PRIO_PROCESS, 0, nice)

    return setup


def _accepts_tcp(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def _listens_on(pid: int, port: int) -> bool:
    """Whether process ``pid`` itself holds a socket listening on 127.0.0.1:``port``
    (so a stranger that took the port in the meantime does not count). Reads
    /proc/net/tcp and /proc/PID/fd; where /proc is missing, whether the port accepts."""
    try:
        table = Path("/proc/net/tcp").read_text().splitlines()[1:]
    except OSError:
        return _accepts_tcp(port)
    inodes = set()
    for row in table:
        fields = row.split()
        local, state, inode = fields[1], fields[3], fields[9]
        if state == "0A" and local == f"0100007F:{port:04X}":  # LISTEN on 127.0.0.1
            inodes.add(f"socket:[{inode}]")
    if not inodes:
        return False
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/{pid}/fd/{fd}") in inodes:
                return True
    return False


def log_tail(path: Path | None, n_bytes: int = LOG_TAIL_BYTES) -> str:
    """The last ``n_bytes`` of a log file as text ("" if there is none)."""
    if path is None:
        return ""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - n_bytes))
            return f.read().decode(errors="replace").strip()
    except OSError:
        return ""


class ProcessGroup:
    """A zenoh router, services and loopback CAN buses as child processes of one rig.

    ``rig``: the rig name given to every service (``--rig``). ``log_dir``: where
    ``<name>.log`` files go (created if missing); ``None``: a temporary directory,
    removed when the group is closed. ``credentials``: a file of ``common.access``;
    with it the router and every zenoh process authenticate (``--credentials``; a
    service as its name, see ``start``) and enforce the access-control lists, and
    the group's own session is the ``operator``; without it (the default) nothing
    is authenticated. Use it as a context manager; leaving the ``with`` (normally
    or by an exception) calls ``stop_all()``. Not thread-safe: use one group from
    one thread.
    """

    def __init__(
        self, rig: str = keys.DEFAULT_RIG, log_dir: Path | None = None, credentials: Path | None = None,
        nice: int = 0,
    ) -> None:
        keys.prefix(rig)  # raises ValueError on a bad rig name
        if not -20 <= nice <= 19:
            raise ValueError(f"nice {nice}: must be in -20..19")
        self.rig = rig
        self.nice = nice
        self._nice_refused = False
        self.credentials = credentials
        self._own_log_dir = log_dir is None
        self.log_dir = Path(tempfile.mkdtemp(prefix="slipgrip-")) if log_dir is None else Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._entries: list[_Entry] = []
        self._router: str | None = None
        self._session: zenoh.Session | None = None
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._liveliness_sub: object | None = None
        self._announced: set[str] = set()
        self._closed = False

    # -- context manager

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self, timeout_s: float = 5.0) -> dict[str, int | None]:
        """``stop_all(timeout_s)``, then remove the temporary log directory (if the group
        made it). Idempotent; returns the exit codes of ``stop_all``."""
        codes = self.stop_all(timeout_s)
        if self._own_log_dir and not self._closed:
            shutil.rmtree(self.log_dir, ignore_errors=True)
        self._closed = True
        return codes

    # -- what the group runs

    @property
    def router(self) -> str | None:
        """The router endpoint ``tcp/127.0.0.1:PORT``, once ``start_router()`` ran."""
        return self._router

    @property
    def names(self) -> list[str]:
        """The names of everything started, in start order (router and CAN buses included)."""
        return [e.name for e in self._entries]

    def process(self, name: str) -> subprocess.Popen[bytes]:
        """The Popen of process ``name``. Raises KeyError if there is none."""
        proc = self._entry(name).proc
        if proc is None:
            raise KeyError(f"{name!r} is a CAN bus, not a process")
        return proc

    def log_path(self, name: str) -> Path:
        """The log file of process ``name``. Raises KeyError."""
        path = self._entry(name).log_path
        if path is None:
            raise KeyError(f"{name!r} has no log file")
        return path

    def _entry(self, name: str) -> _Entry:
        for entry in self._entries:
            if entry.name == name:
                return entry
        raise KeyError(f"nothing named {name!r} in this group; started: {', '.join(self.names) or 'none'}")

    def _check_new(self, name: str) -> None:
        if self._closed:
            raise RuntimeError("this ProcessGroup is closed")
        if not name or "/" in name or name in self.names:
            raise ValueError(f"name {name!r}: must be non-empty, without '/', and not used yet")

    # -- starting

    def start_router(self) -> str:
        """Start ``python -m common.transport`` on a free loopback port and wait until it
        accepts TCP connections; returns its endpoint ``tcp/127.0.0.1:PORT``.

        Tries ``ROUTER_ATTEMPTS`` fresh ports (another program may take the port
        between choosing and binding it). Raises ServiceStartError with the log tail
        if it exits or does not listen within ``ROUTER_START_TIMEOUT_S`` s;
        RuntimeError if a router runs already."""
        if self._router is not None:
            raise RuntimeError(f"the router runs already on {self._router}")
        errors: list[str] = []
        for _ in range(ROUTER_ATTEMPTS):
            port = free_loopback_port()
            endpoint = f"tcp/127.0.0.1:{port}"
            proc = self._spawn(ROUTER, "common.transport", ["--listen", endpoint, *self._credential_args()])
            deadline = time.monotonic() + ROUTER_START_TIMEOUT_S
            while (
                proc.poll() is None
                and time.monotonic() < deadline
                and not _listens_on(proc.pid, port)
            ):
                time.sleep(POLL_S)
            if proc.poll() is None and _listens_on(proc.pid, port) and _accepts_tcp(port):
                self._router = endpoint
                log.info("zenoh router on %s (pid %s)", endpoint, proc.pid)
                return endpoint
            entry = self._entries.pop()  # the failed router: gone, its name free again
            self._stop_entry(entry, 2.0)
            errors.append(f"{endpoint}: {self._describe(entry)}")
        raise ServiceStartError("the zenoh router did not start:\n" + "\n".join(errors))

    def start(
        self,
        name: str,
        module: str,
        args: Iterable[str] = (),
        *,
        zenoh: bool = True,
        env: dict[str, str] | None = None,
        identity: str | None = None,
    ) -> subprocess.Popen[bytes]:
        """Run ``sys.executable -m MODULE *ARGS --rig RIG --connect ROUTER`` with its
        stdout and stderr in ``log_dir/NAME.log``; returns the Popen at once. It runs
        at the group's ``nice`` (the recorder too: zenoh drops what a starved
        subscriber does not take in time).

        ``zenoh=False`` leaves out ``--rig``/``--connect`` (for programs without
        zenoh, such as the CAN device simulators). The router is started first if it
        is not running yet. ``env`` adds environment variables. With the group's
        ``credentials`` the program also gets ``--credentials FILE --zenoh-user
        IDENTITY`` (default: ``name``). Raises ValueError on a name already used;
        whether the program comes up is ``wait_alive``'s job."""
        self._check_new(name)
        argv = list(args)
        if zenoh:
            router = self._router or self.start_router()
            argv += ["--rig", self.rig, "--connect", router]
            if self.credentials is not None:
                argv += [*self._credential_args(), "--zenoh-user", identity or name]
        proc = self._spawn(name, module, argv, env, nice=self.nice)
        log.info("started %s: %s (pid %s)", name, " ".join([module, *argv]), proc.pid)
        return proc

    def _credential_args(self) -> list[str]:
        return [] if self.credentials is None else ["--credentials", str(self.credentials)]

    def _spawn(
        self, name: str, module: str, argv: list[str], env: dict[str, str] | None = None,
        nice: int | None = None,
    ) -> subprocess.Popen[bytes]:
        self._check_new(name)
        entry = _Entry(name, log_path=self.log_dir / f"{name}.log", module=module, argv=tuple(argv), env=env,
                       nice=self.nice if nice is None else nice)
        entry.proc = self._popen(entry, "wb")
        self._entries.append(entry)
        self._check_nice(entry)
        return entry.proc

    def _check_nice(self, entry: _Entry) -> None:
        """Log once per group when a child could not get its niceness."""
        if entry.nice == 0 or entry.proc is None or self._nice_refused:
            return
        try:
            got = os.getpriority(os.PRIO_PROCESS, entry.proc.pid)
        except OSError:
            return  # gone already: its exit is reported elsewhere
        if got != entry.nice:
            self._nice_refused = True
            log.warning("%s runs at niceness %d, not %d: raising a priority needs CAP_SYS_NICE "
                        "or RLIMIT_NICE (ulimit -e); on a loaded machine its watchdogs may trip "
                        "(docs/faults.md, \"Priority\"); --nice 0 silences this", entry.name, got, entry.nice)

    @staticmethod
    def _popen(entry: _Entry, mode: str, standby: bool = False) -> subprocess.Popen[bytes]:
        """Start ``entry``'s command, or with ``standby`` a ``common.standby`` of it (its
        stdin a pipe: the launcher's line ``go`` makes it the service)."""
        assert entry.log_path is not None
        full_env = dict(os.environ)
        full_env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO), full_env.get("PYTHONPATH", "")) if p
        )
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env.update(entry.env or {})
        run = [STANDBY_MODULE, entry.module] if standby else [entry.module]
        with open(entry.log_path, mode) as log_file:
            return subprocess.Popen(
                [sys.executable, "-m", *run, *entry.argv],
                stdin=subprocess.PIPE if standby else subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                env=full_env,
                # Its own session: a Ctrl-C at the terminal reaches the launcher only,
                # which stops the services in order.
                start_new_session=True,
                preexec_fn=_child_setup(entry.nice),  # SIGTERM if the launcher dies, even by SIGKILL
            )

    def returncode(self, name: str) -> int | None:
        """The exit code of process ``name`` if it has exited, else None. Raises KeyError."""
        return self.process(name).poll()

    def restart(self, name: str, note: str = "") -> int:
        """Start process ``name`` again with the same command, its output appended to
        its log after a line ``--- restarted by slipgrip up: NOTE ---``; returns the
        new pid. Its liveliness is not waited for. Raises KeyError for an unknown
        name, RuntimeError if it is still running or the group is closed."""
        if self._closed:
            raise RuntimeError("this ProcessGroup is closed")
        entry = self._entry(name)
        if entry.proc is None or entry.log_path is None:
            raise KeyError(f"{name!r} is a CAN bus, not a process")
        if entry.proc.poll() is None:
            raise RuntimeError(f"{name} (pid {entry.proc.pid}) is still running")
        standby, entry.standby = entry.standby, None
        how = "its standby" if standby is not None else ""
        with open(entry.log_path, "ab") as log_file:
            log_file.write(f"\n--- restarted by slipgrip up: {note or 'restart'}"
                           f"{', ' + how if how else ''} ---\n".encode())
        with self._alive_lock:
            self._alive.discard(name)  # until its new token is seen
        entry.proc = self._wake(entry, standby) if standby is not None else None
        if entry.proc is None:
            entry.proc = self._popen(entry, "ab")
            how = ""
        log.info("restarted %s (pid %s%s): %s", name, entry.proc.pid, f", {how}" if how else "", note)
        return entry.proc.pid

    def start_standby(self, name: str) -> int | None:
        """Start a standby of process ``name``: ``common.standby`` with its command, which
        does the imports now and waits; the next ``restart(name)`` wakes it instead of
        starting a new interpreter (a restart's start-up without its imports: the
        estimator's is most of its 1.2-1.6 s of CPU). Its output goes to the process's
        log. Returns its pid, or None if ``name`` has a live standby already or is not
        running. One standby per process; ``stop_all`` stops it. Raises KeyError for
        an unknown name, RuntimeError if the group is closed."""
        if self._closed:
            raise RuntimeError("this ProcessGroup is closed")
        entry = self._entry(name)
        if entry.proc is None or entry.log_path is None:
            raise KeyError(f"{name!r} is a CAN bus, not a process")
        if entry.proc.poll() is not None:
            return None
        if entry.standby is not None:
            if entry.standby.poll() is None:
                return None
            log.warning("the standby of %s (pid %s) had exited with code %s; starting another",
                        name, entry.standby.pid, entry.standby.returncode)
        entry.standby = self._popen(entry, "ab", standby=True)
        log.info("standby of %s started (pid %s)", name, entry.standby.pid)
        return entry.standby.pid

    def standby(self, name: str) -> subprocess.Popen[bytes] | None:
        """The standby of process ``name`` (running or not), None if it has none."""
        return self._entry(name).standby

    @staticmethod
    def _wake(entry: _Entry, standby: subprocess.Popen[bytes]) -> subprocess.Popen[bytes] | None:
        """Tell ``standby`` to become ``entry``'s service; None if it cannot be (it had
        exited: the caller starts the process afresh)."""
        assert standby.stdin is not None
        if standby.poll() is None:
            try:
                standby.stdin.write(STANDBY_GO + b"\n")
                standby.stdin.close()
                return standby
            except OSError:  # it exited just now
                pass
        log.warning("the standby of %s (pid %s) had exited with code %s: started afresh",
                    entry.name, standby.pid, standby.wait())
        return None

    def can_server(self, name: str) -> LoopbackCanServer:
        """Start a loopback CAN bus (python-can-remote server on 127.0.0.1) named
        ``name``; it is stopped with the group, after the processes started after it.
        ``server.args`` are the flags a CAN program takes to join it. Raises
        DeviceError if it does not start."""
        self._check_new(name)
        server = LoopbackCanServer().start()  # in a session of its own: Ctrl-C spares it
        self._entries.append(_Entry(name, can=server))
        log.info("loopback CAN bus %s on %s", name, server.channel)
        return server

    # -- zenoh

    @property
    def session(self) -> zenoh.Session:
        """The group's zenoh session (peer, multicast off, connected to the router),
        opened on first use; closed by ``stop_all``. Starts the router if needed."""
        if self._session is None:
            if self._closed:
                raise RuntimeError("this ProcessGroup is closed")
            router = self._router or self.start_router()
            session = zenoh.open(zenoh_config(mode="peer", connect=[router], credentials=self.credentials))
            try:
                self._liveliness_sub = session.liveliness().declare_subscriber(
                    f"{keys.prefix(self.rig)}/{keys.ALIVE}/*",
                    self._on_token,
                    history=True,
                )
            except Exception:
                session.close()
                raise
            self._session = session
        return self._session

    def _on_token(self, sample: zenoh.Sample) -> None:
        # A zenoh callback: only book-keeping, never blocks.
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)

    def alive(self) -> set[str]:
        """The services of this rig whose liveliness token is seen now."""
        _ = self.session
        with self._alive_lock:
            return set(self._alive)

    def exited(self) -> dict[str, int]:
        """``{name: exit code}`` of the processes that have exited (by themselves or
        stopped), in start order."""
        return {
            e.name: code
            for e in self._entries
            if e.proc is not None and (code := e.proc.poll()) is not None
        }

    def wait_alive(
        self,
        names: Iterable[str],
        timeout_s: float = 20.0,
        *,
        on_alive: Callable[[str], None] | None = None,
    ) -> None:
        """Wait until every service in ``names`` has declared its liveliness token
        ``slipgrip/<rig>/alive/<name>``; ``on_alive(name)`` is called (on this thread)
        once for each as it is first seen by a call of this group.

        Raises ServiceStartError at once when one of this group's processes has
        exited (naming it, its exit code and its log tail; a process whose name is
        in ``names`` or any other process of the group), or after ``timeout_s`` s
        naming the services still missing with the tails of their logs."""
        wanted = list(dict.fromkeys(names))
        deadline = time.monotonic() + timeout_s
        while True:
            alive = self.alive()
            for n in wanted:
                if n in alive and n not in self._announced:
                    self._announced.add(n)
                    if on_alive is not None:
                        on_alive(n)
            missing = [n for n in wanted if n not in alive]
            exited = [e for e in self._entries if e.proc is not None and e.proc.poll() is not None]
            if exited:
                text = "\n".join(self._describe(e) for e in exited)
                still = f" (still not alive: {', '.join(missing)})" if missing else ""
                raise ServiceStartError(f"exited during start-up{still}:\n{text}")
            if not missing:
                return
            if time.monotonic() > deadline:
                parts = []
                for n in missing:
                    try:
                        parts.append(self._describe(self._entry(n)))
                    except KeyError:
                        parts.append(f"{n}: not started by this group")
                raise ServiceStartError(
                    f"not alive after {timeout_s} s: {', '.join(missing)} "
                    f"(no token on {keys.alive_key(self.rig, '<name>')}):\n" + "\n".join(parts)
                )
            time.sleep(POLL_S)

    def wait_log(self, name: str, text: str, timeout_s: float = 20.0) -> None:
        """Wait until ``text`` appears in the log of process ``name`` (the readiness of a
        program without a liveliness token, e.g. a CAN device simulator logging that
        its bus is open). Raises ServiceStartError with the log tail if the process
        exits first or after ``timeout_s`` s; KeyError for an unknown name."""
        entry = self._entry(name)
        if entry.proc is None or entry.log_path is None:
            raise KeyError(f"{name!r} is a CAN bus, not a process")
        deadline = time.monotonic() + timeout_s
        while True:
            if text in entry.log_path.read_text(errors="replace"):
                return
            if entry.proc.poll() is not None:
                raise ServiceStartError(
                    f"exited before logging {text!r}:\n{self._describe(entry)}"
                )
            if time.monotonic() > deadline:
                raise ServiceStartError(
                    f"{name} did not log {text!r} within {timeout_s} s:\n{self._describe(entry)}"
                )
            time.sleep(POLL_S)

    def _describe(self, entry: _Entry) -> str:
        if entry.proc is None:
            return f"{entry.name}: CAN bus"
        code = entry.proc.poll()
        state = "running" if code is None else f"exited with code {code}"
        tail = log_tail(entry.log_path)
        return f"--- {entry.name} ({state}; log {entry.log_path}):\n{tail or '(empty log)'}"

    # -- stopping

    def stop_all(self, timeout_s: float = 5.0) -> dict[str, int | None]:
        """Stop everything, in reverse start order: each process gets SIGINT and
        ``timeout_s`` s to exit, then SIGUSR2 (a slipgrip program writes its threads'
        stacks to its log) and SIGTERM and ``timeout_s`` s, then SIGKILL (each
        escalation logged); a CAN bus is stopped when its turn comes. Closes the
        session first. Returns ``{name: exit code}`` of the processes (negative: the
        signal that ended it; None only if it could not be reaped). Idempotent."""
        self._close_session()
        codes: dict[str, int | None] = {}
        for entry in reversed(self._entries):
            try:
                self._stop_standby(entry)
                if entry.proc is not None:
                    codes[entry.name] = self._stop_entry(entry, timeout_s)
                elif entry.can is not None:
                    entry.can.stop()
            except Exception:  # keep going: nothing may stay behind
                log.exception("stopping %s failed", entry.name)
        return dict(reversed(list(codes.items())))

    def _close_session(self) -> None:
        session, self._session = self._session, None
        self._liveliness_sub = None
        if session is not None:
            try:
                session.close()
            except Exception:
                log.exception("closing the zenoh session failed")

    @staticmethod
    def _stop_standby(entry: _Entry) -> None:
        """A standby has nothing to clean up: the end of its stdin lets it go (it exits
        0 once its imports are done), SIGTERM ends it during them."""
        standby, entry.standby = entry.standby, None
        if standby is None:
            return
        with contextlib.suppress(OSError):
            assert standby.stdin is not None
            standby.stdin.close()
        for stop in (None, standby.terminate, standby.kill):
            if stop is not None:
                with contextlib.suppress(ProcessLookupError):
                    stop()
            with contextlib.suppress(subprocess.TimeoutExpired):
                standby.wait(timeout=STANDBY_STOP_S)
                return
        log.error("the standby of %s (pid %s) could not be reaped", entry.name, standby.pid)

    @staticmethod
    def _stop_entry(entry: _Entry, timeout_s: float) -> int | None:
        proc = entry.proc
        assert proc is not None
        if proc.poll() is not None:
            return proc.returncode
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if sig == signal.SIGTERM:  # it did not stop: where is it stuck?
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(STACK_DUMP_SIGNAL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=STACK_DUMP_WAIT_S)  # a SIGTERM would cut the dump short
                log.warning("%s (pid %s) still running %s s after SIGINT: its threads' stacks are "
                            "in %s; sending SIGTERM", entry.name, proc.pid, timeout_s, entry.log_path)
            elif sig == signal.SIGKILL:
                log.warning("%s (pid %s) still running %s s after SIGTERM: SIGKILL",
                            entry.name, proc.pid, timeout_s)
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(sig)
            try:
                code = proc.wait(timeout=timeout_s if sig != signal.SIGKILL else 10.0)
            except subprocess.TimeoutExpired:
                continue
            log.info("%s stopped (exit %s)", entry.name, code)
            return code
        log.error("%s (pid %s) could not be reaped after SIGKILL", entry.name, proc.pid)
        return None
