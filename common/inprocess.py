"""An in-memory bus on a simulated clock: the Runtime interface without a network.

``InProcessBus(start_ns=...)`` holds one event heap ordered by (time_ns, insertion
order), so a run is deterministic: the same services fed the same inputs produce the
same messages, in the same order, at the same simulated times. ``bus.runtime(name)``
(or ``bus.add(service)``) gives a service its Runtime; ``run_until``, ``run_for`` and
``step`` advance the clock, as fast as the handlers run.

Payloads go through ``encode``/``decode`` as on the wire, so a bad payload takes the
same path (counted in ``rejected``, logged) as it does on zenoh. A publication reaches
every matching subscription, the publisher's own included (as zenoh does), at
now + ``latency_ns``. Each runtime publishes its Status every simulated second.
"""

from __future__ import annotations

import heapq
import itertools
import threading
from collections.abc import Callable

from common import keys
from common.errors import DeviceError, DeviceTimeoutError
from common.runtime import STATUS_PERIOD_S, Service, Timer, _BaseRuntime, _service_name

DEFAULT_START_NS = 1_767_225_600 * 1_000_000_000  # 2026-01-01T00:00:00Z


class InProcessRuntime(_BaseRuntime):
    """The Runtime a service gets on an InProcessBus (make it with ``bus.runtime``)."""

    def __init__(
        self, bus: InProcessBus, service: str, rig: str, status_period_s: float | None, raise_errors: bool
    ) -> None:
        super().__init__(service, rig, status_period_s=status_period_s, raise_errors=raise_errors)
        self._bus = bus
        self.closed = False

    def now_ns(self) -> int:
        return self._bus.now_ns

    def _send(self, full_key: str, payload: bytes) -> None:
        self._bus._publish(full_key, payload)

    def _add_subscription(self, key_expr: str, deliver: Callable[[str, bytes, int], None]) -> None:
        keys.key_matches(key_expr, "x")  # raises ValueError on an unsupported expression now
        self._bus._subscriptions.append((self, key_expr, deliver))

    def _add_timer(self, timer: Timer, first_delay_ns: int) -> None:
        self._bus._schedule(self._bus.now_ns + first_delay_ns, self, lambda: self._fire(timer), timer=True)

    def _fire(self, timer: Timer) -> None:
        if timer.cancelled:
            return
        if timer.period_ns is not None:
            # Re-arm first, so a timer that cancels itself or raises stays well-defined.
            self._bus._schedule(self._bus.now_ns + timer.period_ns, self, lambda: self._fire(timer), timer=True)
        self._run_timer(timer)

    def _add_queryable(self, full_key: str, handler: Callable[[bytes | None], bytes]) -> None:
        if full_key in self._bus._queryables:
            raise ValueError(f"a queryable is already declared on {full_key}")
        self._bus._queryables[full_key] = (self, handler)

    def call_soon(self, fn: Callable[[], None]) -> None:
        self._bus._schedule(None, self, lambda: self._guard("call_soon", fn))

    def request_stop(self, exit_code: int = 0) -> None:
        super().request_stop(exit_code)
        self._bus._stopping.append(self)


class InProcessBus:
    """The in-memory bus; see the module docstring.

    ``raise_errors``: a handler that raises (anything but MessageError) makes
    ``run_until``/``step`` raise, so a test sees the bug; with False the error is
    logged and kept in ``last_error``, as on zenoh. ``status_period_s`` None: no Status.
    """

    def __init__(
        self,
        start_ns: int = DEFAULT_START_NS,
        *,
        latency_ns: int = 0,
        raise_errors: bool = True,
        status_period_s: float | None = STATUS_PERIOD_S,
    ) -> None:
        if start_ns < 0 or latency_ns < 0:
            raise ValueError(f"start_ns = {start_ns}, latency_ns = {latency_ns}: must be >= 0")
        self._now_ns = start_ns
        self.latency_ns = latency_ns
        self._raise_errors = raise_errors
        self._status_period_s = status_period_s
        self._heap: list[tuple[int, int, int, InProcessRuntime, Callable[[], None]]] = []
        self._order = itertools.count()
        self._lock = threading.Lock()
        self._subscriptions: list[tuple[InProcessRuntime, str, Callable[[str, bytes, int], None]]] = []
        self._match_cache: dict[tuple[str, str], bool] = {}
        self._queryables: dict[str, tuple[InProcessRuntime, Callable[[bytes | None], bytes]]] = {}
        self._runtimes: list[InProcessRuntime] = []
        self._services: dict[int, Service] = {}  # id(runtime) -> service added with add()
        self._stopping: list[InProcessRuntime] = []

    @property
    def now_ns(self) -> int:
        """The simulated CLOCK_REALTIME, ns."""
        return self._now_ns

    @property
    def pending(self) -> int:
        """Events waiting in the heap."""
        return len(self._heap)

    def runtime(self, service: str, rig: str = keys.DEFAULT_RIG) -> InProcessRuntime:
        """A new Runtime named ``service`` on ``rig``; its Status timer starts now."""
        rt = InProcessRuntime(self, service, rig, self._status_period_s, self._raise_errors)
        self._runtimes.append(rt)
        rt._start_status()
        return rt

    def add(self, service: Service, name: str | None = None, rig: str = keys.DEFAULT_RIG) -> InProcessRuntime:
        """Give ``service`` a runtime and call ``service.attach(rt)``; ``close()`` of the
        bus (or ``rt.request_stop()``) calls ``service.close()``."""
        rt = self.runtime(_service_name(service, name), rig)
        self._services[id(rt)] = service
        service.attach(rt)
        return rt

    # -- the clock

    def step(self) -> bool:
        """Run the next event (advancing the clock to it); False if there is none."""
        self._close_stopping()  # a stop requested from outside an event
        with self._lock:
            if not self._heap:
                return False
            t_ns, _, _, rt, fn = heapq.heappop(self._heap)
        self._now_ns = max(self._now_ns, t_ns)
        if not rt.closed:
            try:
                fn()
            finally:
                self._close_stopping()
        return True

    def run_until(self, t_ns: int) -> None:
        """Run every event due at or before ``t_ns``, then set the clock to ``t_ns``.
        Raises ValueError if ``t_ns`` is in the past."""
        if t_ns < self._now_ns:
            raise ValueError(f"t_ns = {t_ns} is before now ({self._now_ns})")
        while True:
            with self._lock:
                if not self._heap or self._heap[0][0] > t_ns:
                    break
            self.step()
        self._now_ns = t_ns

    def run_for(self, seconds: float) -> None:
        """``run_until(now + seconds)``."""
        if not seconds >= 0:
            raise ValueError(f"seconds = {seconds!r}: must be >= 0")
        self.run_until(self._now_ns + round(seconds * 1e9))

    # -- queries from a test or a scenario

    def query(self, key: str, payload: bytes | None = None, *, rig: str = keys.DEFAULT_RIG) -> bytes:
        """Ask the queryable on ``key`` (relative to ``rig``, or full); its reply bytes.

        The handler runs now, synchronously. Raises DeviceTimeoutError if no queryable
        is declared there and DeviceError (from the handler's exception) if it raises,
        as ``common.runtime.query`` does on zenoh.
        """
        full = key if key.startswith(keys.ROOT + "/") else keys.full_key(rig, key)
        entry = self._queryables.get(full)
        if entry is None or entry[0].closed:
            raise DeviceTimeoutError(f"no queryable on {full}")
        rt, handler = entry
        try:
            return rt._answer(handler, payload)
        except Exception as err:
            raise DeviceError(f"{full} replied with an error: {type(err).__name__}: {err}") from err
        finally:
            self._close_stopping()  # a handler that asked to stop is closed once it returns

    def close(self) -> None:
        """Close every service added with ``add`` (last added first) and every runtime."""
        for rt in reversed(self._runtimes):
            self._close_runtime(rt)

    def __enter__(self) -> InProcessBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals

    def _schedule(
        self, t_ns: int | None, rt: InProcessRuntime, fn: Callable[[], None], timer: bool = False
    ) -> None:
        """Queue ``fn`` at ``t_ns`` (now if None). At equal times messages and call_soon
        work run before timers, as on ZenohRuntime: no deadline timer overtakes the
        message it waits for."""
        with self._lock:
            when = self._now_ns if t_ns is None else t_ns
            heapq.heappush(self._heap, (when, int(timer), next(self._order), rt, fn))

    def _matches(self, expr: str, key: str) -> bool:
        hit = self._match_cache.get((expr, key))
        if hit is None:
            hit = self._match_cache[(expr, key)] = keys.key_matches(expr, key)
        return hit

    def _publish(self, full_key: str, payload: bytes) -> None:
        t_ns = self._now_ns + self.latency_ns
        for rt, expr, deliver in self._subscriptions:
            if not rt.closed and self._matches(expr, full_key):
                self._schedule(t_ns, rt, self._delivery(deliver, full_key, payload, t_ns))

    @staticmethod
    def _delivery(
        deliver: Callable[[str, bytes, int], None], full_key: str, payload: bytes, t_ns: int
    ) -> Callable[[], None]:
        return lambda: deliver(full_key, payload, t_ns)

    def _close_stopping(self) -> None:
        while self._stopping:
            self._close_runtime(self._stopping.pop(0))

    def _close_runtime(self, rt: InProcessRuntime) -> None:
        if rt.closed:
            return
        rt.closed = True
        service = self._services.pop(id(rt), None)
        if service is not None:
            service.close()
