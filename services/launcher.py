"""Running slipgrip services as local processes: ``ProcessGroup`` and ``slipgrip up``.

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

``slipgrip up`` (``main``) runs the services of compose.yaml through a ProcessGroup
until SIGINT/SIGTERM, and applies each one's compose ``restart:`` policy once all
are up (``services.supervision``: back-off, limit, a line for every restart).
"""

from __future__ import annotations

import argparse
import contextlib
import json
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
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from types import FrameType, TracebackType

import yaml
import zenoh

from common import keys
from common.access import default_credentials_path, ensure_credentials
from common.canbus import LoopbackCanServer
from common.children import StopRequest, die_with_parent
from common.errors import ConfigError, SlipgripError
from common.messages import SimTruth, decode
from common.runtime import STACK_DUMP_SIGNAL, enable_stack_dumps, query
from common.transport import free_loopback_port, zenoh_config
from services.supervision import RestartPolicy, RestartPolicyError, Supervisor

log = logging.getLogger(__name__)

#: the directory that holds the ``services`` and ``common`` packages (the source tree,
#: or site-packages of an installed wheel): on the PYTHONPATH of every child
REPO = Path(__file__).resolve().parents[1]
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
        self, rig: str = keys.DEFAULT_RIG, log_dir: Path | None = None, credentials: Path | None = None
    ) -> None:
        keys.prefix(rig)  # raises ValueError on a bad rig name
        self.rig = rig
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

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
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
        stdout and stderr in ``log_dir/NAME.log``; returns the Popen at once.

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
        proc = self._spawn(name, module, argv, env)
        log.info("started %s: %s (pid %s)", name, " ".join([module, *argv]), proc.pid)
        return proc

    def _credential_args(self) -> list[str]:
        return [] if self.credentials is None else ["--credentials", str(self.credentials)]

    def _spawn(
        self, name: str, module: str, argv: list[str], env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        self._check_new(name)
        entry = _Entry(name, log_path=self.log_dir / f"{name}.log", module=module, argv=tuple(argv), env=env)
        entry.proc = self._popen(entry, "wb")
        self._entries.append(entry)
        return entry.proc

    @staticmethod
    def _popen(entry: _Entry, mode: str) -> subprocess.Popen[bytes]:
        assert entry.log_path is not None
        full_env = dict(os.environ)
        full_env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO), full_env.get("PYTHONPATH", "")) if p
        )
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env.update(entry.env or {})
        with open(entry.log_path, mode) as log_file:
            return subprocess.Popen(
                [sys.executable, "-m", entry.module, *entry.argv],
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                env=full_env,
                # Its own session: a Ctrl-C at the terminal reaches the launcher only,
                # which stops the services in order.
                start_new_session=True,
                preexec_fn=die_with_parent(),  # SIGTERM if the launcher dies, even by SIGKILL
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
        with open(entry.log_path, "ab") as log_file:
            log_file.write(f"\n--- restarted by slipgrip up: {note or 'restart'} ---\n".encode())
        entry.proc = self._popen(entry, "ab")
        with self._alive_lock:
            self._alive.discard(name)  # until its new token is seen
        log.info("restarted %s (pid %s): %s", name, entry.proc.pid, note)
        return entry.proc.pid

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


# ---------------------------------------------------------------------------- compose.yaml

#: the compose file that ships with the package (package data of ``services``); the
#: repository's top-level compose.yaml is a symlink to it, for docker-compose
DEFAULT_COMPOSE: Traversable = resources.files("services") / "compose.yaml"
PROFILES = ("sim", "real")
ROLES = ("router", "can-bus", "service")


class ComposeError(SlipgripError, ValueError):
    """compose.yaml cannot be read or uses what ``slipgrip up`` does not understand;
    the message names the file, the line or service, and what was expected."""


def _interpolate(value: object, env: dict[str, str], where: str) -> object:
    """Compose's variable substitution: ``$$``, ``$VAR``, ``${VAR}``, ``${VAR:-default}``,
    ``${VAR-default}``, in every string value (not in keys)."""
    if isinstance(value, dict):
        return {k: _interpolate(v, env, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_interpolate(v, env, where) for v in value]
    if not isinstance(value, str) or "$" not in value:
        return value
    out, i = [], 0
    while i < len(value):
        ch = value[i]
        if ch != "$":
            out.append(ch)
            i += 1
            continue
        nxt = value[i + 1 : i + 2]
        if nxt == "$":
            out.append("$")
            i += 2
        elif nxt == "{":
            end = value.find("}", i)
            if end < 0:
                raise ComposeError(f"{where}: unterminated ${{...}} in {value!r}")
            expr = value[i + 2 : end]
            for sep in (":-", "-"):
                name, found, default = expr.partition(sep)
                if found:
                    got = env.get(name)
                    use_default = got is None or (sep == ":-" and got == "")
                    out.append(default if use_default else str(got))
                    break
            else:
                out.append(env.get(expr, ""))
            i = end + 1
        else:
            j = i + 1
            while j < len(value) and (value[j].isalnum() or value[j] == "_"):
                j += 1
            out.append(env.get(value[i + 1 : j], "") if j > i + 1 else "$")
            i = max(j, i + 1)
    return "".join(out)


def load_compose(
    path: Path | Traversable = DEFAULT_COMPOSE, env: dict[str, str] | None = None
) -> dict[str, object]:
    """compose.yaml (PyYAML's ``safe_load``) as a dict, with ``${VAR:-default}``
    substituted from ``env`` (default os.environ). Raises ComposeError."""
    try:
        text = path.read_text()
    except OSError as err:
        raise ComposeError(f"cannot read {path}: {err}") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ComposeError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(data, dict) or not isinstance(data.get("services"), dict):
        raise ComposeError(f"{path}: expected a top-level 'services:' mapping")
    out = _interpolate(data, dict(os.environ) if env is None else env, str(path))
    assert isinstance(out, dict)
    return out


@dataclass(frozen=True)
class ComposeService:
    """One service of compose.yaml as ``slipgrip up`` runs it.

    ``key``: its compose name (``force-sim``); ``name``: the process and liveliness
    name (label ``slipgrip.name``, else ``key``); ``module`` and ``args``: the
    command after ``python -m`` (``--rig``/``--connect`` removed: the group gives its
    own); ``can_channel``: the channel a ``can-bus`` serves in compose; ``restart``:
    its ``restart:`` (applied to the router and services; a can-bus is a server
    inside ``slipgrip up``, not a process)."""

    key: str
    name: str
    role: str
    module: str
    args: tuple[str, ...]
    profiles: tuple[str, ...]
    depends_on: tuple[str, ...]
    can_channel: str | None = None
    restart: RestartPolicy = RestartPolicy()

    def enabled(self, profile: str) -> bool:
        """Whether ``docker-compose --profile PROFILE up`` would start it."""
        return not self.profiles or profile in self.profiles


def _str_list(value: object, where: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return tuple(value)
    if isinstance(value, dict):  # depends_on in its long form
        return tuple(str(k) for k in value)
    raise ComposeError(f"{where}: expected a list of names, got {value!r}")


def _strip_flags(argv: list[str], flags: tuple[str, ...]) -> list[str]:
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg in flags:
            skip = True
        elif not any(arg.startswith(f + "=") for f in flags):
            out.append(arg)
    return out


def compose_services(compose: dict[str, object], source: str = "compose.yaml") -> list[ComposeService]:
    """The services of a loaded compose.yaml in file order. Raises ComposeError on a
    service ``slipgrip up`` cannot run (no ``python -m`` command, unknown role or
    profile, a depends_on naming no service)."""
    import shlex

    raw = compose["services"]
    assert isinstance(raw, dict)
    services = []
    for key, spec in raw.items():
        where = f"{source}: service {key}"
        if not isinstance(spec, dict):
            raise ComposeError(f"{where}: expected a mapping")
        labels = spec.get("labels") or {}
        if isinstance(labels, list):
            labels = dict(str(item).partition("=")[::2] for item in labels)
        if not isinstance(labels, dict):
            raise ComposeError(f"{where}: labels must be a mapping")
        role = str(labels.get("slipgrip.role", "service"))
        if role not in ROLES:
            raise ComposeError(f"{where}: slipgrip.role {role!r}: one of {', '.join(ROLES)}")
        command = spec.get("command")
        if isinstance(command, list):
            for item in command:
                if not isinstance(item, str):  # YAML 1.1: 0x7f is 127, yes is True, 1.5 a float
                    raise ComposeError(f"{where}: command item {item!r} is read by YAML as a "
                                       f"{type(item).__name__}, not a string: quote it")
        argv = shlex.split(command) if isinstance(command, str) else list(_str_list(command, where))
        if len(argv) < 3 or argv[0] not in ("python", "python3") or argv[1] != "-m":
            raise ComposeError(f"{where}: command must be 'python -m MODULE ...', got {command!r}")
        profiles = _str_list(spec.get("profiles"), where)
        for profile in profiles:
            if profile not in PROFILES:
                raise ComposeError(f"{where}: profile {profile!r}: one of {', '.join(PROFILES)}")
        channel = labels.get("slipgrip.can-channel")
        if role == "can-bus" and not channel:
            raise ComposeError(f"{where}: a can-bus needs the label slipgrip.can-channel")
        try:
            restart = RestartPolicy.parse(spec.get("restart"), f"{where}: restart")
        except RestartPolicyError as err:
            raise ComposeError(str(err)) from err
        services.append(
            ComposeService(
                key=str(key),
                name=str(labels.get("slipgrip.name", key)),
                role=role,
                module=argv[2],
                args=tuple(_strip_flags(argv[3:], ("--rig", "--connect", "--credentials", "--zenoh-user"))),
                profiles=profiles,
                depends_on=_str_list(spec.get("depends_on"), where),
                can_channel=str(channel) if channel else None,
                restart=restart,
            )
        )
    keys_ = {s.key for s in services}
    for service in services:
        for dep in service.depends_on:
            if dep not in keys_:
                raise ComposeError(f"{source}: service {service.key} depends on {dep!r}, which is not a service")
    return services


def select_services(
    services: list[ComposeService], profile: str, wanted: Iterable[str] = ()
) -> list[ComposeService]:
    """The services ``slipgrip up --profile PROFILE [WANTED ...]`` starts, in start
    order: the enabled ones (no profile, or PROFILE among theirs), or only WANTED
    (compose key or slipgrip name) and what they depend on; dependencies first, file
    order otherwise. Raises ComposeError on an unknown name, a dependency outside
    the profile, or a cycle."""
    enabled = {s.key: s for s in services if s.enabled(profile)}
    by_name: dict[str, list[str]] = {}
    for s in enabled.values():
        by_name.setdefault(s.key, []).append(s.key)
        if s.name != s.key:
            by_name.setdefault(s.name, []).append(s.key)
    wanted = list(wanted)
    roots: list[str] = []
    for name in wanted:
        if name not in by_name:
            raise ComposeError(
                f"no service {name!r} in profile {profile}; there are: {', '.join(sorted(by_name))}"
            )
        roots += by_name[name]
    if not wanted:
        roots = list(enabled)
    order: list[ComposeService] = []
    state: dict[str, str] = {}
    file_order = [s.key for s in services]

    def visit(key: str, chain: tuple[str, ...]) -> None:
        if state.get(key) == "done":
            return
        if state.get(key) == "visiting":
            raise ComposeError(f"depends_on cycle: {' -> '.join((*chain, key))}")
        if key not in enabled:
            raise ComposeError(f"{chain[-1]} depends on {key}, which is not in profile {profile}")
        state[key] = "visiting"
        for dep in sorted(enabled[key].depends_on, key=file_order.index):
            visit(dep, (*chain, key))
        state[key] = "done"
        order.append(enabled[key])

    for key in sorted(set(roots), key=file_order.index):
        visit(key, ())
    # The same set in file order, each service moved after what it depends on
    # (the earliest-in-file service whose dependencies are placed goes next).
    placed: list[ComposeService] = []
    pending = sorted(order, key=lambda s: file_order.index(s.key))
    while pending:
        done = {s.key for s in placed}
        ready = next(s for s in pending if all(d in done for d in s.depends_on))
        placed.append(ready)
        pending.remove(ready)
    order = placed
    names = [s.name for s in order]
    doubles = sorted({n for n in names if names.count(n) > 1})
    if doubles:
        raise ComposeError(f"profile {profile} runs two services named {', '.join(doubles)}")
    return order


# ---------------------------------------------------------------------------- slipgrip up


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip up",
        description="Run the services of compose.yaml as local processes on 127.0.0.1 "
        "until SIGINT/SIGTERM: a zenoh router on a free port, the CAN buses as loopback "
        "servers, every service connected to the router.",
    )
    parser.add_argument("services", nargs="*", metavar="SERVICE",
                        help="only these (compose name or service name) and what they depend on")
    parser.add_argument("--profile", choices=PROFILES, default="sim", help="compose profile (default %(default)s)")
    parser.add_argument("--rig", default=os.environ.get("SLIPGRIP_RIG", keys.DEFAULT_RIG),
                        help="rig name (default $SLIPGRIP_RIG or %(default)s)")
    parser.add_argument("-f", "--file", type=Path, default=None,
                        help="compose file (default ./compose.yaml if there is one, else the one "
                        "installed with slipgrip)")
    parser.add_argument("--log-dir", type=Path, default=None,
                        help="where NAME.log files go (default a new directory under /tmp, kept)")
    parser.add_argument("--timeout-s", type=float, default=30.0,
                        help="how long a service may take to come alive (default %(default)s s)")
    parser.add_argument("--stop-timeout-s", type=float, default=5.0,
                        help="grace after SIGINT, then after SIGTERM (default %(default)s s)")
    parser.add_argument("--credentials", type=Path, default=None,
                        help="zenoh user:password file, made on first use (default "
                        "$XDG_STATE_HOME/slipgrip/<rig>/zenoh-credentials, mode 0600)")
    parser.add_argument("--no-access-control", action="store_true",
                        help="no authentication and no access-control lists (docs/security.md)")
    parser.add_argument("--list", action="store_true", help="print what would run, start nothing")
    return parser


def _substitute(args: tuple[str, ...], channels: dict[str, str]) -> list[str]:
    out = []
    for arg in args:
        for old, new in channels.items():
            arg = arg.replace(old, new)
        out.append(arg)
    return out


#: the scenario clock of a simulated rig held by this flag is started by ``slipgrip up``
START_ON_QUERY = "--start-on-query"
#: a grip within this fraction of its mean over GRIP_SETTLED_S has settled
GRIP_SETTLED_TOLERANCE = 0.01
GRIP_SETTLED_S = 0.3
#: a grip below this (N) is an open gripper, not a settled grip
GRIP_MIN_N = 0.5


def _held_sim(plan: list[ComposeService]) -> ComposeService | None:
    """The simulated rig of the plan if it holds its scenario clock for ``sim/start``."""
    return next((s for s in plan if s.module == "services.sim" and START_ON_QUERY in s.args), None)


class _RigWatch:
    """sim/truth grips from the group's session (the callback only stores)."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.grips: list[tuple[float, float]] = []
        self._lock = threading.Lock()

        def on_truth(sample: zenoh.Sample) -> None:
            with contextlib.suppress(Exception):  # a bad message is not ours to judge here
                grip = decode(sample.payload.to_bytes(), SimTruth).grip_force_n
                with self._lock:
                    self.grips.append((time.monotonic(), grip))
                    del self.grips[:-2000]

        self._subs = [session.declare_subscriber(keys.full_key(rig, keys.SIM_TRUTH), on_truth)]

    def settled_grip_n(self) -> float | None:
        """The grip if it has stayed within 1 % of its mean for 0.3 s (and is closed)."""
        now = time.monotonic()
        with self._lock:
            recent = [g for t, g in self.grips if now - t <= GRIP_SETTLED_S]
            span_s = now - self.grips[0][0] if self.grips else 0.0
        if len(recent) < 10 or span_s < GRIP_SETTLED_S:
            return None
        mean = sum(recent) / len(recent)
        if mean < GRIP_MIN_N or any(abs(g - mean) > GRIP_SETTLED_TOLERANCE * mean for g in recent):
            return None
        return mean

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()


#: how often ``_start_scenario`` asks estimator/stats whether the template is in, s
TEMPLATE_POLL_S = 0.2


def _template_in(group: ProcessGroup) -> bool:
    stats = json.loads(query(group.session, keys.full_key(group.rig, "estimator/stats"), timeout_s=5.0))
    return bool(stats["template"]["state"] == "registered")


def _start_scenario(group: ProcessGroup, plan: list[ComposeService], timeout_s: float) -> None:
    """Start the load of a simulated rig that holds its clock (``--start-on-query``)
    only once the rig holds the object, as ``slipgrip scenario`` does: wait for the
    start-up grip to settle (when the plan runs the motor and the controller), have
    the estimator register its neutral template again (its first frames saw the
    gripper close), then query ``sim/start``. Raises ServiceStartError on a timeout."""
    names = {s.name for s in plan if s.role == "service"}
    watch = _RigWatch(group.session, group.rig)
    try:
        deadline = time.monotonic() + timeout_s
        if {"motor", "controller"} <= names:
            while (grip := watch.settled_grip_n()) is None:
                if time.monotonic() > deadline:
                    raise ServiceStartError(f"the start-up grip did not settle within {timeout_s} s "
                                            f"(sim/truth); see {group.log_path('controller')}")
                time.sleep(POLL_S)
            print(f"  {'sim':<12} start-up grip settled at {grip:.2f} N", flush=True)
        if "estimator" in names:
            reply = json.loads(query(group.session, keys.full_key(group.rig, "estimator/template"), timeout_s=5.0))
            if reply.get("status") != "registering":
                raise ServiceStartError(f"the estimator refused a new template before the load: {reply}")
            # in when the estimator says so (estimator/stats): an estimate's reason is no
            # sign of it (estimates of frames before the query are still in flight, and
            # waiting_for_unloaded_contact is not registering_template either); the load
            # started on either registered the template under it
            while not _template_in(group):
                if time.monotonic() > deadline:
                    raise ServiceStartError(f"no new template within {timeout_s} s; "
                                            f"see {group.log_path('estimator')}")
                time.sleep(TEMPLATE_POLL_S)
        query(group.session, keys.full_key(group.rig, "sim/start"), timeout_s=5.0)
        print(f"  {'sim':<12} scenario started (sim/start)", flush=True)
    finally:
        watch.close()


def _supervise(group: ProcessGroup, plan: list[ComposeService], stop: StopRequest) -> bool:
    """Apply the plan's restart policies until ``stop``; whether a process was left
    down after a failure (exit code not 0, or restarts given up). Prints a line for
    each exit and restart, and when a restarted service is alive again."""
    policies = {
        (ROUTER if s.role == "router" else s.name): s.restart for s in plan if s.role != "can-bus"
    }
    services = {s.name for s in plan if s.role == "service"}
    held = _held_sim(plan)
    supervisor = Supervisor(group, policies, lambda line: print(line, flush=True))
    counted = dict(supervisor.restart_counts)
    awaiting: set[str] = set()
    wait_s = 0.0
    while not stop.wait(wait_s):
        wait_s = supervisor.poll()
        for name, count in supervisor.restart_counts.items():
            if count != counted[name]:
                counted[name] = count
                if name in services:
                    awaiting.add(name)
        if awaiting:
            for name in sorted(awaiting & group.alive()):
                awaiting.discard(name)
                print(f"  {name:<12} alive again (pid {group.process(name).pid})", flush=True)
                if held is not None and name == held.name:  # a new world: start its clock
                    try:
                        query(group.session, keys.full_key(group.rig, "sim/start"), timeout_s=5.0)
                        print(f"  {name:<12} scenario started again (sim/start)", flush=True)
                    except SlipgripError as err:
                        print(f"  {name:<12} sim/start failed: {err}", flush=True)
    return bool(supervisor.failed)


def main(argv: list[str] | None = None) -> int:
    """``slipgrip up [--profile sim|real] [SERVICE ...]``; the exit code: 0 when every
    process came up and stopped with 0 (a service restarted by its ``restart:``
    policy counts by its last run), 1 if one failed or was left down after a
    failure, 2 on bad flags or compose."""
    args = _build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    path: Path | Traversable = args.file or (
        Path("compose.yaml") if Path("compose.yaml").is_file() else DEFAULT_COMPOSE
    )
    env = {**os.environ, "SLIPGRIP_RIG": args.rig}
    try:
        keys.prefix(args.rig)
        plan = select_services(compose_services(load_compose(path, env), str(path)), args.profile, args.services)
    except (ComposeError, ValueError) as err:
        print(f"slipgrip up: {err}", file=sys.stderr)
        return 2
    if args.list:
        for s in plan:
            restart = f"[restart: {s.restart}] " if s.role != "can-bus" and s.restart.mode != "no" else ""
            print(f"{s.key:<12} {s.role:<8} {s.name:<10} {restart}python -m {s.module} {' '.join(s.args)}")
        return 0

    credentials: Path | None = None
    if not args.no_access_control:
        try:
            credentials = ensure_credentials(args.credentials or default_credentials_path(args.rig)).path
        except ConfigError as err:
            print(f"slipgrip up: {err}", file=sys.stderr)
            return 2

    stop = StopRequest()  # set by the signal handler: no lock (see StopRequest)
    starting = True

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()
        if starting:
            raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    enable_stack_dumps()
    log_dir = args.log_dir or Path(tempfile.mkdtemp(prefix="slipgrip-up-"))
    failed = False
    codes: dict[str, int | None] = {}
    print(f"slipgrip up: profile {args.profile}, rig {args.rig}, logs in {log_dir}", flush=True)
    print(f"slipgrip up: access control {'off' if credentials is None else f'on, credentials {credentials}'}",
          flush=True)
    group = ProcessGroup(rig=args.rig, log_dir=log_dir, credentials=credentials)
    try:
        channels: dict[str, str] = {}

        def alive_line(name: str) -> None:
            print(f"  {name:<12} alive (pid {group.process(name).pid})", flush=True)

        for s in plan:
            deps = [d.name for d in plan if d.key in s.depends_on and d.role == "service"]
            if deps:
                group.wait_alive(deps, args.timeout_s, on_alive=alive_line)
            if s.role == "router":
                endpoint = group.start_router()
                print(f"  {s.key:<12} {endpoint}", flush=True)
            elif s.role == "can-bus":
                server = group.can_server(s.name)
                assert s.can_channel is not None
                channels[s.can_channel] = server.channel
                print(f"  {s.key:<12} CAN bus {server.channel}", flush=True)
            else:
                group.start(s.name, s.module, _substitute(s.args, channels))
        group.wait_alive([s.name for s in plan if s.role == "service"], args.timeout_s, on_alive=alive_line)
        if _held_sim(plan) is not None:
            _start_scenario(group, plan, args.timeout_s)
        starting = False
        print("slipgrip up: all alive; Ctrl-C (SIGINT) or SIGTERM stops them", flush=True)
        failed = _supervise(group, plan, stop) or failed
    except ServiceStartError as err:
        failed = True
        print(f"slipgrip up: {err}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        failed = True  # stopped before everything was up
        print("slipgrip up: interrupted during start-up", file=sys.stderr, flush=True)
    except SlipgripError as err:  # a CAN bus that does not start (DeviceError)
        failed = True
        print(f"slipgrip up: {err}", file=sys.stderr, flush=True)
    finally:
        starting = False
        print("slipgrip up: stopping", flush=True)
        codes = group.close(args.stop_timeout_s)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for name, code in codes.items():
        print(f"  {name:<12} exit {code}", flush=True)
    clean = not failed and all(code == 0 for code in codes.values())
    return 0 if clean else 1
