"""``slipgrip replay FILE.mcap``: publish a recording's messages on their keys, in time.

Each message goes out on its key (after ``--remap``), with the payload exactly
as recorded, at its original log-time offset divided by ``--rate``. A reader
thread decompresses ahead into a bounded queue, so the publishing thread only
sleeps and publishes; times are absolute from the start of a pass, so sleep
errors do not add up. With ``--loop`` the recording starts again right after
its last message, until SIGINT/SIGTERM. A progress line goes to stderr.
``motor/current_cmd`` is left out unless ``--allow-commands``: a replay onto a
live rig must not drive its motor by surprise.

Replaying ``camera/frame`` and ``force/wrench`` into a running estimator is how
a changed estimator is tried on a real experiment:

    slipgrip replay run.mcap --keys 'slipgrip/*/camera/frame' --keys 'slipgrip/*/force/wrench'
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, TextIO

from common import keys
from common.runtime import run_service
from common.settings import add_args, from_args, setting
from common.transport import add_common_args
from services.recorder.mcapio import (
    RecordedMessage,
    RecordingError,
    iter_messages,
    key_filter,
    recording_path,
)

log = logging.getLogger(__name__)

SERVICE = "replay"
# Keys that move hardware: a replay onto a live rig must not drive its motor
# unless asked to (--allow-commands).
COMMAND_SUFFIXES = ("/motor/current_cmd",)
LINGER_S = 0.3  # after the last message, before the session closes
PREFETCH_BYTES = 64 * 1024 * 1024  # payload bytes the reader may hold ahead
LATE_BIN_NS = 100_000  # lateness histogram: 0.1 ms bins...
LATE_BINS = 100  # ...up to 10 ms
_END = object()


def parse_remap(text: str) -> tuple[str, str]:
    """``OLD=NEW`` as a pair of key prefixes. Raises ValueError on a malformed rule."""
    old, sep, new = text.partition("=")
    old, new = old.strip().rstrip("/"), new.strip().rstrip("/")
    if not sep or not old or not new:
        raise ValueError(f"--remap {text!r}: expected OLD=NEW, e.g. slipgrip/rig0=slipgrip/rig1")
    if any(c in old + new for c in "*$?#"):
        raise ValueError(f"--remap {text!r}: prefixes are plain keys, no wildcards")
    return old, new


def remap_key(key: str, remaps: list[tuple[str, str]]) -> str:
    """``key`` with the first matching prefix replaced (whole chunks only).

    ``slipgrip/rig0=slipgrip/rig1`` maps ``slipgrip/rig0/force/wrench`` to
    ``slipgrip/rig1/force/wrench`` but leaves ``slipgrip/rig00/...`` alone.
    """
    for old, new in remaps:
        if key == old:
            return new
        if key.startswith(old + "/"):
            return new + key[len(old):]
    return key


@dataclass
class ReplaySettings:
    """What to replay and how fast."""

    path: str
    rate: float = setting(1.0, "speed factor")
    loop: bool = setting(False, "start again at the end, until stopped")
    keys: list[str] = setting(  # zenoh key expressions; empty: every key
        default_factory=list, help="only keys matching this zenoh key expression",
        metavar="EXPR", show="every key")
    start_offset_s: float = setting(0.0, "skip the first S seconds of the recording",
                                    name="start-offset", metavar="S")
    remaps: list[tuple[str, str]] = setting(
        default_factory=list, help="publish keys under prefix OLD under NEW instead, e.g. "
        "slipgrip/rig0=slipgrip/sim1", name="remap", metavar="OLD=NEW",
        convert=lambda texts: [parse_remap(text) for text in texts])
    prefetch_s: float = 2.0  # how far ahead of the publisher the reader decompresses
    allow_commands: bool = setting(  # drives a real motor!
        False, "replay motor/current_cmd too (left out by default: it drives a real motor)")

    def __post_init__(self) -> None:
        if not 1e-3 <= self.rate <= 1e4:
            raise ValueError(f"--rate {self.rate}: must be in [0.001, 10000]")
        if self.start_offset_s < 0:
            raise ValueError(f"--start-offset {self.start_offset_s}: must be >= 0 s")

    def wanted(self) -> Callable[[str], bool]:
        """Predicate on recorded (not remapped) keys: ``keys`` (all when empty),
        without motor commands unless ``allow_commands``."""
        filters = [key_filter(expr) for expr in self.keys]

        def wanted(key: str) -> bool:
            if not self.allow_commands and key.endswith(COMMAND_SUFFIXES):
                return False
            return not filters or any(f(key) for f in filters)

        return wanted


def schedule(settings: ReplaySettings) -> Iterator[tuple[int, RecordedMessage]]:
    """One pass over the recording: ``(due_ns, message)``, due_ns from the start of the pass.

    ``due_ns`` is the message's log time after the first kept one (the start
    offset counts from the first message of the file), divided by the rate.
    Raises RecordingError if the file cannot be read.
    """
    wanted = settings.wanted()
    offset_ns = round(settings.start_offset_s * 1e9)
    t_file0: int | None = None
    t_pass0: int | None = None
    for msg in iter_messages(recording_path(settings.path)):
        if t_file0 is None:
            t_file0 = msg.log_time_ns
        if msg.log_time_ns - t_file0 < offset_ns or not wanted(msg.key):
            continue
        if t_pass0 is None:
            t_pass0 = msg.log_time_ns
        yield round((msg.log_time_ns - t_pass0) / settings.rate), msg


@dataclass
class ReplayProgress:
    """Counters of a replay, read by the progress line and the tests."""

    published: int = 0
    passes: int = 0
    late_ns_max: int = 0
    position_s: float = 0.0  # recording time of the last message, from the start of the pass
    finished: bool = False
    error: str | None = None
    # how late each publish was against its due time: counts per 0.1 ms bin, the
    # last bin holding everything from 10 ms on
    late_hist: list[int] = field(default_factory=lambda: [0] * (LATE_BINS + 1))

    def add_late(self, late_ns: int) -> None:
        self.late_ns_max = max(self.late_ns_max, late_ns)
        self.late_hist[min(max(late_ns, 0) // LATE_BIN_NS, LATE_BINS)] += 1

    def late_percentile_ms(self, q: float) -> float:
        """Upper edge (ms) of the bin holding the q-th percentile of lateness."""
        total = sum(self.late_hist)
        if total == 0:
            return 0.0
        rank, seen = q / 100 * total, 0
        for i, n in enumerate(self.late_hist):
            seen += n
            if seen >= rank:
                return (i + 1) * LATE_BIN_NS / 1e6
        return (LATE_BINS + 1) * LATE_BIN_NS / 1e6


class _Prefetch:
    """FIFO between the reader and the publisher, bounded in items and in bytes."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self._items: deque[tuple[Any, int]] = deque()
        self._bytes = 0
        self._max_items = max_items
        self._max_bytes = max_bytes
        self._cond = threading.Condition()

    def full(self) -> bool:
        with self._cond:
            return len(self._items) >= self._max_items or self._bytes >= self._max_bytes

    def put(self, item: Any, size: int, stop: threading.Event) -> bool:
        """Wait for room, then append; False if ``stop`` was set first."""
        with self._cond:
            while self._items and (
                len(self._items) >= self._max_items or self._bytes + size > self._max_bytes
            ):
                if stop.is_set():
                    return False
                self._cond.wait(0.1)
            self._items.append((item, size))
            self._bytes += size
            self._cond.notify_all()
            return True

    def get(self, timeout_s: float) -> Any:
        """The next item; raises queue.Empty after ``timeout_s``."""
        with self._cond:
            if not self._items and not self._cond.wait_for(lambda: bool(self._items), timeout_s):
                raise queue.Empty
            item, size = self._items.popleft()
            self._bytes -= size
            self._cond.notify_all()
            return item


class Replayer:
    """Publishes a recording through ``publish(full_key, payload)`` on its own thread.

    ``publish`` must be safe to call from that thread (a zenoh publisher is).
    ``on_done()`` is called from the thread when the replay ends by itself.
    """

    def __init__(
        self,
        settings: ReplaySettings,
        publish: Callable[[str, bytes], None],
        *,
        on_done: Callable[[], None] = lambda: None,
        progress_stream: TextIO | None = None,
    ) -> None:
        self.settings = settings
        self.progress = ReplayProgress()
        self._publish = publish
        self._on_done = on_done
        self._stop = threading.Event()
        self._progress_stream = progress_stream
        self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        # a reader thread decompressing chunks must not hold the GIL for the
        # default 5 ms while a message is due
        sys.setswitchinterval(0.0002)
        self._thread.start()

    def stop(self) -> None:
        """Ask the replay to stop; returns at once (``join`` waits)."""
        self._stop.set()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the end of the replay; True if it has ended."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _reader(self, out: _Prefetch) -> None:
        """Fill ``out`` with (due_ns, message), then _END (or the error text)."""
        try:
            for item in schedule(self.settings):
                if not out.put(item, len(item[1].payload), self._stop):
                    return
        except RecordingError as err:
            out.put(("error", str(err)), 0, self._stop)
            return
        out.put(_END, 0, self._stop)

    def _one_pass(self) -> bool:
        """Publish the recording once; False when stopped or failed."""
        # about prefetch_s of a 2.2 kHz recording, and never more than PREFETCH_BYTES
        ahead = _Prefetch(max(64, int(self.settings.prefetch_s * 2500)), PREFETCH_BYTES)
        reader = threading.Thread(target=self._reader, args=(ahead,), name="replay-reader",
                                  daemon=True)
        reader.start()
        self._threads.append(reader)
        remaps = self.settings.remaps
        # let the reader get ahead before the clock starts: the start of a pass is
        # when it decompresses hardest
        deadline = time.monotonic() + 5.0
        while (not ahead.full() and reader.is_alive() and not self._stop.is_set()
               and time.monotonic() < deadline):
            self._stop.wait(0.01)
        start_ns: int | None = None
        last_progress = 0.0
        while not self._stop.is_set():
            try:
                item = ahead.get(0.2)
            except queue.Empty:
                continue
            if item is _END:
                return True
            if item[0] == "error":
                self.progress.error = item[1]
                log.error("replay stopped: %s", item[1])
                return False
            due_ns, msg = item
            if start_ns is None:
                start_ns = time.monotonic_ns()
            target_ns = start_ns + due_ns
            while True:
                wait_ns = target_ns - time.monotonic_ns()
                if wait_ns <= 0 or self._stop.is_set():
                    break
                self._stop.wait(min(wait_ns, 200_000_000) * 1e-9)
            if self._stop.is_set():
                return False
            late_ns = time.monotonic_ns() - target_ns
            self.progress.add_late(late_ns)
            self._publish(remap_key(msg.key, remaps), msg.payload)
            self.progress.published += 1
            self.progress.position_s = due_ns * self.settings.rate * 1e-9
            now = time.monotonic()
            if self._progress_stream is not None and now - last_progress >= 0.25:
                last_progress = now
                self._show_progress()
        return False

    def _show_progress(self, end: str = "") -> None:
        stream = self._progress_stream
        if stream is None:
            return
        p = self.progress
        stream.write(
            f"\rreplay pass {p.passes + 1}: {p.position_s:8.2f} s of recording, "
            f"{p.published} messages, x{self.settings.rate:g}{end}"
        )
        stream.flush()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                completed = self._one_pass()
                if not completed:
                    break
                self.progress.passes += 1
                if self.progress.published == 0:
                    self.progress.error = "no message of the recording matches --keys/--start-offset"
                    log.error("replay: %s", self.progress.error)
                    break
                if not self.settings.loop:
                    break
        except Exception as err:  # a publish failure: report it, do not die silently
            self.progress.error = f"{type(err).__name__}: {err}"
            log.exception("replay failed")
        finally:
            self.progress.finished = True
            self._show_progress(end="\n")
            p = self.progress
            log.info(
                "replay: %s messages in %s passes; published late by p50 <= %.1f ms, "
                "p99 <= %.1f ms, max %.2f ms",
                p.published, p.passes, p.late_percentile_ms(50), p.late_percentile_ms(99),
                p.late_ns_max / 1e6,
            )
            for t in self._threads:
                t.join(timeout=1.0)
            self._on_done()


class ReplayService:
    """The replay as a slipgrip service: publishes through ``rt.publish_raw``."""

    def __init__(self, settings: ReplaySettings, progress_stream: TextIO | None = None) -> None:
        self.settings = settings
        self._progress_stream = progress_stream
        self.replayer: Replayer | None = None
        self._rt: Any = None

    def attach(self, rt: Any) -> None:
        self._rt = rt
        self.replayer = Replayer(
            self.settings,
            rt.publish_raw,
            on_done=lambda: rt.call_soon(self._done),
            progress_stream=self._progress_stream,
        )
        self.replayer.start()

    def _done(self) -> None:
        if self.replayer is not None and self.replayer.progress.error:
            self._rt.report_error(self.replayer.progress.error)
            self._rt.request_stop(1)
            return
        # the last samples are in zenoh's queue: let them leave before the session closes
        self._rt.call_later(LINGER_S, lambda: self._rt.request_stop(0))

    def close(self) -> None:
        if self.replayer is not None:
            self.replayer.stop()
            self.replayer.join(timeout_s=5.0)

    @property
    def error(self) -> str | None:
        return self.replayer.progress.error if self.replayer is not None else None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip replay",
        description="Publish a recording's messages on their keys with their original timing.",
    )
    parser.add_argument("file", help="recording (MCAP)")
    add_args(parser, ReplaySettings)
    return parser


def wait_for_services(rt: Any, services: list[str], timeout_s: float,
                      stop: threading.Event) -> list[str]:
    """Wait until every ``slipgrip/<rig>/alive/<service>`` token is alive; returns the
    services still missing at ``timeout_s`` (empty when all came up).

    A service declares its subscriptions before its liveliness token is seen
    here on the same link, so once the token is there nothing published is lost.
    The runtime has no liveliness query, so this one uses its session.
    """
    missing = list(services)
    deadline = time.monotonic() + timeout_s
    while missing and not stop.is_set() and time.monotonic() < deadline:
        for service in list(missing):
            token = keys.alive_key(rt.rig, service)
            replies = rt.session.liveliness().get(token, timeout=0.5)
            if any(reply.ok is not None for reply in replies):
                missing.remove(service)
        if missing:
            stop.wait(0.05)
    return missing


class _WaitingReplayService(ReplayService):
    """ReplayService that first waits for named services to be up."""

    def __init__(self, settings: ReplaySettings, wait_for: list[str], wait_timeout_s: float,
                 progress_stream: TextIO | None = None) -> None:
        super().__init__(settings, progress_stream)
        self._wait_for = wait_for
        self._wait_timeout_s = wait_timeout_s
        self._stop_waiting = threading.Event()
        self._waiter: threading.Thread | None = None

    def attach(self, rt: Any) -> None:
        if not self._wait_for:
            super().attach(rt)
            return
        self._rt = rt

        def wait_then_start() -> None:
            missing = wait_for_services(rt, self._wait_for, self._wait_timeout_s,
                                        self._stop_waiting)
            if self._stop_waiting.is_set():
                return
            if missing:
                text = f"not up after {self._wait_timeout_s} s: {', '.join(missing)}"
                log.error("replay: %s", text)
                rt.call_soon(lambda: (rt.report_error(text), rt.request_stop(1)))
                return
            rt.call_soon(lambda: ReplayService.attach(self, rt))

        self._waiter = threading.Thread(target=wait_then_start, name="replay-wait", daemon=True)
        self._waiter.start()

    def close(self) -> None:
        self._stop_waiting.set()
        if self._waiter is not None:
            self._waiter.join(timeout=5.0)
        super().close()


def main(argv: list[str]) -> int:
    """Entry point of ``slipgrip replay``; returns the exit code (0 done, 1 failed, 2 bad flags)."""
    parser = build_parser()
    parser.add_argument(
        "--wait-for", action="append", default=[], metavar="SERVICE",
        help="start once slipgrip/<rig>/alive/SERVICE is up (repeatable), e.g. estimator",
    )
    parser.add_argument("--wait-timeout-s", type=float, default=30.0,
                        help="how long --wait-for waits (default %(default)s s)")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    add_common_args(parser)
    args = parser.parse_args(argv)
    try:
        settings = from_args(ReplaySettings, args, path=args.file)  # --remap checked first
        settings.path = str(recording_path(settings.path))
        for expr in settings.keys:
            key_filter(expr)  # a malformed expression fails here, not on the thread
    except RecordingError as err:
        print(f"slipgrip replay: {err}", file=sys.stderr)
        return 1
    except Exception as err:  # ValueError, or zenoh's error for a bad key expression
        print(f"slipgrip replay: {err}", file=sys.stderr)
        return 2
    service = _WaitingReplayService(
        settings, args.wait_for, args.wait_timeout_s,
        progress_stream=None if args.quiet else sys.stderr,
    )
    code = run_service(service, args, name=SERVICE)
    if code == 0 and service.error:
        code = 1
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
