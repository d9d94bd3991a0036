"""Who may say what on the rig's zenoh network: the identities, their credentials file
and the access-control lists the router and every listening service enforce.

Each process authenticates with zenoh's user/password extension
(``transport/auth/usrpwd``) as one identity: a service as its own name, the command
line tools and ``slipgrip up``'s own session as ``operator``, the router as
``router``. The passwords live in one credentials file, zenoh's dictionary format
(``user:password`` a line), readable by its owner only (mode 0600); ``slipgrip up``
creates it on first use in the state directory (``common/state.py``):
``$XDG_STATE_HOME/slipgrip/<rig>/zenoh-credentials``. A node that listens reads the
same file as its dictionary, so a session without a known user and password is
refused at the handshake.

What each identity may do (``ALLOWED_PUTS`` and ``acl_config``): every identity
reads everything and puts only its own keys (``<its name>/**``); besides those, only
the controller may put ``motor/current_cmd``, only the operator may put ``estop`` and
send queries other than ``*/stats`` (``motor/fault_reset``, ``sim/start``,
``force/tare``, ``estimator/template``), and each device service (camera, force,
motor, sim) alone puts its device's keys. The router identity is trusted to forward
anything. The lists are allow lists over a default of deny, so a put on a wildcard
key (``slipgrip/**``), which no allow rule includes, is dropped too.

Why the ACL names the router by zenoh id: the user/password extension authenticates
the side that opens a link to the side that accepts it, not the other way, so a
service that connects out to the router does not learn the router's user name. The
router's zenoh id is therefore pinned (``router_zid``, derived from its password)
and a listening service allows everything on the link whose remote id it is; zenoh
refuses a second session with an id already connected. Gossip autoconnect is off
under access control (a link a service opened itself to a gossiped peer would carry
no user name), so services without ``--listen`` are clients of the router.
docs/security.md says what is protected and what is not.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.keys import DEFAULT_RIG, ROOT
from common.state import state_path

CREDENTIALS_FILE = "zenoh-credentials"
ROUTER = "router"
OPERATOR = "operator"
#: every identity ``slipgrip up`` creates credentials for
IDENTITIES = (ROUTER, OPERATOR, "camera", "force", "motor", "sim", "estimator", "controller", "recorder")
PASSWORD_BYTES = 24

#: relative keys (under slipgrip/<rig>/) each identity may put besides ``<its name>/**``
ALLOWED_PUTS: Mapping[str, tuple[str, ...]] = {
    "controller": ("motor/current_cmd",),
    OPERATOR: ("estop",),
    # the simulated rig with --devices direct is the force sensor and the drive itself
    "sim": ("force/wrench", "motor/state"),
}
#: the motor's own keys: motor/** would include motor/current_cmd, the controller's
OWN_PUTS: Mapping[str, tuple[str, ...]] = {
    "motor": ("motor/state", "motor/status", "motor/stats", "motor/fault_reset"),
}
#: queries anyone may send (read-only queryables); the operator may send any query
READ_QUERIES = ("*/stats",)

_EVERY_MESSAGE = (
    "put",
    "delete",
    "query",
    "reply",
    "declare_subscriber",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
_READ_MESSAGES = (
    "declare_subscriber",
    "declare_liveliness_subscriber",
    "liveliness_query",
    # a queryable answers only with replies on its owner's keys (the reply rule below)
    "declare_queryable",
)


def default_credentials_path(rig: str, environ: Mapping[str, str] | None = None) -> Path:
    """``<state dir>/slipgrip/<rig>/zenoh-credentials`` (``common.state.state_path``)."""
    return state_path(rig, CREDENTIALS_FILE, environ)


@dataclass(frozen=True)
class Credentials:
    """The passwords of a credentials file, by user."""

    path: Path
    passwords: Mapping[str, str]

    @property
    def users(self) -> list[str]:
        return sorted(self.passwords)

    def password(self, user: str) -> str:
        """The password of ``user``. Raises ConfigError if the file has no such user."""
        try:
            return self.passwords[user]
        except KeyError:
            raise ConfigError(
                f"--zenoh-user {user!r}: not in {self.path}; its users are {', '.join(self.users)}"
            ) from None

    @property
    def router_zid(self) -> str:
        """The router's zenoh id (32 hex digits), fixed by its password, so a listening
        service can tell the link to the router from any other."""
        digest = hashlib.sha256(b"slipgrip router zid\0" + self.password(ROUTER).encode()).hexdigest()
        return "1" + digest[1:32]  # a zenoh id must not be zero; a leading 1 keeps it 32 digits


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(
            f"--credentials {path}: readable by others (mode {stat.S_IMODE(mode):o}); "
            f"it must be readable by its owner only: chmod 600 {path}"
        )


def load_credentials(path: str | Path) -> Credentials:
    """Read a credentials file (``user:password`` a line). Raises ConfigError if it is
    missing, readable by group or others, or has a line of another form."""
    path = Path(path)
    try:
        _check_private(path)
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"--credentials {path}: {err.strerror or err}") from err
    passwords: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password or user != user.strip() or ":" in password:
            raise ConfigError(f"--credentials {path}, line {number}: expected user:password")
        passwords[user] = password
    if not passwords:
        raise ConfigError(f"--credentials {path}: no user:password line")
    return Credentials(path, passwords)


def ensure_credentials(path: str | Path, identities: Iterable[str] = IDENTITIES) -> Credentials:
    """The credentials at ``path``, created first if missing (a random password per
    identity; the file mode 0600, a new directory 0700), with any identity it lacks
    added. Raises ConfigError as ``load_credentials`` does."""
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        # O_EXCL: of two launchers starting at once, one creates and the other reads
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        creds = load_credentials(path)
        missing = [user for user in identities if user not in creds.passwords]
        if not missing:
            return creds
        with open(path, "a") as out:  # the mode it has: checked above
            out.writelines(f"{user}:{secrets.token_urlsafe(PASSWORD_BYTES)}\n" for user in missing)
        return load_credentials(path)
    with os.fdopen(fd, "w") as out:
        out.writelines(f"{user}:{secrets.token_urlsafe(PASSWORD_BYTES)}\n" for user in identities)
    return load_credentials(path)


def _keys(relative: Iterable[str]) -> list[str]:
    return [f"{ROOT}/*/{key}" for key in relative]


def own_keys(user: str) -> list[str]:
    """The key expressions ``user`` may put and reply on: its namespace and its extras."""
    own = OWN_PUTS.get(user, (f"{user}/**",))
    return _keys((*own, *ALLOWED_PUTS.get(user, ())))


def acl_config(users: Iterable[str], router_zid: str | None = None) -> dict[str, Any]:
    """zenoh's ``access_control`` section for a node that accepts links from ``users``.

    Default deny. Every link may declare subscribers and queryables, ask liveliness
    and query ``*/stats``, and everything may leave the node (egress). On a link
    authenticated as user U, U's own keys (``own_keys``) may be put, deleted, replied
    on and carry U's liveliness token; the operator may query anything; the router
    identity, and the link to the router of id ``router_zid`` (a service's own link
    out to it), may do anything. Within zenoh's ACL an allow on any matching subject
    allows, so the rules for one user are all allow rules and the absence of a rule
    is what denies.
    """
    users = sorted(set(users))
    rules: list[dict[str, Any]] = [
        {"id": "egress", "permission": "allow", "flows": ["egress"],
         "messages": list(_EVERY_MESSAGE), "key_exprs": ["**"]},
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": list(_READ_MESSAGES), "key_exprs": [f"{ROOT}/**"]},
        {"id": "read-queries", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": _keys(READ_QUERIES)},
        {"id": "everything", "permission": "allow", "flows": ["ingress"],
         "messages": list(_EVERY_MESSAGE), "key_exprs": ["**"]},
        {"id": "any-query", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": [f"{ROOT}/**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "any-link"}]
    policies: list[dict[str, Any]] = [{"rules": ["egress", "read", "read-queries"], "subjects": ["any-link"]}]
    for user in users:
        subject = f"user-{user}"
        subjects.append({"id": subject, "usernames": [user]})
        if user == ROUTER:
            policies.append({"rules": ["everything"], "subjects": [subject]})
            continue
        rules.append({"id": f"own-{user}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete", "reply"], "key_exprs": own_keys(user)})
        rules.append({"id": f"token-{user}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": [f"{ROOT}/*/alive/{user}"]})
        own_rules = [f"own-{user}", f"token-{user}"]
        if user == OPERATOR:
            own_rules.append("any-query")
        policies.append({"rules": own_rules, "subjects": [subject]})
    if router_zid is not None:
        subjects.append({"id": "router-link", "zids": [router_zid]})
        policies.append({"rules": ["everything"], "subjects": ["router-link"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _main(argv: list[str] | None = None) -> int:
    """``python -m common.access [--rig RIG] [--credentials FILE]``: create the
    credentials file if missing (as ``slipgrip up`` does) and print its path, e.g.
    before ``docker compose up``."""
    parser = argparse.ArgumentParser(prog="python -m common.access", description=_main.__doc__)
    parser.add_argument("--rig", default=DEFAULT_RIG, help="rig name (default %(default)s)")
    parser.add_argument("--credentials", type=Path, default=None,
                        help="the file (default $XDG_STATE_HOME/slipgrip/<rig>/zenoh-credentials)")
    args = parser.parse_args(argv)
    try:
        creds = ensure_credentials(args.credentials or default_credentials_path(args.rig))
    except ConfigError as err:
        print(f"python -m common.access: {err}")
        return 2
    print(creds.path)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
