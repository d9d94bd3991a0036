"""``_BaseRuntime``: the bookkeeping every runtime shares, over a backend's raw operations.

Seq counters, message rates, rejections (a payload too long or failing ``decode``),
rate-limited warnings, the guard around handlers, and the ``Status`` message. A
backend (``ZenohRuntime``, ``InProcessBus``'s runtime, the dora benchmark's) implements
only ``_send``, ``_add_subscription``, ``_add_timer`` and ``_add_queryable``, and may
decode where a sample arrives (``_add_latest``).
"""

from __future__ import annotations

import logging
import threading
from abc import abstractmethod
from collections.abc import Callable
from typing import Any

from common import keys
from common.errors import MessageError
from common.messages import Message, Status, decode, encode
from common.runtime.api import M, Runtime, Timer, max_payload_bytes

log = logging.getLogger(__name__)

WARN_INTERVAL_NS = 1_000_000_000  # at most one warning line per key per second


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

    def _add_batched_subscription(
        self, key_expr: str, deliver: Callable[[str, bytes, int], None], max_delay_ns: int
    ) -> None:
        """As ``_add_subscription``, but ``deliver`` may run up to ``max_delay_ns`` after
        the sample came (so that one wake-up of the service thread serves several). By
        default at once, which is within any bound."""
        self._add_subscription(key_expr, deliver)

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

    def subscribe_raw(
        self, key_expr: str, handler: Callable[[str, bytes, int], None], *, max_delay_s: float = 0.0
    ) -> None:
        if not 0.0 <= max_delay_s <= 1.0:
            raise ValueError(f"max_delay_s = {max_delay_s!r}: must be in [0, 1]")

        def deliver(full_key: str, payload: bytes, recv_ns: int) -> None:
            label = self._label(full_key)
            self._count(self._in, label)
            self._guard(label, handler, full_key, payload, recv_ns)

        if max_delay_s > 0:
            self._add_batched_subscription(key_expr, deliver, round(max_delay_s * 1e9))
        else:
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
