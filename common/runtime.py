"""The one thing a service talks to: publish, subscribe, timers, queryables, status.

A service is an object with ``attach(rt)`` (register its subscriptions, timers and
queryables) and ``close()`` (leave the device safe). It never touches zenoh: it gets
a ``Runtime``. Handlers, timers, queryable handlers and ``call_soon`` work all run
on one service thread, one at a time, so a service needs no locks.

Two implementations keep the same behaviour, the bookkeeping being shared here in
``_BaseRuntime``:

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
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import heapq
import itertools
import logging
import os
import signal
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType
from typing import Any, Protocol, TypeVar

import zenoh

from common import keys
from common.errors import ConfigError, DeviceError, DeviceTimeoutError, MessageError
from common.messages import MAX_FRAME_PIXELS, Frame, Message, Status, decode, encode
from common.process import STACK_DUMP_SIGNAL, enable_stack_dumps, libc_malloc_trim
from common.transport import zenoh_config_from_args
from common.tuning import tuned, tuning_settings

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

MSGPACK = "application/msgpack"
STATUS_PERIOD_S = 1.0
WARN_INTERVAL_NS = 1_000_000_000  # at most one warning line per key per second
DEFAULT_QUEUE_SIZE = 1024
DEFAULT_QUEUE_BYTES = 64 * 1024 * 1024  # four of the largest frames a Frame allows
MAX_MESSAGE_BYTES = 1024 * 1024  # any message but a Frame: a Wrench is some 150 bytes
TRIM_INTERVAL_NS = 5_000_000_000  # malloc_trim at idle at most this often
STOP_TIMEOUT_S = 2.0


class Service(Protocol):
    """What ``run_service`` and ``InProcessBus.add`` run. ``name`` is optional."""

    def attach(self, rt: Runtime) -> None: ...

    def close(self) -> None: ...


@dataclass(eq=False)
class Timer:
    """Handle of a timer from ``every`` or ``call_later``; ``cancel()`` stops it."""

    period_ns: int | None  # None: one-shot
    fn: Callable[[], None]
    cancelled: bool = False

    def cancel(self) -> None:
        """Stop the timer; a call already running finishes. Safe from any thread."""
        self.cancelled = True


def max_payload_bytes(cls: type[Message]) -> int:
    """The longest payload of ``cls`` a subscription reads: a Frame of
    ``MAX_FRAME_PIXELS`` and its fields, else ``MAX_MESSAGE_BYTES``. A longer one is
    rejected before it is copied out of zenoh or unpacked (msgpack would build a
    Python object for each element of a huge list first, and only then would the
    length be found wrong)."""
    return MAX_FRAME_PIXELS + MAX_MESSAGE_BYTES if issubclass(cls, Frame) else MAX_MESSAGE_BYTES


class Runtime(ABC):
    """The interface of docs/INTERFACES.md. Keys are relative to the rig unless named
    ``full_key``/``key_expr``."""

    rig: str
    service: str

    @abstractmethod
    def now_ns(self) -> int:
        """CLOCK_REALTIME in ns (simulated on the in-process bus)."""

    @abstractmethod
    def publish(self, key: str, msg: Message) -> None:
        """Publish ``msg`` on ``slipgrip/<rig>/<key>``; sets ``msg.seq`` (0, 1, ... per key).
        ``msg.stamp_ns`` is left as the caller set it. Raises MessageError if ``msg``
        is not valid (see common.messages)."""

    @abstractmethod
    def subscribe(self, key: str, cls: type[M], handler: Callable[[M], None]) -> None:
        """Call ``handler(msg)`` on the service thread for each valid ``cls`` on ``key``
        (a key expression relative to the rig; wildcards allowed). Bad payloads are
        counted in ``rejected``, logged (rate-limited) and dropped."""

    @abstractmethod
    def subscribe_latest(self, key: str, cls: type[M]) -> Callable[[], tuple[M, int] | None]:
        """Keep the newest ``cls`` on ``key``; returns ``latest()`` -> (message, receive
        ns) of the newest sample, or None before any (or while the newest is bad).
        Nothing runs on the service thread per sample: for a key faster than its reader
        needs (the 500 Hz truth a 25 fps camera renders). Every sample is decoded where
        it arrives (ZenohRuntime: on zenoh's thread), so every bad payload is counted in
        ``rejected``, also one a newer sample replaces before ``latest()`` is called;
        only the newest decoded message is kept."""

    @abstractmethod
    def subscribe_raw(self, key_expr: str, handler: Callable[[str, bytes, int], None]) -> None:
        """Call ``handler(full_key, payload, recv_ns)`` for every sample on the *full*
        key expression ``key_expr`` (e.g. ``slipgrip/rig0/**``); no decoding."""

    @abstractmethod
    def publish_raw(self, full_key: str, payload: bytes) -> None:
        """Publish ``payload`` as is on ``full_key`` (replay), encoding application/msgpack."""

    @abstractmethod
    def every(self, period_s: float, fn: Callable[[], None]) -> Timer:
        """Call ``fn()`` every ``period_s`` s on the service thread, first at now + period.
        Raises ValueError if ``period_s`` <= 0."""

    @abstractmethod
    def call_later(self, delay_s: float, fn: Callable[[], None]) -> Timer:
        """Call ``fn()`` once, ``delay_s`` s from now (>= 0), on the service thread."""

    @abstractmethod
    def queryable(self, key: str, handler: Callable[[bytes | None], bytes]) -> None:
        """Answer queries on ``key``: ``handler(payload or None) -> reply bytes`` runs on
        the service thread; if it raises, the querier gets an error reply."""

    @abstractmethod
    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn()`` on the service thread as soon as possible. Safe from any thread:
        this is how a device thread hands data to the service."""

    @abstractmethod
    def report_error(self, text: str) -> None:
        """Record ``text`` as ``last_error`` in the Status (and log it at WARNING)."""

    @abstractmethod
    def request_stop(self, exit_code: int = 0) -> None:
        """Ask the runtime to stop: the loop ends, the service is closed. Safe from any
        thread and from a signal handler."""


class _BaseRuntime(Runtime):
    """Bookkeeping shared by both runtimes: seq counters, rates, rejections, status,
    decode-then-dispatch. A backend implements only the raw operations below."""

    def __init__(
        self, service: str, rig: str, *, status_period_s: float | None, raise_errors: bool
    ) -> None:
        keys.status_key(service)  # validates the name
        self.rig = rig
        self.service = service
        self._prefix = keys.prefix(rig) + "/"
        self._raise_errors = raise_errors
        self._status_period_s = status_period_s
        self._lock = threading.RLock()
        self._seq: dict[str, int] = {}
        self._out: dict[str, int] = {}
        self._in: dict[str, int] = {}
        self._rates_since_ns: int | None = None
        self._rejected = 0
        self._dropped = 0
        self._last_error: str | None = None
        self._warned_ns: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        self._stop_requested = False
        self._exit_code = 0

    # -- raw operations of a backend

    @abstractmethod
    def _send(self, full_key: str, payload: bytes) -> None: ...

    @abstractmethod
    def _add_subscription(self, key_expr: str, deliver: Callable[[str, bytes, int], None]) -> None:
        """Arrange for ``deliver(full_key, payload, recv_ns)`` to run on the service thread."""

    @abstractmethod
    def _add_timer(self, timer: Timer, first_delay_ns: int) -> None: ...

    @abstractmethod
    def _add_queryable(self, full_key: str, handler: Callable[[bytes | None], bytes]) -> None: ...

    # -- public state

    @property
    def rejected(self) -> int:
        """Payloads rejected since start."""
        return self._rejected

    @property
    def dropped(self) -> int:
        """Work items dropped because the service thread fell behind (zenoh runtime)."""
        return self._dropped

    @property
    def last_error(self) -> str | None:
        return self._last_error

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    @property
    def exit_code(self) -> int:
        return self._exit_code

    # -- the interface

    def _label(self, full_key: str) -> str:
        return full_key[len(self._prefix) :] if full_key.startswith(self._prefix) else full_key

    def publish(self, key: str, msg: Message) -> None:
        full = keys.full_key(self.rig, key)
        with self._lock:
            seq = self._seq.get(key, 0)
            msg.seq = seq
            payload = encode(msg)  # raises MessageError before the counter moves
            self._seq[key] = seq + 1
        self._send(full, payload)
        self._count(self._out, key)

    def publish_raw(self, full_key: str, payload: bytes) -> None:
        self._send(full_key, payload)
        self._count(self._out, self._label(full_key))

    def subscribe(self, key: str, cls: type[M], handler: Callable[[M], None]) -> None:
        limit = max_payload_bytes(cls)

        def deliver(full_key: str, payload: bytes, recv_ns: int) -> None:
            label = self._label(full_key)
            self._count(self._in, label)
            msg = self._screen(label, cls, limit, len(payload), lambda: payload)
            if msg is not None:
                self._guard(label, handler, msg)

        self._add_subscription(keys.full_key(self.rig, key), deliver)

    def _screen(
        self, label: str, cls: type[M], limit: int, size: int, read: Callable[[], bytes]
    ) -> M | None:
        """The message in the payload (``read()``, ``size`` bytes long), or None after
        counting it rejected: longer than ``limit``, or failing ``decode``. Safe from
        any thread."""
        if size > limit:
            self._reject(label, f"{cls.__name__}: payload of {size} bytes, over the {limit}-byte bound")
            return None
        try:
            return decode(read(), cls)
        except MessageError as err:
            self._reject(label, err.reason)
            return None

    def subscribe_latest(self, key: str, cls: type[M]) -> Callable[[], tuple[M, int] | None]:
        limit = max_payload_bytes(cls)
        newest: list[tuple[M, int] | None] = [None]  # swapped whole: thread-safe

        def store(full_key: str, size: int, read: Callable[[], bytes], recv_ns: int) -> None:
            label = self._label(full_key)
            self._count(self._in, label)
            msg = self._screen(label, cls, limit, size, read)  # a bad one counted here
            newest[0] = None if msg is None else (msg, recv_ns)

        def latest() -> tuple[M, int] | None:
            return newest[0]

        self._add_latest(keys.full_key(self.rig, key), store)
        return latest

    def _add_latest(self, key_expr: str, store: Callable[[str, int, Callable[[], bytes], int], None]) -> None:
        """Call ``store(full_key, size, read, recv_ns)`` for every sample (``read()`` its
        payload of ``size`` bytes), from any thread; by default as a subscription (a
        backend may call it where the sample arrives)."""

        def deliver(full_key: str, payload: bytes, recv_ns: int) -> None:
            store(full_key, len(payload), lambda: payload, recv_ns)

        self._add_subscription(key_expr, deliver)

    def subscribe_raw(self, key_expr: str, handler: Callable[[str, bytes, int], None]) -> None:
        def deliver(full_key: str, payload: bytes, recv_ns: int) -> None:
            label = self._label(full_key)
            self._count(self._in, label)
            self._guard(label, handler, full_key, payload, recv_ns)

        self._add_subscription(key_expr, deliver)

    def every(self, period_s: float, fn: Callable[[], None]) -> Timer:
        if not period_s > 0:
            raise ValueError(f"period_s = {period_s!r}: must be > 0")
        period_ns = max(1, round(period_s * 1e9))
        timer = Timer(period_ns, fn)
        self._add_timer(timer, period_ns)
        return timer

    def call_later(self, delay_s: float, fn: Callable[[], None]) -> Timer:
        if not delay_s >= 0:
            raise ValueError(f"delay_s = {delay_s!r}: must be >= 0")
        timer = Timer(None, fn)
        self._add_timer(timer, round(delay_s * 1e9))
        return timer

    def queryable(self, key: str, handler: Callable[[bytes | None], bytes]) -> None:
        self._add_queryable(keys.full_key(self.rig, key), handler)

    def report_error(self, text: str) -> None:
        self._last_error = text
        self._warn_limited("error", "%s: %s", self.service, text)

    def request_stop(self, exit_code: int = 0) -> None:
        # No logging here: this may run inside a signal handler.
        self._exit_code = self._exit_code or exit_code
        self._stop_requested = True

    # -- helpers for the backends

    def _count(self, table: dict[str, int], label: str) -> None:
        with self._lock:
            table[label] = table.get(label, 0) + 1

    def _reject(self, label: str, reason: str) -> None:
        with self._lock:  # zenoh's threads reject too (ZenohRuntime decodes there)
            self._rejected += 1
            self._last_error = f"{label}: {reason}"
        self._warn_limited(label, "rejected a message on %s: %s", label, reason)

    def _warn_limited(self, topic: str, fmt: str, *args: object, exc: bool = False) -> None:
        """Log at WARNING at most once per second per ``topic``; says how many were held back.
        Keeps two numbers per topic (the topics are keys and handler names, a bounded set)."""
        now = self.now_ns()
        with self._lock:
            last = self._warned_ns.get(topic)
            if last is not None and now - last < WARN_INTERVAL_NS:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return
            self._warned_ns[topic] = now
            held = self._suppressed.pop(topic, 0)
        if held:
            fmt += " (%s more in the last second)"
            args = (*args, held)
        log.warning(fmt, *args, exc_info=exc)

    def _guard(self, label: str, fn: Callable[..., None], *args: Any) -> None:
        """Run a handler; an exception is logged (rate-limited) and kept in last_error,
        or, on a runtime that raises errors (tests), re-raised. It is not a rejection:
        only a payload that fails decode is (a MessageError here is more likely the
        service's own bad publish, a bug to surface, not to count)."""
        try:
            fn(*args)
        except Exception as err:
            self._last_error = f"{label}: {type(err).__name__}: {err}"
            if self._raise_errors:
                raise
            self._warn_limited("handler " + label, "handler of %s failed", label, exc=True)

    def _run_timer(self, timer: Timer) -> None:
        name = getattr(timer.fn, "__qualname__", repr(timer.fn))
        self._guard("timer " + name, timer.fn)

    def _answer(self, handler: Callable[[bytes | None], bytes], payload: bytes | None) -> bytes:
        reply = handler(payload)
        if not isinstance(reply, bytes | bytearray | memoryview):
            raise TypeError(f"queryable handler returned {type(reply).__name__}, not bytes")
        return bytes(reply)

    def _start_status(self) -> None:
        self._rates_since_ns = self.now_ns()
        if self._status_period_s is not None:
            self.every(self._status_period_s, self._publish_status)

    def rates_hz(self) -> dict[str, float]:
        """Messages per second per ``out:``/``in:`` key since the previous call (or start);
        resets the counts. Keys seen once keep reporting (0.0 when silent)."""
        now = self.now_ns()
        with self._lock:
            since = self._rates_since_ns if self._rates_since_ns is not None else now
            elapsed_s = max(now - since, 1) / 1e9
            rates = {f"out:{k}": n / elapsed_s for k, n in self._out.items()}
            rates.update({f"in:{k}": n / elapsed_s for k, n in self._in.items()})
            self._out = dict.fromkeys(self._out, 0)
            self._in = dict.fromkeys(self._in, 0)
            self._rates_since_ns = now
        return rates

    def status(self) -> Status:
        """The Status message now (resets the rate counters)."""
        rates = self.rates_hz()
        own = f"out:{keys.status_key(self.service)}"
        rates.pop(own, None)
        return Status(
            stamp_ns=self.now_ns(),
            service=self.service,
            rates_hz=rates,
            rejected=self._rejected,
            last_error=self._last_error,
        )

    def _publish_status(self) -> None:
        self.publish(keys.status_key(self.service), self.status())


# ---------------------------------------------------------------------------- zenoh


class ZenohRuntime(_BaseRuntime):
    """A Runtime on a zenoh session, for a real process.

    Use as ``with ZenohRuntime(service, rig, config) as rt: service.attach(rt); rt.run()``.
    ``run()`` makes the calling thread the service thread until ``request_stop``.
    ``queue_size`` (items) and ``queue_bytes`` (payload bytes) bound the work waiting
    for the service thread; when either is full the oldest item is dropped, counted
    in ``dropped`` and logged. ``subscribe`` decodes on zenoh's thread, so a bad
    payload is counted at once and takes no room in the queue: a flood of them drops
    no good message and no count.
    """

    def __init__(
        self,
        service: str,
        rig: str,
        config: zenoh.Config,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        status_period_s: float | None = STATUS_PERIOD_S,
        raise_errors: bool = False,
    ) -> None:
        super().__init__(service, rig, status_period_s=status_period_s, raise_errors=raise_errors)
        if queue_size < 1:
            raise ValueError(f"queue_size = {queue_size}: must be >= 1")
        if queue_bytes < 1:
            raise ValueError(f"queue_bytes = {queue_bytes}: must be >= 1")
        self._config = config
        # (monotonic ns when it arrived, payload bytes, fn, args): work runs in arrival
        # order with the timers
        self._queue: deque[tuple[int, int, Callable[..., None], tuple[Any, ...]]] = deque()
        self._queue_size = queue_size
        self._queue_bytes = queue_bytes
        self._queued_bytes = 0
        self._malloc_trim: Callable[[int], int] | None = None  # see trim_memory_when_idle
        self._trimmed_ns = 0
        self._cond = threading.Condition(self._lock)
        self._timers: list[tuple[int, int, Timer]] = []
        self._order = itertools.count()
        self._session: zenoh.Session | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []
        self._encoding = zenoh.Encoding(MSGPACK)
        self._gc_thresholds: tuple[int, int, int] | None = None  # see collect_garbage_when_idle

    # -- lifecycle

    def open(self) -> ZenohRuntime:
        """Open the session and start the status timer (the liveliness token is declared
        by ``run()``, once the service has attached). Raises ConfigError if zenoh cannot
        open (e.g. the listen port is taken)."""
        if self._session is not None:
            return self
        try:
            self._session = zenoh.open(self._config)
        except Exception as err:  # zenoh.ZError: bad endpoint, port in use...
            raise ConfigError(f"cannot open the zenoh session: {err}") from err
        self._start_status()
        log.info("%s up on rig %s (zenoh id %s)", self.service, self.rig, self._session.zid())
        return self

    @property
    def session(self) -> zenoh.Session:
        """The zenoh session; raises RuntimeError before ``open()``."""
        if self._session is None:
            raise RuntimeError("the runtime is not open: call open() or use it in a with block")
        return self._session

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent."""
        session, self._session = self._session, None
        if session is None:
            return
        for entity in [self._token, *self._publishers.values(), *self._declared]:
            if entity is not None:
                entity.undeclare()
        self._token = None
        self._publishers.clear()
        self._declared.clear()
        session.close()
        with self._cond:
            self._queue.clear()

    def __enter__(self) -> ZenohRuntime:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def now_ns(self) -> int:
        return time.time_ns()

    # -- the service thread

    def _enqueue(self, fn: Callable[..., None], *args: Any, size: int = 0) -> None:
        """From any thread (zenoh's included): never blocks for long. ``size`` is the
        payload bytes the item holds (an item larger than the byte bound still goes
        into an empty queue)."""
        overflow = False
        with self._cond:
            while self._queue and (
                len(self._queue) >= self._queue_size or self._queued_bytes + size > self._queue_bytes
            ):
                self._queued_bytes -= self._queue.popleft()[1]
                self._dropped += 1
                overflow = True
            self._queue.append((time.monotonic_ns(), size, fn, args))
            self._queued_bytes += size
            self._cond.notify()
        if overflow:
            self._last_error = f"service thread behind: dropped {self._dropped} work items so far"
            self._warn_limited(
                "queue", "%s: service thread behind, dropped %s work items so far", self.service, self._dropped
            )

    def call_soon(self, fn: Callable[[], None]) -> None:
        self._enqueue(self._guard, "call_soon", fn)

    def collect_garbage_when_idle(self) -> None:
        """Run Python's cyclic garbage collector only between work items, when the queue
        is empty (for a process whose one job is this service: ``run_service``).

        Left to itself the collector runs when allocations pass a threshold, which the
        work of a frame (the analysis, the messages) often does: measured in the
        estimator, about one collection a second, 0.05 to 0.6 ms each, several of them
        in the middle of a frame. What start-up built (the imports; numba's compiler
        alone is some 100,000 objects) lives as long as the process, so it is frozen
        out of the collector's generations first. The thresholds stay Python's; a queue
        that never empties still gets a collection at ten times the first one.
        """
        gc.collect()
        gc.freeze()
        self._gc_thresholds = gc.get_threshold()
        gc.disable()

    def trim_memory_when_idle(self) -> bool:
        """Hand the C allocator's free memory back to the system (glibc's
        ``malloc_trim(0)``) when the queue is empty, at most every
        ``TRIM_INTERVAL_NS`` (for a process whose one job is this service:
        ``run_service``). False, and nothing done, where the C library has no
        ``malloc_trim`` (not glibc).

        Why: a payload is copied out of zenoh on one of zenoh's threads, so glibc
        serves it from that thread's arena; what a burst of payloads freed stays in
        those arenas, counted in the RSS, until something trims them (the figures
        are in docs/faults.md, "Bad input and memory"). Not only after a burst seen
        here: a device or writer thread may free its backlog long after. A trim
        costs little when there is nothing to hand back, more the more it hands back.
        """
        self._malloc_trim = libc_malloc_trim()
        return self._malloc_trim is not None

    def _trim_if_due(self) -> None:
        trim = self._malloc_trim
        if trim is None:
            return
        now = time.monotonic_ns()
        if now - self._trimmed_ns < TRIM_INTERVAL_NS:
            return
        trim(0)
        self._trimmed_ns = time.monotonic_ns()
        log.debug("%s: malloc_trim took %.2f ms", self.service, (self._trimmed_ns - now) / 1e6)

    def _collect_if_due(self, idle: bool) -> None:
        thresholds = self._gc_thresholds
        if thresholds is None:
            return
        counts = gc.get_count()
        if not idle and counts[0] < 10 * thresholds[0]:
            return
        for generation in (2, 1, 0):  # the oldest that is due, as Python picks it
            if counts[generation] > thresholds[generation]:
                gc.collect(generation)
                return

    def request_stop(self, exit_code: int = 0) -> None:
        super().request_stop(exit_code)
        with self._cond:
            self._cond.notify_all()

    def run(self) -> int:
        """Declare the liveliness token, then run handlers, timers and queued work on
        this thread until ``request_stop``; returns the exit code given to it (0 by default)."""
        session = self.session  # raises if not open
        if self._token is None:
            # Declared now, after attach(): "alive" means subscribed and running.
            self._token = session.liveliness().declare_token(keys.alive_key(self.rig, self.service))
        while not self._stop_requested:
            work: tuple[Callable[..., None], tuple[Any, ...]] | None = None
            idle = not self._queue  # a peek: work that just came waits
            self._collect_if_due(idle)
            if idle:
                self._trim_if_due()
            with self._cond:
                now = time.monotonic_ns()
                # A message that arrived before the next timer was due runs first: a
                # deadline timer must not overtake the very message it waits for.
                timer_due = bool(self._timers) and self._timers[0][0] <= now
                if self._queue and (not timer_due or self._queue[0][0] <= self._timers[0][0]):
                    _, size, fn, args = self._queue.popleft()
                    self._queued_bytes -= size
                    work = (fn, args)
                elif timer_due:
                    due, _, timer = heapq.heappop(self._timers)
                    if timer.cancelled:
                        continue
                    if timer.period_ns is not None:
                        nxt = due + timer.period_ns
                        if nxt <= now:  # fell behind: skip the missed ticks, no burst
                            nxt = now + timer.period_ns
                        heapq.heappush(self._timers, (nxt, next(self._order), timer))
                    work = (self._run_timer, (timer,))
                else:
                    wait_ns = self._timers[0][0] - now if self._timers else 200_000_000
                    self._cond.wait(min(wait_ns, 200_000_000) / 1e9)
                    continue
            fn, args = work
            fn(*args)
        return self._exit_code

    # -- raw operations

    def _send(self, full_key: str, payload: bytes) -> None:
        pub = self._publishers.get(full_key)
        if pub is None:
            with self._lock:  # publish() may come from a device thread too
                pub = self._publishers.get(full_key)
                if pub is None:
                    pub = self.session.declare_publisher(full_key, encoding=self._encoding)
                    self._publishers[full_key] = pub
        pub.put(payload)

    def subscribe(self, key: str, cls: type[M], handler: Callable[[M], None]) -> None:
        # Decoded here, on zenoh's thread: a rejection is counted at once and a bad
        # payload never waits in the queue (where a flood of them pushed out good
        # messages and the counts of the bad).
        limit = max_payload_bytes(cls)

        def on_sample(sample: zenoh.Sample) -> None:
            full_key = str(sample.key_expr)
            label = self._label(full_key)
            self._count(self._in, label)
            payload = sample.payload
            size = len(payload)
            msg = self._screen(label, cls, limit, size, payload.to_bytes)
            if msg is not None:
                self._enqueue(self._guard, label, handler, msg, size=size)

        self._declared.append(self.session.declare_subscriber(keys.full_key(self.rig, key), on_sample))

    def _add_subscription(self, key_expr: str, deliver: Callable[[str, bytes, int], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            recv_ns = time.time_ns()
            payload = sample.payload.to_bytes()
            self._enqueue(deliver, str(sample.key_expr), payload, recv_ns, size=len(payload))

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def _add_latest(self, key_expr: str, store: Callable[[str, int, Callable[[], bytes], int], None]) -> None:
        # decoded (or rejected) on zenoh's thread: no work queued, no wake-up of the
        # service thread, and an oversized payload is not copied out of zenoh
        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload
            store(str(sample.key_expr), len(payload), payload.to_bytes, time.time_ns())

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def _add_timer(self, timer: Timer, first_delay_ns: int) -> None:
        with self._cond:
            due = time.monotonic_ns() + first_delay_ns
            heapq.heappush(self._timers, (due, next(self._order), timer))
            self._cond.notify()

    def _add_queryable(self, full_key: str, handler: Callable[[bytes | None], bytes]) -> None:
        def on_query(query: zenoh.Query) -> None:
            # Replying later, from the service thread, is allowed: the query stays
            # open until drop().
            self._enqueue(self._guard, "query " + self._label(full_key), self._reply, query, full_key, handler)

        self._declared.append(self.session.declare_queryable(full_key, on_query))

    def _reply(self, query: zenoh.Query, full_key: str, handler: Callable[[bytes | None], bytes]) -> None:
        label = self._label(full_key)
        try:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = self._answer(handler, payload)
            except Exception as err:
                self._last_error = f"{label}: {type(err).__name__}: {err}"
                self._warn_limited("query " + label, "queryable %s failed", label, exc=True)
                query.reply_err(f"{type(err).__name__}: {err}".encode())
                return
            query.reply(full_key, reply, encoding=self._encoding)
        finally:
            query.drop()


# ---------------------------------------------------------------------------- processes


def _service_name(service: object, name: str | None) -> str:
    if name:
        return name
    attr = getattr(service, "name", None)
    if isinstance(attr, str) and attr:
        return attr
    cls = type(service).__name__
    return (cls[: -len("Service")] if cls.endswith("Service") and cls != "Service" else cls).lower()


def run_service(service: Service, args: argparse.Namespace, name: str | None = None) -> int:
    """Run ``service`` in this process from the flags of ``add_common_args``; the exit code.

    Opens a ZenohRuntime (the service name is ``name``, else ``service.name``, else the
    class name without "Service", lower-case), calls ``service.attach(rt)``, runs the
    service loop on this thread until SIGINT/SIGTERM or ``rt.request_stop()``, then
    calls ``service.close()`` and closes the session. The flags of
    ``common.tuning.add_tuning_args``, where the program has them, are applied for
    the service's lifetime; garbage collection and ``malloc_trim`` run at idle
    (``collect_garbage_when_idle``, ``trim_memory_when_idle``). Returns 0 on a clean stop, 2 on
    bad flags, 1 if attach/close raised (the error is logged); a second signal exits
    at once with 1.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=getattr(args, "log_level", "INFO"),
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        )
    service_name = _service_name(service, name)
    enable_stack_dumps()
    try:
        rt = ZenohRuntime(
            service_name,
            getattr(args, "rig", keys.DEFAULT_RIG),
            zenoh_config_from_args(args, default_user=service_name),  # its identity under --credentials
        )
    except (ConfigError, ValueError) as err:
        log.error("%s: %s", service_name, err)
        return 2

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if rt.stop_requested:
            os._exit(1)  # the operator insists: the clean stop is stuck
        rt.request_stop(0)

    try:
        tuning = tuning_settings(args)
    except ConfigError as err:
        log.error("%s: %s", service_name, err)
        return 2
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    held = contextlib.ExitStack()
    try:
        held.enter_context(tuned(tuning))  # before the session opens: zenoh's threads inherit it
        rt.open()
        try:
            service.attach(rt)
            rt.collect_garbage_when_idle()
            rt.trim_memory_when_idle()
            code = rt.run()
        except Exception:
            log.exception("%s failed", service_name)
            code = 1
        finally:
            try:
                service.close()
            except Exception:
                log.exception("%s: close() failed", service_name)
                code = 1
    except ConfigError as err:
        log.error("%s: %s", service_name, err)
        code = 2
    finally:
        rt.close()
        held.close()
        gc.enable()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("%s stopped (exit %s)", service_name, code)
    return code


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


# STACK_DUMP_SIGNAL, enable_stack_dumps and libc_malloc_trim live in common.process
# (the router uses them too); they stay importable from here, where services find them.
__all__ = [
    "STACK_DUMP_SIGNAL",
    "Runtime",
    "Service",
    "Timer",
    "ZenohRuntime",
    "run_service",
    "enable_stack_dumps",
    "libc_malloc_trim",
    "query",
]
