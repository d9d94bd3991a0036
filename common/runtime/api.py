"""What a service sees of a runtime: ``Runtime``, ``Service``, ``Timer``.

``Runtime`` is the interface of docs/INTERFACES.md, the one thing a service talks
to; ``Service`` is what the runtimes run (``attach(rt)``, ``close()``); ``Timer`` the
handle ``every`` and ``call_later`` return. Also the bound on a payload's length
(``max_payload_bytes``) and the wire's encoding, which every runtime shares.
No I/O here.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

from common.messages import MAX_FRAME_PIXELS, Frame, Message

M = TypeVar("M", bound=Message)

MSGPACK = "application/msgpack"
STATUS_PERIOD_S = 1.0
MAX_MESSAGE_BYTES = 1024 * 1024  # any message but a Frame: a Wrench is some 150 bytes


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
    def subscribe_raw(
        self, key_expr: str, handler: Callable[[str, bytes, int], None], *, max_delay_s: float = 0.0
    ) -> None:
        """Call ``handler(full_key, payload, recv_ns)`` for every sample on the *full*
        key expression ``key_expr`` (e.g. ``slipgrip/rig0/**``); no decoding.
        ``max_delay_s`` (0 to 1): the handler may run up to this long after the sample
        came, so that one wake-up of the service thread serves the samples of that
        while (for a subscriber that needs no low latency: the recorder); the order of
        the work is kept, and the samples count against the queue's bounds as any.
        ``recv_ns`` is when the sample came, not when the handler runs. Raises
        ValueError outside [0, 1]."""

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


def _service_name(service: object, name: str | None) -> str:
    """The name a service runs under: ``name``, else ``service.name``, else its class
    name without "Service", lower-case (``run_service`` and ``InProcessBus.add``)."""
    if name:
        return name
    attr = getattr(service, "name", None)
    if isinstance(attr, str) and attr:
        return attr
    cls = type(service).__name__
    return (cls[: -len("Service")] if cls.endswith("Service") and cls != "Service" else cls).lower()
