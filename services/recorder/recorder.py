"""The recorder service: every key of a rig into one MCAP file.

The zenoh side hands each sample to ``Recorder.on_sample`` (through the
runtime's ``subscribe_raw``); that path only reads ``seq`` and ``stamp_ns``
from the msgpack header, counts gaps in ``seq`` and queues the payload. A
writer thread appends to the file and closes a chunk when it is older than
``chunk_age_s`` (or bigger than ``chunk_size_bytes``), so a kill loses at most
about that much data. A write error (full disk, file gone) stops the service
with the error; it is never swallowed.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

from services.recorder.mcapio import (
    DEFAULT_CHUNK_SIZE_BYTES,
    RecordingError,
    RecordingWriter,
    read_header,
)

log = logging.getLogger(__name__)

SERVICE = "recorder"
STATS_KEY = "recorder/stats"  # queryable: JSON of status_fields(), relative to the rig


@dataclass
class RecorderConfig:
    """Settings of one recording."""

    path: str
    key_expr: str  # zenoh key expression, e.g. slipgrip/rig0/**
    chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES
    chunk_age_s: float = 0.5  # a chunk older than this is written out
    max_queue_bytes: int = 256 * 1024 * 1024  # backlog bound: beyond it, on_sample waits
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.chunk_size_bytes < 1024:
            raise ValueError(f"chunk_size_bytes must be >= 1024, got {self.chunk_size_bytes}")
        if not 0.01 <= self.chunk_age_s <= 10.0:
            raise ValueError(f"chunk_age_s must be in [0.01, 10], got {self.chunk_age_s}")
        if self.max_queue_bytes < 1024 * 1024:
            raise ValueError(f"max_queue_bytes must be >= 1 MiB, got {self.max_queue_bytes}")


class SeqTracker:
    """Per-key accounting of ``seq``: gaps (messages never seen) and restarts.

    A seq lower than or equal to the last one is a publisher restart (or a
    duplicate), counted separately and not as a gap.
    """

    def __init__(self) -> None:
        self.last_seq: dict[str, int] = {}
        self.gaps: dict[str, int] = {}
        self.restarts: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def observe(self, key: str, seq: int) -> int:
        """Account one message; returns how many messages went missing before it."""
        self.counts[key] = self.counts.get(key, 0) + 1
        last = self.last_seq.get(key)
        self.last_seq[key] = seq
        if last is None:
            self.gaps.setdefault(key, 0)
            return 0
        if seq > last + 1:
            missing = seq - last - 1
            self.gaps[key] = self.gaps.get(key, 0) + missing
            return missing
        if seq <= last:
            self.restarts[key] = self.restarts.get(key, 0) + 1
        return 0

    @property
    def total_gaps(self) -> int:
        return sum(self.gaps.values())

    def as_metadata(self) -> dict[str, str]:
        """The counts as an MCAP metadata record (string values)."""
        out = {"total_gaps": str(self.total_gaps)}
        for key in sorted(self.counts):
            out[f"gaps/{key}"] = str(self.gaps.get(key, 0))
            out[f"restarts/{key}"] = str(self.restarts.get(key, 0))
            out[f"messages/{key}"] = str(self.counts[key])
        return out


_STOP = object()


class WriterThread:
    """Owns the RecordingWriter; takes messages from a queue and writes them.

    ``on_error(text)`` is called once, from this thread, if writing fails;
    after that, messages are no longer accepted.
    """

    def __init__(
        self,
        writer: RecordingWriter,
        *,
        chunk_age_s: float,
        max_queue_bytes: int,
        on_error: Callable[[str], None],
    ) -> None:
        self._writer = writer
        self._chunk_age_s = chunk_age_s
        self._max_queue_bytes = max_queue_bytes
        self._on_error = on_error
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._space = threading.Condition(self._lock)
        self.dropped = 0
        self.waits = 0  # times put() waited for the writer (backlog at its bound)
        self.written = 0
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, key: str, payload: bytes, log_time_ns: int, stamp_ns: int, seq: int) -> bool:
        """Queue one message. When the backlog is at its bound, wait for the writer
        (back-pressure: a simulation in lock-step slows down instead of losing data;
        a live runtime's own queue absorbs the wait). False, and counted in
        ``dropped``, once writing has failed."""
        size = len(payload)
        with self._space:
            while (
                self.error is None
                and self._queued_bytes > 0
                and self._queued_bytes + size > self._max_queue_bytes
            ):
                self.waits += 1
                self._space.wait(0.1)
            if self.error is not None:
                self.dropped += 1
                return False
            self._queued_bytes += size
        self._queue.put((key, payload, log_time_ns, stamp_ns, seq))
        return True

    @property
    def queued_bytes(self) -> int:
        return self._queued_bytes

    def _fail(self, err: Exception) -> None:
        with self._space:
            self.error = str(err)
            self._space.notify_all()
        log.error("recording stopped: %s", err)
        self._on_error(str(err))

    def _run(self) -> None:
        writer = self._writer
        chunk_started: float | None = None
        while True:
            timeout = None
            if chunk_started is not None:
                timeout = max(0.0, chunk_started + self._chunk_age_s - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            if self.error is not None:
                continue  # drain; nothing more reaches the file
            try:
                if item is not None:
                    key, payload, log_time_ns, stamp_ns, seq = item
                    with self._space:
                        self._queued_bytes -= len(payload)
                        self._space.notify_all()
                    writer.write(key, payload, log_time_ns, stamp_ns, seq)
                    self.written += 1
                    if chunk_started is None:
                        chunk_started = time.monotonic()
                if chunk_started is not None and (
                    time.monotonic() - chunk_started >= self._chunk_age_s
                ):
                    writer.flush()
                    chunk_started = None
            except (RecordingError, OSError) as err:
                self._fail(err)
            except Exception as err:  # a bug: stop the recording loudly, never hang put()
                log.exception("recorder writer thread failed")
                self._fail(err)

    def stop(self, final_metadata: dict[str, dict[str, str]]) -> None:
        """Write what is queued, the final metadata, summary and index; close the file.

        Raises RecordingError if the file could not be finished.
        """
        self._queue.put(_STOP)
        self._thread.join()
        if self.error is not None:
            self._writer.abandon()
            raise RecordingError(self.error)
        try:
            for name, data in final_metadata.items():
                self._writer.add_metadata(name, data)
            self._writer.close()
        except RecordingError:
            self._writer.abandon()
            raise


class Recorder:
    """The recorder service: ``attach(rt)`` subscribes, ``close()`` finishes the file.

    The file is created in ``__init__``, so an unwritable path fails before
    anything is subscribed (RecordingError).
    """

    def __init__(self, config: RecorderConfig, output: IO[bytes] | None = None) -> None:
        """``output``: a binary stream to write instead of ``config.path`` (tests)."""
        self.config = config
        self.seq = SeqTracker()
        self.rejected = 0
        self.error: str | None = None
        self._rt: Any = None
        self._started_ns = time.time_ns()
        writer = RecordingWriter(
            output if output is not None else config.path,
            chunk_size_bytes=config.chunk_size_bytes,
            metadata=config.metadata,
        )
        self._writer = WriterThread(
            writer,
            chunk_age_s=config.chunk_age_s,
            max_queue_bytes=config.max_queue_bytes,
            on_error=self._on_write_error,
        )
        self._writer.start()
        self._closed = False
        self._reported_dropped = 0
        self._reported_gaps = 0

    def attach(self, rt: Any) -> None:
        """Subscribe to the key expression and start the periodic status check."""
        self._rt = rt
        rt.subscribe_raw(self.config.key_expr, self.on_sample)
        rt.queryable(STATS_KEY, self._stats_reply)
        rt.every(1.0, self._report)
        log.info("recording %s to %s", self.config.key_expr, self.config.path)

    def on_sample(self, full_key: str, payload: bytes, recv_ns: int) -> None:
        """One sample: header fields, gap count, queue. Waits only while the
        writer's backlog is at its bound (``max_queue_bytes``)."""
        try:
            seq, stamp_ns = read_header(payload)
        except ValueError as err:
            # not one of our messages: still recorded, with no seq to account
            self.rejected += 1
            log.debug("%s: %s", full_key, err)
            seq, stamp_ns = 0, recv_ns
        else:
            missing = self.seq.observe(full_key, seq)
            if missing:
                log.warning("%s: %s messages missing before seq %s", full_key, missing, seq)
        self._writer.put(full_key, bytes(payload), recv_ns, stamp_ns, seq)

    def _on_write_error(self, text: str) -> None:
        # called on the writer thread: hand over to the service thread
        self.error = text
        rt = self._rt
        if rt is not None:
            rt.call_soon(lambda: self._stop_on_error(text))

    def _stop_on_error(self, text: str) -> None:
        self._rt.report_error(f"recording stopped: {text}")
        self._rt.request_stop(1)

    def _report(self) -> None:
        dropped = getattr(self._rt, "dropped", 0)  # the runtime's queue, if it has one
        if dropped != self._reported_dropped:
            self._reported_dropped = dropped
            self._rt.report_error(f"{dropped} samples dropped: the recorder fell behind")
        elif self.seq.total_gaps != self._reported_gaps:
            self._reported_gaps = self.seq.total_gaps
            self._rt.report_error(f"seq gaps: {self.gaps_text()}")

    def gaps_text(self) -> str:
        """The seq gaps per key, short (for the status and the log)."""
        parts = [f"{key} {n}" for key, n in sorted(self.seq.gaps.items()) if n]
        return ", ".join(parts) if parts else "none"

    def _stats_reply(self, payload: bytes | None) -> bytes:
        return json.dumps(self.status_fields(), sort_keys=True).encode()

    def status_fields(self) -> dict[str, Any]:
        """The recorder's counters: per-key messages, seq gaps and restarts, and
        the writer's backlog. Answered on the ``recorder/stats`` queryable."""
        return {
            "messages": dict(self.seq.counts),
            "seq_gaps": dict(self.seq.gaps),
            "seq_restarts": dict(self.seq.restarts),
            "seq_gaps_total": self.seq.total_gaps,
            "rejected_headers": self.rejected,
            "error": self.error,
            "dropped": self._writer.dropped,
            "backlog_waits": self._writer.waits,
            "written": self._writer.written,
            "queued_bytes": self._writer.queued_bytes,
            "path": self.config.path,
        }

    def close(self) -> None:
        """Finish the file: queued messages, gap metadata, summary, index.

        Raises RecordingError if writing failed at any point of the recording.
        """
        if self._closed:
            return
        self._closed = True
        final = {
            "recorder": {
                **self.seq.as_metadata(),
                "dropped": str(self._writer.dropped),
                "backlog_waits": str(self._writer.waits),
                "dropped_by_runtime": str(getattr(self._rt, "dropped", 0)),
                "rejected_headers": str(self.rejected),
                "start_ns": str(self._started_ns),
                "stop_ns": str(time.time_ns()),
            }
        }
        self._writer.stop(final)
        log.info(
            "recording %s finished: %s messages, seq gaps: %s",
            self.config.path, self._writer.written, self.gaps_text(),
        )
