"""Key expressions of the wire contract (docs/contract.md).

Every key is relative to the rig prefix ``slipgrip/<rig>/``; ``full_key`` adds it.
Services speak in relative keys; only the transport and the recorder see full ones.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # messages imports nothing from here; the import is only for the hint
    from common.messages import Message

ROOT = "slipgrip"
DEFAULT_RIG = "rig0"

FRAME = "camera/frame"
WRENCH = "force/wrench"
SLIP = "estimator/slip"
GRIP = "controller/grip"
CURRENT_CMD = "motor/current_cmd"
MOTOR_STATE = "motor/state"
SIM_TRUTH = "sim/truth"
ESTOP = "estop"
STATUS_SUFFIX = "status"
ALIVE = "alive"

# Characters that make a chunk a wildcard or a verbatim/DSL marker in zenoh.
_RESERVED = set("*$?#/")


def _check_chunk(what: str, value: str) -> None:
    if not value or _RESERVED & set(value) or value != value.strip():
        raise ValueError(
            f"{what} {value!r}: must be a non-empty name without '/', '*', '$', '?', '#' "
            "or surrounding spaces (e.g. 'rig0')"
        )


def prefix(rig: str) -> str:
    """``slipgrip/<rig>``; raises ValueError if ``rig`` is not a single plain chunk."""
    _check_chunk("rig", rig)
    return f"{ROOT}/{rig}"


def full_key(rig: str, key: str) -> str:
    """The wire key ``slipgrip/<rig>/<key>`` of a key relative to the rig.

    ``key`` may be a key expression (``*/status``, ``**``). Raises ValueError on an
    empty key, a leading or trailing '/', or a bad rig name.
    """
    if not key or key.startswith("/") or key.endswith("/") or "//" in key:
        raise ValueError(f"key {key!r}: must be a relative key such as 'camera/frame'")
    return f"{prefix(rig)}/{key}"


def split_key(key: str) -> tuple[str, str]:
    """Split a full key ``slipgrip/<rig>/<rest>`` into ``(rig, rest)``.

    Raises ValueError if ``key`` does not start with ``slipgrip/<rig>/``.
    """
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        raise ValueError(f"key {key!r}: not of the form '{ROOT}/<rig>/<key>'")
    return parts[1], parts[2]


def status_key(service: str) -> str:
    """The relative status key of a service: ``<service>/status``."""
    _check_chunk("service", service)
    return f"{service}/{STATUS_SUFFIX}"


def alive_key(rig: str, service: str) -> str:
    """The full liveliness-token key ``slipgrip/<rig>/alive/<service>``."""
    _check_chunk("service", service)
    return f"{prefix(rig)}/{ALIVE}/{service}"


def is_status_key(key: str) -> bool:
    """True for a relative key ``<service>/status`` (one chunk, then ``status``)."""
    parts = key.split("/")
    return len(parts) == 2 and bool(parts[0]) and parts[1] == STATUS_SUFFIX


def message_type_for(key: str) -> type[Message] | None:
    """The message class carried on ``key``, or None for a key the contract does not name.

    ``key`` is relative to the rig (``camera/frame``, ``force/status``); a full key
    (``slipgrip/rig0/camera/frame``) is accepted too. Every ``<service>/status`` maps
    to ``Status``.
    """
    from common import messages  # late: messages is the heavier module

    if key.startswith(ROOT + "/"):
        try:
            key = split_key(key)[1]
        except ValueError:
            return None
    if is_status_key(key):
        return messages.Status
    table: dict[str, type[Message]] = {
        FRAME: messages.Frame,
        WRENCH: messages.Wrench,
        SLIP: messages.SlipEstimate,
        GRIP: messages.GripCommand,
        CURRENT_CMD: messages.CurrentCommand,
        MOTOR_STATE: messages.MotorState,
        SIM_TRUTH: messages.SimTruth,
        ESTOP: messages.Estop,
    }
    return table.get(key)


def key_matches(expr: str, key: str) -> bool:
    """True if the concrete ``key`` is matched by the key expression ``expr``.

    Supports the zenoh chunk wildcards ``*`` (exactly one chunk) and ``**`` (zero or
    more chunks); sub-chunk wildcards (``$*``) raise ValueError. Used by the
    in-process bus, so a subscription matches there as it does on zenoh.
    """
    if "$" in expr:
        raise ValueError(f"key expression {expr!r}: sub-chunk wildcards ($*) are not supported")
    pattern = expr.split("/")
    chunks = key.split("/")

    def match(i: int, j: int) -> bool:
        while i < len(pattern):
            p = pattern[i]
            if p == "**":
                # '**' swallows zero or more chunks: try every split point.
                return any(match(i + 1, k) for k in range(j, len(chunks) + 1))
            if j >= len(chunks) or (p != "*" and p != chunks[j]):
                return False
            i += 1
            j += 1
        return j == len(chunks)

    return match(0, 0)
