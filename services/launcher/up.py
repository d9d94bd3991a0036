"""``slipgrip up``: the services of compose.yaml as local processes, until SIGINT/SIGTERM.

``main`` reads the launch plan (``services.launcher.plan``), runs it through a
``ProcessGroup`` (``services.launcher.group``) in start order, waiting for what each
service depends on, starts the scenario clock of a simulated rig that holds it
(``--start-on-query``) once the rig holds the object, and applies each one's compose
``restart:`` policy once all are up (``services.supervision``: back-off, limit, a
line for every restart).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import tempfile
import threading
import time
from importlib.resources.abc import Traversable
from pathlib import Path
from types import FrameType

import zenoh

from common import keys
from common.access import default_credentials_path, ensure_credentials
from common.children import StopRequest
from common.errors import ConfigError, SlipgripError
from common.messages import SimTruth, decode
from common.runtime import enable_stack_dumps, query
from services.launcher.group import (
    POLL_S,
    RIG_NICE,
    ROUTER,
    ProcessGroup,
    ServiceStartError,
)
from services.launcher.plan import (
    DEFAULT_COMPOSE,
    PROFILES,
    ComposeError,
    ComposeService,
    compose_services,
    load_compose,
    select_services,
)
from services.supervision import Supervisor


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
    parser.add_argument("--nice", type=_niceness, default=RIG_NICE, metavar="N",
                        help="niceness of every process it starts (default %(default)s: ahead of "
                        "the machine's other work; needs CAP_SYS_NICE or RLIMIT_NICE, else they run "
                        "at normal priority with a warning; 0: off)")
    parser.add_argument("--standby", type=_names, default=None, metavar="NAMES",
                        help="services (comma-separated) kept with a standby, a process with its "
                        "imports done that a restart wakes instead of starting afresh (default "
                        f"{','.join(DEFAULT_STANDBY)}, those the compose file has; 'none': no standby; "
                        "docs/running.md)")
    parser.add_argument("--list", action="store_true", help="print what would run, start nothing")
    return parser


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    return () if names == ("none",) else names


#: the services ``slipgrip up`` keeps a standby of (``--standby``), in the order they are
#: started: the control loop's, whose restart during a hold must close the loop again
#: within 2 s on a busy machine (docs/faults.md). A restart's start-up is mostly
#: imports: the estimator's 1.3 s of CPU (numpy, OpenCV, numba's kernels), the force
#: service's, the motor's and the controller's 0.35-0.6 s; a restarted process gets that
#: at 15-25 % of a core beside the rig. A standby costs its imports' memory (162, 46,
#: 50 and 38 MB) and their CPU once, after the rig is up
DEFAULT_STANDBY: tuple[str, ...] = ("estimator", "force", "motor", "controller")
#: a standby is started only after every service has been alive this long (at start-up
#: and after each restart), one at a time, so that its imports do not take CPU from a
#: rig that is starting or recovering
STANDBY_SETTLE_S = 3.0
#: standbys of a service that exit on their own (an import that fails) before it gives up
STANDBY_MAX_FAILURES = 3


def _niceness(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not -20 <= value <= 19:
        raise argparse.ArgumentTypeError(f"{value}: a niceness is -20..19")
    return value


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


class _Standbys:
    """Keeps a standby (``ProcessGroup.start_standby``) of each of ``names``: one at a
    time, in that order, only when every service of the rig has been alive for
    ``STANDBY_SETTLE_S``."""

    def __init__(self, group: ProcessGroup, names: list[str], services: set[str]) -> None:
        self._group = group
        self._names = names
        self._services = services
        self._due_s = time.monotonic() + STANDBY_SETTLE_S
        self._failures = dict.fromkeys(self._names, 0)

    def settle(self) -> None:
        """Something restarted or is not alive: wait before the next standby."""
        self._due_s = time.monotonic() + STANDBY_SETTLE_S

    def poll(self, alive: set[str]) -> None:
        if not self._services <= alive:
            self.settle()
            return
        if time.monotonic() < self._due_s:
            return
        for name in self._names:
            if self._failures[name] >= STANDBY_MAX_FAILURES:
                continue  # given up on (said once)
            standby = self._group.standby(name)
            if standby is not None and standby.poll() is None:
                continue
            if standby is not None and standby.returncode != 0:
                self._failures[name] += 1
                if self._failures[name] == STANDBY_MAX_FAILURES:
                    print(f"  {name:<12} no more standbys: {STANDBY_MAX_FAILURES} exited with code "
                          f"{standby.returncode}; see {self._group.log_path(name)}", flush=True)
                    continue
            if self._group.returncode(name) is not None:
                continue
            pid = self._group.start_standby(name)
            if pid is not None:
                print(f"  {name:<12} standby started (pid {pid})", flush=True)
                self.settle()  # the next one after this one's imports
                return


def _supervise(
    group: ProcessGroup, plan: list[ComposeService], stop: StopRequest, standby: tuple[str, ...] = ()
) -> bool:
    """Apply the plan's restart policies until ``stop``; whether a process was left
    down after a failure (exit code not 0, or restarts given up). Prints a line for
    each exit and restart, and when a restarted service is alive again. Keeps a
    standby of each service named in ``standby`` that the plan runs."""
    policies = {
        (ROUTER if s.role == "router" else s.name): s.restart for s in plan if s.role != "can-bus"
    }
    services = {s.name for s in plan if s.role == "service"}
    held = _held_sim(plan)
    supervisor = Supervisor(group, policies, lambda line: print(line, flush=True))
    counted = dict(supervisor.restart_counts)
    standbys = _Standbys(group, [name for name in standby if name in services], services)
    awaiting: set[str] = set()
    wait_s = 0.0
    while not stop.wait(wait_s):
        waiting = {name: sb.pid for name in standby if name in services and (sb := group.standby(name))}
        wait_s = supervisor.poll()
        for name, count in supervisor.restart_counts.items():
            if count != counted[name]:
                counted[name] = count
                standbys.settle()
                if name in services:
                    awaiting.add(name)
                if waiting.get(name) == group.process(name).pid:
                    print(f"  {name:<12} woke its standby (pid {waiting[name]})", flush=True)
        alive = group.alive()
        standbys.poll(alive)
        if awaiting:
            for name in sorted(awaiting & alive):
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
        every = compose_services(load_compose(path, env), str(path))
        plan = select_services(every, args.profile, args.services)
    except (ComposeError, ValueError) as err:
        print(f"slipgrip up: {err}", file=sys.stderr)
        return 2
    known = {s.name for s in every if s.role == "service"}
    unknown = set(args.standby or ()) - known
    if args.standby is None:
        args.standby = tuple(name for name in DEFAULT_STANDBY if name in known)
    elif unknown:
        print(f"slipgrip up: --standby {','.join(sorted(unknown))}: no such service in {path}", file=sys.stderr)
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
    group = ProcessGroup(rig=args.rig, log_dir=log_dir, credentials=credentials, nice=args.nice)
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
        failed = _supervise(group, plan, stop, args.standby) or failed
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
