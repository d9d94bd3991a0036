"""``ZenohRuntime``: the Runtime of a real process, on a zenoh session.

Zenoh callbacks decode a sample (a bad one is rejected and counted there, and never
queued) and put the work into a queue bounded in items and in bytes (when full the
oldest item is dropped and counted); the thread that calls ``run()`` is the service
thread, where handlers, timers and queued work run one at a time between the
queue's idle moments, when garbage collection and ``malloc_trim`` run
(``collect_garbage_when_idle``, ``trim_memory_when_idle``).
"""

from __future__ import annotations

import gc
import heapq
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from common import keys
from common.errors import ConfigError
from common.process import libc_malloc_trim
from common.runtime.api import MSGPACK, STATUS_PERIOD_S, M, Timer, max_payload_bytes
from common.runtime.base import _BaseRuntime

log = logging.getLogger(__name__)

DEFAULT_QUEUE_SIZE = 1024
DEFAULT_QUEUE_BYTES = 64 * 1024 * 1024  # four of the largest frames a Frame allows
TRIM_INTERVAL_NS = 5_000_000_000  # malloc_trim at idle at most this often
_NEVER_NS = 1 << 63  # _serve_by_ns of an empty queue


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
        # monotonic ns by which the service thread must take up the queue: the earliest
        # (arrival + allowed delay) of the items queued since it was last empty. The
        # service thread is notified only when this moves earlier, so a burst, or the
        # samples of a subscription that may wait (subscribe_raw's max_delay_s), cost
        # one wake-up, not one each.
        self._serve_by_ns = _NEVER_NS
        self._malloc_trim: Callable[[int], int] | None = None  # see trim_memory_when_idle
        self._trimmed_ns = 0
        # The service thread sleeps on _bell (held, so that acquiring it waits) with
        # _sleeping set; whoever gives it work under _lock finds _sleeping, clears it and
        # releases _bell once: a Condition's hand-off without its waiter lock made and
        # queued at each wait (bench/handoff_cpu.py).
        self._bell = threading.Lock()
        self._bell.acquire()
        self._sleeping = False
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
        with self._lock:
            self._queue.clear()
            self._serve_by_ns = _NEVER_NS

    def __enter__(self) -> ZenohRuntime:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def now_ns(self) -> int:
        return time.time_ns()

    # -- the service thread

    def _enqueue(self, fn: Callable[..., None], *args: Any, size: int = 0, delay_ns: int = 0) -> None:
        """From any thread (zenoh's included): never blocks for long. ``size`` is the
        payload bytes the item holds (an item larger than the byte bound still goes
        into an empty queue). ``delay_ns``: the item may wait this long for the service
        thread (which then takes up everything queued, in order)."""
        overflow = False
        with self._lock:
            queue = self._queue
            while queue and (len(queue) >= self._queue_size or self._queued_bytes + size > self._queue_bytes):
                self._queued_bytes -= queue.popleft()[1]
                self._dropped += 1
                overflow = True
            now = time.monotonic_ns()
            queue.append((now, size, fn, args))
            self._queued_bytes += size
            if now + delay_ns < self._serve_by_ns:
                self._serve_by_ns = now + delay_ns
                self._wake()  # else the service thread is busy, or wakes by then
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
        What it cannot give back: the free top of a thread's arena (glibc trims only
        the main arena's top; a thread arena's shrinks at a free past the trim
        threshold, which glibc raises after large blocks are freed): the recorder
        pins that threshold (``common.process.pin_malloc_thresholds``).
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

    def _wake(self) -> None:
        """Wake the service thread if it sleeps; under ``_lock``."""
        if self._sleeping:
            self._sleeping = False
            self._bell.release()

    def _sleep(self, timeout_s: float) -> None:
        """Wait for ``_wake`` or ``timeout_s``; called with ``_lock`` held once, which is
        released while waiting and held again on return."""
        self._sleeping = True
        self._lock.release()
        try:
            self._bell.acquire(True, timeout_s)
        finally:
            self._lock.acquire()
            self._sleeping = False
            self._bell.acquire(False)  # a wake that came after the timeout: taken back

    def request_stop(self, exit_code: int = 0) -> None:
        super().request_stop(exit_code)
        with self._lock:  # an RLock: also from a signal handler on the service thread
            self._wake()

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
            with self._lock:
                now = time.monotonic_ns()
                queue = self._queue
                # A message that arrived before the next timer was due runs first: a
                # deadline timer must not overtake the very message it waits for.
                timer_due = bool(self._timers) and self._timers[0][0] <= now
                if queue and (
                    queue[0][0] <= self._timers[0][0] if timer_due else now >= self._serve_by_ns
                ):
                    _, size, fn, args = queue.popleft()
                    self._queued_bytes -= size
                    if not queue:
                        self._serve_by_ns = _NEVER_NS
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
                    if queue:  # samples that may wait: until the first of them may not
                        wait_ns = min(wait_ns, self._serve_by_ns - now)
                    self._sleep(min(wait_ns, 200_000_000) / 1e9)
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
        self._add_batched_subscription(key_expr, deliver, 0)

    def _add_batched_subscription(
        self, key_expr: str, deliver: Callable[[str, bytes, int], None], max_delay_ns: int
    ) -> None:
        # A sample queued with a delay wakes the service thread only if nothing queued
        # before it already will: at 2,000 samples a second and 20 ms, some 50 wake-ups
        # instead of 2,000 (and the queue's bounds and drop count as for any item).
        enqueue = self._enqueue

        def on_sample(sample: zenoh.Sample) -> None:
            recv_ns = time.time_ns()
            payload = sample.payload.to_bytes()
            enqueue(deliver, str(sample.key_expr), payload, recv_ns, size=len(payload), delay_ns=max_delay_ns)

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def _add_latest(self, key_expr: str, store: Callable[[str, int, Callable[[], bytes], int], None]) -> None:
        # decoded (or rejected) on zenoh's thread: no work queued, no wake-up of the
        # service thread, and an oversized payload is not copied out of zenoh
        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload
            store(str(sample.key_expr), len(payload), payload.to_bytes, time.time_ns())

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def _add_timer(self, timer: Timer, first_delay_ns: int) -> None:
        with self._lock:
            due = time.monotonic_ns() + first_delay_ns
            heapq.heappush(self._timers, (due, next(self._order), timer))
            self._wake()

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
