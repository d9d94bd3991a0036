"""The one thing a service talks to: publish, subscribe, timers, queryables, status.

A service is an object with ``attach(rt)`` (register its subscriptions, timers and
queryables) and ``close()`` (leave the device safe). It never touches zenoh: it gets
a ``Runtime``. Handlers, timers, queryable handlers and ``call_soon`` work all run
on one service thread, one at a time, so a service needs no locks.

Two implementations keep the same behaviour, the bookkeeping being shared in
``base._BaseRuntime``:

- ``ZenohRuntime``: a real process on zenoh. Zenoh callbacks decode a sample (a bad
  one is rejected and counted there, and never queued) and put the work into a queue
  bounded in items and in bytes (when full the oldest item is dropped and counted);
  the service thread is the thread that calls ``run()`` (the main thread under
  ``run_service``).
- ``common.inprocess.InProcessBus``: an in-memory bus on a simulated clock.

Both publish ``Status`` on ``<service>/status`` every second: ``rates_hz`` holds
``"out:<key>"`` (published) and ``"in:<key>"`` (received, good or bad) in messages
per second over the last status period, ``rejected`` the number of payloads that
failed ``decode`` since start, ``last_error`` the last error text (a rejection, a
handler that raised, ``report_error``, dropped work). Keys are relative to the rig
when they are under its prefix, full otherwise. A payload longer than
``max_payload_bytes`` of its message class is rejected unread.

Memory under bad input (docs/faults.md, "Bad input and memory"): nothing is kept per
rejected payload but the count and the last error text; a flood of bad payloads
costs at most the queue's byte bound, and the allocator's free pages are handed back
to the system at idle (``trim_memory_when_idle``).

The package, one job a module:

- ``api``: ``Runtime`` (the interface), ``Service``, ``Timer``, ``max_payload_bytes``;
- ``base``: ``_BaseRuntime``, the bookkeeping shared by every runtime;
- ``zenoh``: ``ZenohRuntime``, the executor on a zenoh session;
- ``process``: ``run_service``, a service as a whole process (signals, tuning, exit code);
- ``query``: ``query``, asking a queryable from a command-line tool.

Import from ``common.runtime``: every name a service or tool uses is here.
"""

from __future__ import annotations

# STACK_DUMP_SIGNAL, enable_stack_dumps and libc_malloc_trim live in common.process
# (the router uses them too); they stay importable from here, where services find them.
from common.process import STACK_DUMP_SIGNAL, enable_stack_dumps, libc_malloc_trim
from common.runtime.api import (
    MAX_MESSAGE_BYTES,
    MSGPACK,
    STATUS_PERIOD_S,
    Runtime,
    Service,
    Timer,
    _service_name,
    max_payload_bytes,
)
from common.runtime.base import WARN_INTERVAL_NS, _BaseRuntime
from common.runtime.process import STOP_TIMEOUT_S, run_service
from common.runtime.query import query
from common.runtime.zenoh import (
    DEFAULT_QUEUE_BYTES,
    DEFAULT_QUEUE_SIZE,
    TRIM_INTERVAL_NS,
    ZenohRuntime,
)

__all__ = [
    "DEFAULT_QUEUE_BYTES",
    "DEFAULT_QUEUE_SIZE",
    "MAX_MESSAGE_BYTES",
    "MSGPACK",
    "STACK_DUMP_SIGNAL",
    "STATUS_PERIOD_S",
    "STOP_TIMEOUT_S",
    "TRIM_INTERVAL_NS",
    "WARN_INTERVAL_NS",
    "Runtime",
    "Service",
    "Timer",
    "ZenohRuntime",
    # for the other runtimes (common.inprocess, bench/dora), not for services
    "_BaseRuntime",
    "_service_name",
    "enable_stack_dumps",
    "libc_malloc_trim",
    "max_payload_bytes",
    "query",
    "run_service",
]
