"""The connection flags every slipgrip program takes, and the zenoh.Config they make.

In the manner of zenoh-python's examples/common: one function adds the flags, one
turns them into a config. With no flags a program is a zenoh peer on 127.0.0.1 only:
it listens on a free loopback port, multicast scouting is off and gossip scouting is
on, so peers that reach one another (``--connect``) learn about the rest. Two
programs started with no flags at all do not find each other: give one ``--listen``
and the others ``--connect``, or run a router (``python -m common.transport``, on
tcp/127.0.0.1:7447) and ``--connect tcp/127.0.0.1:7447`` everything to it.

With ``--credentials FILE`` (what ``slipgrip up`` and the real-time runner give every
process) a program authenticates as ``--zenoh-user`` (default: a service's own name,
``operator`` for the command-line tools, ``router`` for the router), refuses links
from unknown users and, when it listens, enforces the rig's access-control lists
(``common.access``); a peer that was given no ``--listen`` is then a client of the
router it connects to. docs/security.md explains it.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
from collections.abc import Iterable
from pathlib import Path

import zenoh

from common import access
from common.children import StopRequest
from common.errors import ConfigError
from common.keys import DEFAULT_RIG, prefix
from common.process import enable_stack_dumps, libc_malloc_trim

log = logging.getLogger("common.transport")  # by name: also when run as __main__

MODES = ("peer", "client", "router")
DEFAULT_LISTEN = "tcp/127.0.0.1:0"  # a free loopback port, chosen by the OS
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"  # zenoh's usual router port, loopback only
ROUTER_TRIM_TICKS = 25  # the router's malloc_trim every 25 x 0.2 s


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--rig --mode --connect --listen --zenoh-config --config --log-level`` to
    ``parser`` and return it.

    Written by hand rather than derived by :mod:`common.settings`: no settings
    dataclass holds these (``zenoh_config_from_args`` and ``run_service`` read the
    namespace), each default is written once here, and every service's README
    names them on one line, not in its flag table."""
    group = parser.add_argument_group("rig and transport")
    group.add_argument("--rig", default=DEFAULT_RIG, help="rig name, keys under slipgrip/<rig>/ (default %(default)s)")
    group.add_argument("--mode", choices=MODES, default="peer", help="zenoh mode (default %(default)s)")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN} unless --mode client)",
    )
    group.add_argument("--zenoh-config", metavar="FILE", help="zenoh json5 config file; the flags above override it")
    group.add_argument("--config", metavar="RIG_TOML", help="rig settings file (rig.toml)")
    group.add_argument(
        "--credentials",
        metavar="FILE",
        help="zenoh user:password file (mode 0600; `slipgrip up` makes one in the state directory): "
        "authenticate, refuse unknown users, enforce the access-control lists (docs/security.md)",
    )
    group.add_argument(
        "--zenoh-user",
        metavar="NAME",
        help="the identity to authenticate as with --credentials (default: the service's name, "
        "'operator' for command-line tools, 'router' for the router)",
    )
    group.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="log level (default %(default)s)",
    )
    return parser


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, then
    release): for a listener started next, which must still handle losing the race."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _check_endpoints(flag: str, endpoints: Iterable[str]) -> list[str]:
    out = []
    for ep in endpoints:
        proto, sep, addr = ep.partition("/")
        if not sep or not proto or not addr:
            raise ConfigError(f"{flag} {ep!r}: expected an endpoint such as tcp/127.0.0.1:7447")
        out.append(ep)
    return out


def zenoh_config(
    mode: str = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] | None = None,
    config_file: str | None = None,
    credentials: str | Path | None = None,
    user: str = access.OPERATOR,
) -> zenoh.Config:
    """A zenoh.Config from explicit settings (what ``zenoh_config_from_args`` calls).

    Without ``config_file``: ``mode``, multicast scouting off, gossip on, listen on
    ``listen`` (default ``tcp/127.0.0.1:0``; none for a client) and connect to
    ``connect``. With ``config_file`` the file is the base and only the settings
    given here override it (``mode`` always; ``connect``/``listen`` when non-empty).
    With ``credentials`` (a file of ``common.access``) the session authenticates as
    ``user``: see ``apply_access``, which overrides the file's user/password and
    access-control sections. Raises ConfigError on a bad mode, endpoint or file, or
    an unknown user.
    """
    if mode not in MODES:
        raise ConfigError(f"--mode {mode!r}: must be one of {', '.join(MODES)}")
    connect = _check_endpoints("--connect", connect)
    listen_list = None if listen is None else _check_endpoints("--listen", listen)
    creds = access.load_credentials(credentials) if credentials is not None else None
    if creds is not None and mode == "peer" and not listen_list and config_file is None and connect:
        # without gossip's links a peer is not routed to by the router: a client is
        mode = "client"
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(config_file)
        except Exception as err:  # zenoh raises its own ZError for a missing or bad file
            raise ConfigError(f"--zenoh-config {config_file!r}: {err}") from err
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "true")
        if not listen_list and mode != "client":
            listen_list = [DEFAULT_LISTEN]
        if mode == "client" and not connect:
            raise ConfigError("--mode client needs --connect ENDPOINT (a router or peer to talk through)")
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen_list or (config_file is None and mode == "client"):
        # zenoh's default is a per-mode table listening on every interface; replace it.
        conf.insert_json5("listen/endpoints", json.dumps(listen_list or []))
    if creds is not None:
        apply_access(conf, creds, user, mode)
    return conf


def apply_access(conf: zenoh.Config, creds: access.Credentials, user: str, mode: str) -> None:
    """Make ``conf`` authenticate as ``user`` with ``creds`` and check who talks to it.

    Sets ``transport/auth/usrpwd`` (``user``, its password, the file as the dictionary
    every link opened to this node must match) and turns gossip autoconnect off (a
    link this node opened itself carries no user name to check). A router or peer
    also gets the access-control lists of ``common.access.acl_config``; the router
    its pinned zenoh id, a peer a rule that trusts the link to that id. A client has
    no ACL: it accepts no links. Raises ConfigError if ``user`` is not in ``creds``.
    """
    password = creds.password(user)
    conf.insert_json5(
        "transport/auth/usrpwd",
        json.dumps({"user": user, "password": password, "dictionary_file": str(creds.path)}),
    )
    conf.insert_json5("scouting/gossip/autoconnect", json.dumps({"router": [], "peer": []}))
    if mode == "router":
        conf.insert_json5("id", json.dumps(creds.router_zid))
        conf.insert_json5("access_control", json.dumps(access.acl_config(creds.users)))
    elif mode == "peer":
        conf.insert_json5("access_control", json.dumps(access.acl_config(creds.users, creds.router_zid)))


def zenoh_config_from_args(args: argparse.Namespace, default_user: str = access.OPERATOR) -> zenoh.Config:
    """The zenoh.Config of the flags of ``add_common_args``; ``default_user`` is the
    identity when ``--credentials`` is given without ``--zenoh-user``. Raises
    ConfigError."""
    try:
        prefix(getattr(args, "rig", DEFAULT_RIG))  # validate the rig name once, at start-up
    except ValueError as err:
        raise ConfigError(f"--rig: {err}") from err
    return zenoh_config(
        mode=getattr(args, "mode", "peer"),
        connect=getattr(args, "connect", None) or [],
        listen=getattr(args, "listen", None) or None,
        config_file=getattr(args, "zenoh_config", None),
        credentials=getattr(args, "credentials", None),
        user=getattr(args, "zenoh_user", None) or default_user,
    )


def run_router(argv: list[str] | None = None) -> int:
    """``python -m common.transport [--listen ENDPOINT ...]``: a zenoh router on loopback
    for services to ``--connect`` to, until SIGINT/SIGTERM. Default listen endpoint
    ``tcp/127.0.0.1:7447``. Returns the exit code (0 on a signal, 2 on bad flags)."""
    import signal

    parser = argparse.ArgumentParser(prog="python -m common.transport", description=run_router.__doc__)
    add_common_args(parser)
    parser.set_defaults(mode="router")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.listen and args.zenoh_config is None:
        args.listen = [DEFAULT_ROUTER_LISTEN]
    try:
        conf = zenoh_config_from_args(args, default_user=access.ROUTER)
    except ConfigError as err:
        log.error("%s", err)
        return 2
    enable_stack_dumps()  # kill -USR2 (``slipgrip up`` before it escalates) dumps, not kills
    stop = StopRequest()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as err:  # zenoh.ZError: port in use, bad endpoint
        log.error("cannot open the zenoh %s: %s", args.mode, err)
        return 2
    # zenoh's buffers come from the C allocator: what a burst of traffic freed is
    # handed back every few seconds (docs/faults.md, "Bad input and memory").
    trim = libc_malloc_trim()
    with session:
        log.info("zenoh %s up on %s (id %s)", args.mode, ", ".join(args.listen) or "the configured endpoints", session.zid())
        ticks = 0
        while not stop.wait(0.2):
            ticks += 1
            if trim is not None and ticks % ROUTER_TRIM_TICKS == 0:
                trim(0)
    log.info("zenoh %s stopped", args.mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_router())
