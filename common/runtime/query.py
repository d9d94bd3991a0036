"""``query``: ask a service's queryable from a command-line tool, and get its reply."""

from __future__ import annotations

import argparse
import time

import zenoh

from common import keys
from common.errors import DeviceError, DeviceTimeoutError
from common.transport import zenoh_config_from_args


def query(
    target: zenoh.Session | argparse.Namespace,
    key: str,
    payload: bytes | None = None,
    timeout_s: float = 2.0,
    *,
    rig: str | None = None,
) -> bytes:
    """Ask the queryable on ``key`` and return its reply bytes (for CLI commands).

    ``target`` is an open zenoh session, or the parsed common flags (a session is
    opened and closed here). ``key`` is relative to the rig (``args.rig``, else
    ``rig``, else rig0); a key starting with ``slipgrip/`` is taken as full. While no
    queryable answers, the query is retried until ``timeout_s``, as a just-opened
    session may not know the route yet. Raises DeviceTimeoutError if nothing answers,
    DeviceError if the queryable replied with an error.
    """
    if isinstance(target, argparse.Namespace):
        with zenoh.open(zenoh_config_from_args(target)) as session:
            return query(session, key, payload, timeout_s, rig=rig or getattr(target, "rig", None))
    full = key if key.startswith(keys.ROOT + "/") else keys.full_key(rig or keys.DEFAULT_RIG, key)
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise DeviceTimeoutError(
                f"no reply on {full} within {timeout_s} s: is the service running "
                "and connected (slipgrip status)?"
            )
        for reply in target.get(full, payload=payload, timeout=remaining):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            err = reply.err
            text = err.payload.to_bytes().decode(errors="replace") if err is not None else "?"
            raise DeviceError(f"{full} replied with an error: {text}")
        time.sleep(min(0.05, max(deadline - time.monotonic(), 0)))
