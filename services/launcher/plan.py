"""The launch plan of ``slipgrip up``: compose.yaml, read with PyYAML, as services in start order.

``load_compose`` reads the file (``${VAR:-default}`` substituted as compose does),
``compose_services`` turns it into ``ComposeService`` entries (the ``python -m``
command, role, profiles, ``depends_on``, ``restart:``), and ``select_services``
picks those of a profile, or the ones named and what they depend on, in start
order. Nothing here starts a process.
"""

from __future__ import annotations

import os
import shlex
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

import yaml

from common.errors import SlipgripError
from services.supervision import RestartPolicy, RestartPolicyError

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
