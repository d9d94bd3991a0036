"""The recorder service: every key of a rig into one MCAP file.

The zenoh side hands each sample to ``Recorder.on_sample`` (through the
runtime's ``subscribe_raw``); that path only reads ``seq`` and ``stamp_ns``
from the msgpack header, counts gaps in ``seq`` per publisher and queues the
payload (the samples of up to ``RECEIVE_DELAY_S`` come in one wake-up of the
service thread, and the writer takes up its queue in batches). A payload whose
header cannot be read (not msgpack, a field missing, a negative or float stamp) is counted and recorded as it came, stamped with
its receive time: bad input is never fatal. A writer thread appends to the
file, closes a chunk when it is older than ``chunk_age_s`` (or bigger than
``chunk_size_bytes``) and fsyncs every ``fsync_s``, so a kill loses at most
about that much data. An existing file is never truncated unless the caller
asks (``if_exists``). A write error (full disk, file gone) stops the service
with the error; it is never swallowed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import logging
import os
import stat
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from services.recorder.mcapio import (
    DEFAULT_CHUNK_SIZE_BYTES,
    RecordingError,
    RecordingExistsError,
    RecordingWriter,
    read_header,
)

log = logging.getLogger(__name__)

SERVICE = "recorder"
STATS_KEY = "recorder/stats"  # queryable: JSON of status_fields(), relative to the rig
MEMORY_LOG_S = 60.0  # the "memory:" log line (memory_fields()) this often
# a sample may wait this long for the service thread (subscribe_raw's max_delay_s; at
# most a quarter of the chunk's age and of the fsync interval): one wake-up of the
# service thread for the ~100 samples of 50 ms of the demo, not one each
RECEIVE_DELAY_S = 0.05


@dataclass
class RecorderConfig:
    """Settings of one recording."""

    path: str
    key_expr: str  # zenoh key expression, e.g. slipgrip/rig0/**
    chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES
    chunk_age_s: float = 0.5  # a chunk older than this is written out
    max_queue_bytes: int = 256 * 1024 * 1024  # backlog bound of the writer's queue
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    # at the backlog bound: "drop" (count, never hold the service thread back) or
    # "wait" (hold it back: a lock-step simulation, whose clock waits with it)
    overflow: str = "wait"
    fsync_s: float | None = None  # fsync the file this often (None: only at the end)
    # the output exists: "overwrite" it, "rename" (write run.1.mcap, run.2.mcap, ...
    # beside it) or "refuse" (RecordingExistsError)
    if_exists: str = "overwrite"

    def __post_init__(self) -> None:
        if self.chunk_size_bytes < 1024:
            raise ValueError(f"chunk_size_bytes must be >= 1024, got {self.chunk_size_bytes}")
        if not 0.01 <= self.chunk_age_s <= 10.0:
            raise ValueError(f"chunk_age_s must be in [0.01, 10], got {self.chunk_age_s}")
        if self.max_queue_bytes < 1024 * 1024:
            raise ValueError(f"max_queue_bytes must be >= 1 MiB, got {self.max_queue_bytes}")
        if self.overflow not in OVERFLOW_MODES:
            raise ValueError(f"overflow must be one of {OVERFLOW_MODES}, got {self.overflow!r}")
        if self.fsync_s is not None and not 0.01 <= self.fsync_s <= 3600:
            raise ValueError(f"fsync_s must be in [0.01, 3600], got {self.fsync_s}")
        if self.if_exists not in IF_EXISTS_MODES:
            raise ValueError(f"if_exists must be one of {IF_EXISTS_MODES}, got {self.if_exists!r}")


IF_EXISTS_MODES = ("rename", "refuse", "overwrite")
OVERFLOW_MODES = ("drop", "wait")
MAX_RENAMES = 10_000


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]  # fmt: skip


def _mallinfo2() -> Callable[[], _MallInfo2] | None:
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c")).mallinfo2
    except (OSError, AttributeError, TypeError):
        return None  # not glibc, or glibc before 2.33
    fn.argtypes = []
    fn.restype = _MallInfo2
    return fn


_MALLINFO2 = _mallinfo2()

def memory_fields() -> dict[str, float | int | None]:
    """Where this process's memory is, cheaply: ``rss_mb`` (VmRSS), ``rss_shmem_mb``
    (the part of it in shared mappings: the pages of zenoh's shared-memory pools this
    process has read frames from, up to 16 MiB a publishing session, shared with the
    publisher and every other reader), ``python_blocks``
    (objects' memory blocks pymalloc holds), and from glibc's ``mallinfo2`` (every
    arena) ``malloc_in_use_mb`` (allocated and not freed: live data),
    ``malloc_free_mb`` (freed but kept in the arenas, resident or not: a trim hands
    back the pages of free chunks without changing this count)
    and ``malloc_mmap_mb`` (large blocks mapped on their own); None where unknown."""
    status: dict[str, float] = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "RssShmem:")):
                status[line.split(":", 1)[0]] = round(int(line.split()[1]) / 1024, 2)
    except OSError:
        pass
    out: dict[str, float | int | None] = {
        "rss_mb": status.get("VmRSS"), "rss_shmem_mb": status.get("RssShmem"),
        "python_blocks": sys.getallocatedblocks(),
    }
    info = _MALLINFO2() if _MALLINFO2 is not None else None
    mb = 1024 * 1024
    out["malloc_in_use_mb"] = round(info.uordblks / mb, 2) if info else None
    out["malloc_free_mb"] = round(info.fordblks / mb, 2) if info else None
    out["malloc_mmap_mb"] = round(info.hblkhd / mb, 2) if info else None
    return out


class MemoryTrace:
    """Where the memory of this process grows (a diagnostic): with tracemalloc
    tracing (``PYTHONTRACEMALLOC=N`` in the environment, N frames a traceback),
    ``check()`` once every interval logs the ``top`` sites whose allocated size grew
    most since the first check, with the traced total."""

    def __init__(self, top: int = 8) -> None:
        self.top = top
        self._first: Any = None

    @staticmethod
    def enabled() -> bool:
        import tracemalloc

        return tracemalloc.is_tracing()

    def check(self) -> None:
        import tracemalloc

        snap = tracemalloc.take_snapshot().filter_traces(
            [tracemalloc.Filter(False, tracemalloc.__file__)]
        )
        if self._first is None:
            self._first = snap
            log.info("tracemalloc: first snapshot, %.1f MB traced", tracemalloc.get_traced_memory()[0] / 1e6)
            return
        stats = snap.compare_to(self._first, "traceback")
        lines = [f"tracemalloc: {tracemalloc.get_traced_memory()[0] / 1e6:.1f} MB traced; growth since the first snapshot:"]
        for diff in stats[: self.top]:
            frames = " <- ".join(f"{f.filename.rsplit('/', 2)[-1]}:{f.lineno}" for f in reversed(diff.traceback))
            lines.append(f"  {diff.size_diff / 1024:+9.1f} KiB {diff.count_diff:+7d} blocks  {frames}")
        log.info("\n".join(lines))


def numbered_path(path: str, n: int) -> str:
    """``run.mcap`` -> ``run.<n>.mcap`` (``run`` -> ``run.<n>``)."""
    p = Path(path)
    return str(p.with_name(f"{p.stem}.{n}{p.suffix}")) if p.suffix else f"{path}.{n}"


def _special_file(path: str) -> bool:
    """True for an existing path that is not a regular file (/dev/null, a FIFO):
    opening it truncates nothing."""
    try:
        return not stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def create_recording(path: str, if_exists: str, **kwargs: Any) -> RecordingWriter:
    """A RecordingWriter on ``path``, or, with ``if_exists="rename"`` and ``path``
    taken, on the first free ``numbered_path(path, n)``, n = 1, 2, ... (created with
    O_EXCL: two recorders never share a file). An existing path that is not a
    regular file (/dev/null) is opened as it is. Raises RecordingExistsError
    ("refuse", or no free name) and RecordingError."""
    if if_exists == "overwrite" or _special_file(path):
        return RecordingWriter(path, **kwargs)
    try:
        return RecordingWriter(path, exclusive=True, **kwargs)
    except RecordingExistsError:
        if if_exists == "refuse":
            raise
    for n in range(1, MAX_RENAMES + 1):
        candidate = numbered_path(path, n)
        try:
            writer = RecordingWriter(candidate, exclusive=True, **kwargs)
        except RecordingExistsError:
            continue
        log.warning("%s exists: recording to %s instead", path, candidate)
        return writer
    raise RecordingExistsError(f"{path} and {MAX_RENAMES} numbered names beside it exist")


class SeqTracker:
    """Per-key accounting of ``seq`` by publisher: gaps (messages never seen) and
    new sequences (a publisher that restarted, or a second one on the key).

    A subscriber is not told which publisher sent a sample (zenoh gives no source
    id unless the publisher sets one), so a publisher is told apart by its run of
    ``seq``: each key keeps up to ``max_runs`` runs. A seq one above a run's last
    continues it; else a seq above a run's last by at most ``max_gap + 1``
    continues the nearest such run and counts the ones in between as a gap; else
    (at or below every run's last: a restart, a duplicate, or a new publisher; or
    further above than ``max_gap``) it starts a new run, counted in ``restarts``
    and never as a gap. A run that has heard nothing for ``idle_s`` while another
    run of its key went on (a restarted publisher's old run) is forgotten.
    """

    def __init__(self, max_gap: int = 100_000, idle_s: float = 2.0, max_runs: int = 16) -> None:
        self.max_gap = max_gap
        self.idle_ns = round(idle_s * 1e9)
        self.max_runs = max_runs
        self._runs: dict[str, list[list[int]]] = {}  # key -> [[last seq, last recv ns], ...]
        self.gaps: dict[str, int] = {}
        self.restarts: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def observe(self, key: str, seq: int, now_ns: int | None = None) -> int:
        """Account one message (received at ``now_ns``, default now); returns how
        many messages of its publisher went missing just before it."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        self.counts[key] = self.counts.get(key, 0) + 1
        runs = self._runs.get(key)
        if runs is None:
            self._runs[key] = [[seq, now]]
            self.gaps.setdefault(key, 0)
            return 0
        if len(runs) > 1:
            latest = max(run[1] for run in runs)
            runs[:] = [run for run in runs if latest - run[1] <= self.idle_ns]
        best: list[int] | None = None
        for run in runs:  # the exact continuation, the most recent one if several
            if run[0] == seq - 1 and (best is None or run[1] > best[1]):
                best = run
        if best is None:  # else the nearest run below, within max_gap
            for run in runs:
                if run[0] < seq <= run[0] + self.max_gap + 1 and (best is None or run[0] > best[0]):
                    best = run
        if best is None:
            self.restarts[key] = self.restarts.get(key, 0) + 1
            runs.append([seq, now])
            if len(runs) > self.max_runs:
                runs.remove(min(runs, key=lambda run: run[1]))
            return 0
        missing = seq - best[0] - 1
        best[0], best[1] = seq, now
        if missing:
            self.gaps[key] = self.gaps.get(key, 0) + missing
        return missing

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


WRITER_POLL_S = 0.1  # the writer takes up what was queued at least this often


class WriterThread:
    """Owns the RecordingWriter; takes messages from a queue and writes them.

    The queue is bounded by the payload bytes it holds (``max_queue_bytes``; a
    message counts until it is written). At the bound, ``overflow="drop"`` (the
    live recorder) leaves the message out and counts it in ``overflow_dropped``, so
    the caller (the service thread) never waits; ``overflow="wait"`` (a lock-step
    simulation, whose clock is the caller) waits for the writer. A chunk is closed
    when the first message put into it is ``chunk_age_s`` old, less ``age_slack_s``
    (the time a message may have waited before it was put: the runtime's delay);
    every ``fsync_s`` (None: never), likewise, the chunk is closed and the file
    fsynced. ``on_error(text)`` is called once, from this thread, if writing fails;
    after that, messages are no longer accepted.

    ``put`` wakes the writer only when the queue passes an eighth of its bound or a
    producer has to wait for room: else the writer takes up the whole queue every
    ``WRITER_POLL_S`` (at most half the chunk's age) and at the chunk's and the
    fsync's deadlines: some ten wake-ups a second instead of one a message.
    """

    def __init__(
        self,
        writer: RecordingWriter,
        *,
        chunk_age_s: float,
        max_queue_bytes: int,
        on_error: Callable[[str], None],
        fsync_s: float | None = None,
        overflow: str = "wait",
        age_slack_s: float = 0.0,
    ) -> None:
        if overflow not in OVERFLOW_MODES:
            raise ValueError(f"overflow must be one of {OVERFLOW_MODES}, got {overflow!r}")
        self._writer = writer
        self._chunk_age_s = max(chunk_age_s - age_slack_s, 0.0)
        self._fsync_s = None if fsync_s is None else max(fsync_s - age_slack_s, 0.0)
        self._max_queue_bytes = max_queue_bytes
        self._wake_bytes = max(max_queue_bytes // 8, 1)
        # below the chunk's age: what is put into an idle writer is taken up in time
        self._poll_s = min(WRITER_POLL_S, self._chunk_age_s / 2)
        self._drop_on_overflow = overflow == "drop"
        self._on_error = on_error
        # (key, payload, log_time_ns, stamp_ns, seq) in the order put; swapped whole
        self._pending: list[tuple[str, bytes, int, int, int]] = []
        self._pending_since: float | None = None  # monotonic s of the first put into it
        self._stopping = False
        self._queued_bytes = 0
        self._waiting = 0  # producers waiting for room
        self._lock = threading.Lock()
        self._space = threading.Condition(self._lock)  # producers wait on it
        self._work = threading.Condition(self._lock)  # the writer waits on it
        self.dropped = 0  # after a write error
        self.overflow_dropped = 0  # the queue at its bound (overflow="drop")
        self.waits = 0  # times put() waited for the writer (overflow="wait", at its bound)
        self.unwritable = 0  # messages MCAP cannot hold (a time outside uint64): left out
        self.written = 0
        self.fsyncs = 0
        self.synced = 0  # messages written before the last fsync (safe from a crash)
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, key: str, payload: bytes, log_time_ns: int, stamp_ns: int, seq: int) -> bool:
        """Queue one message; False when it was not queued: the backlog was at its
        bound (``overflow="drop"``, counted in ``overflow_dropped``) or writing has
        failed (counted in ``dropped``). With ``overflow="wait"`` a full backlog
        makes this wait for the writer."""
        size = len(payload)
        with self._lock:
            while (
                self.error is None
                and self._queued_bytes > 0
                and self._queued_bytes + size > self._max_queue_bytes
            ):
                if self._drop_on_overflow:
                    self.overflow_dropped += 1
                    return False
                self.waits += 1
                self._waiting += 1
                self._work.notify()
                self._space.wait(0.1)
                self._waiting -= 1
            if self.error is not None:
                self.dropped += 1
                return False
            if not self._pending:
                self._pending_since = time.monotonic()
            self._pending.append((key, payload, log_time_ns, stamp_ns, seq))
            self._queued_bytes += size
            if self._queued_bytes >= self._wake_bytes:
                self._work.notify()
        return True

    @property
    def queued_bytes(self) -> int:
        return self._queued_bytes

    @property
    def summary_bytes_held(self) -> int:
        """The chunk index held for the file's summary (RecordingWriter's)."""
        return self._writer.summary_bytes_held

    def _fail(self, err: Exception) -> None:
        with self._lock:
            self.error = str(err)
            self._space.notify_all()
        log.error("recording stopped: %s", err)
        self._on_error(str(err))

    def _timeout(self, chunk_started: float | None, unsynced_since: float | None) -> float:
        deadlines = [time.monotonic() + self._poll_s]
        if chunk_started is not None:
            deadlines.append(chunk_started + self._chunk_age_s)
        if unsynced_since is not None and self._fsync_s is not None:
            deadlines.append(unsynced_since + self._fsync_s)
        return max(0.0, min(deadlines) - time.monotonic())

    def _take(self, timeout_s: float) -> tuple[list[tuple[str, bytes, int, int, int]], float | None, bool]:
        """What was put since the last call, when the first of it was put, and whether
        stop() was called; waits up to ``timeout_s`` unless there is much, or stopping."""
        with self._lock:
            if not self._stopping and self._queued_bytes < self._wake_bytes and not self._waiting:
                self._work.wait(timeout_s)
            batch, self._pending = self._pending, []
            since, self._pending_since = self._pending_since, None
            return batch, since, self._stopping

    def _release(self, size: int) -> None:
        with self._lock:
            self._queued_bytes -= size
            if self._waiting:
                self._space.notify_all()

    def _run(self) -> None:
        writer = self._writer
        chunk_started: float | None = None  # first message put into the open chunk
        unsynced_since: float | None = None  # first message not yet fsynced
        while True:
            batch, since, stopping = self._take(self._timeout(chunk_started, unsynced_since))
            if self.error is not None:  # drain; nothing more reaches the file
                self._release(sum(len(item[1]) for item in batch))
                if stopping:
                    return
                continue
            done = 0
            try:
                for key, payload, log_time_ns, stamp_ns, seq in batch:
                    done += 1
                    self._release(len(payload))
                    try:
                        writer.write(key, payload, log_time_ns, stamp_ns, seq)
                    except ValueError as err:  # checked before anything was written
                        self.unwritable += 1
                        log.warning("%s: message left out: %s", key, err)
                    else:
                        self.written += 1
                        assert since is not None
                        chunk_started = since if chunk_started is None else chunk_started
                        unsynced_since = since if unsynced_since is None else unsynced_since
                now = time.monotonic()
                if (
                    unsynced_since is not None
                    and self._fsync_s is not None
                    and now - unsynced_since >= self._fsync_s
                ):
                    if writer.sync():
                        self.fsyncs += 1
                        self.synced = self.written
                    else:
                        log.info("%s cannot be fsynced: flushing chunks only", writer.path)
                        self._fsync_s = None
                    chunk_started = unsynced_since = None
                elif chunk_started is not None and now - chunk_started >= self._chunk_age_s:
                    writer.flush()
                    chunk_started = None
                    if self._fsync_s is None:
                        unsynced_since = None
            except (RecordingError, OSError) as err:
                self._fail(err)
            except Exception as err:  # a bug: stop the recording loudly, never hang put()
                log.exception("recorder writer thread failed")
                self._fail(err)
            finally:
                if done < len(batch):  # left in the queue by a failure: no longer held
                    self._release(sum(len(item[1]) for item in batch[done:]))
            if stopping:
                with self._lock:
                    if not self._pending:
                        return

    def stop(self, final_metadata: dict[str, dict[str, str]]) -> None:
        """Write what is queued, the final metadata, summary and index; close the file.

        Raises RecordingError if the file could not be finished.
        """
        with self._lock:
            self._stopping = True
            self._work.notify()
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
    anything is subscribed (RecordingError; RecordingExistsError for an existing
    output with ``if_exists="refuse"``). ``path`` is the file written (a numbered
    name when ``if_exists="rename"`` found the output taken).
    """

    def __init__(self, config: RecorderConfig, output: IO[bytes] | None = None) -> None:
        """``output``: a binary stream to write instead of ``config.path`` (tests)."""
        self.config = config
        self.seq = SeqTracker()
        self.rejected: dict[str, int] = {}  # per key: headers that could not be read
        self.error: str | None = None
        self._rt: Any = None
        self._started_ns = time.time_ns()
        options: dict[str, Any] = {
            "chunk_size_bytes": config.chunk_size_bytes, "metadata": config.metadata,
        }
        writer = (
            RecordingWriter(output, **options)
            if output is not None
            else create_recording(config.path, config.if_exists, **options)
        )
        self.path = str(writer.path)
        fsync_bound_s = RECEIVE_DELAY_S if config.fsync_s is None else config.fsync_s / 4
        self.receive_delay_s = min(RECEIVE_DELAY_S, config.chunk_age_s / 4, fsync_bound_s)
        self._writer = WriterThread(
            writer,
            chunk_age_s=config.chunk_age_s,
            max_queue_bytes=config.max_queue_bytes,
            on_error=self._on_write_error,
            fsync_s=config.fsync_s,
            overflow=config.overflow,
            age_slack_s=self.receive_delay_s,  # the chunk's age counted from the sample's arrival
        )
        self._writer.start()
        self._closed = False
        self._reported: tuple[int, int, int, int] = (0, 0, 0, 0)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def attach(self, rt: Any) -> None:
        """Subscribe to the key expression and start the periodic status check."""
        self._rt = rt
        rt.subscribe_raw(self.config.key_expr, self.on_sample, max_delay_s=self.receive_delay_s)
        rt.queryable(STATS_KEY, self._stats_reply)
        rt.every(1.0, self._report)
        log.info("recording %s to %s", self.config.key_expr, self.path)

    def log_memory(self) -> None:
        """One "memory:" log line: memory_fields(), the summary held, messages written
        (the service logs it every MEMORY_LOG_S)."""
        fields = memory_fields()
        log.info("memory: %s, summary_held_kib %.0f, written %s",
                 ", ".join(f"{k} {v}" for k, v in fields.items()),
                 self._writer.summary_bytes_held / 1024, self._writer.written)  # fmt: skip

    def on_sample(self, full_key: str, payload: bytes, recv_ns: int) -> None:
        """One sample: header fields, gap count, queue. Never raises for any payload;
        never waits with ``overflow="drop"``."""
        data = bytes(payload)
        try:
            seq, stamp_ns = read_header(data)
        except Exception as err:  # noqa: BLE001 -- any payload at all must not stop the recording
            # not one of our messages: still recorded as it came, with no seq to account
            self.rejected[full_key] = self.rejected.get(full_key, 0) + 1
            log.debug("%s: recorded raw: %s", full_key, err)
            seq, stamp_ns = 0, recv_ns
        else:
            missing = self.seq.observe(full_key, seq, recv_ns)
            if missing:
                log.warning("%s: %s messages missing before seq %s", full_key, missing, seq)
        self._writer.put(full_key, data, recv_ns, stamp_ns, seq)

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
        """The newest of the losses in the status' last_error, once per change."""
        dropped = getattr(self._rt, "dropped", 0)  # the runtime's queue, if it has one
        now = (dropped, self._writer.overflow_dropped, self.seq.total_gaps, self.rejected_total)
        before, self._reported = self._reported, now
        if now[0] != before[0]:
            self._rt.report_error(f"{dropped} samples dropped: the recorder fell behind")
        elif now[1] != before[1]:
            self._rt.report_error(
                f"{now[1]} messages dropped: the writer's backlog was full "
                f"({self.config.max_queue_bytes} bytes)"
            )
        elif now[2] != before[2]:
            self._rt.report_error(f"seq gaps: {self.gaps_text()}")
        elif now[3] != before[3]:
            parts = ", ".join(f"{key} {n}" for key, n in sorted(self.rejected.items()))
            self._rt.report_error(f"bad headers (recorded raw): {parts}")

    def gaps_text(self) -> str:
        """The seq gaps per key, short (for the status and the log)."""
        parts = [f"{key} {n}" for key, n in sorted(self.seq.gaps.items()) if n]
        return ", ".join(parts) if parts else "none"

    def _stats_reply(self, payload: bytes | None) -> bytes:
        return json.dumps(self.status_fields(), sort_keys=True).encode()

    def status_fields(self) -> dict[str, Any]:
        """The recorder's counters: per-key messages, seq gaps, new sequences and bad
        headers, and the writer's backlog, drops and fsyncs. Answered on the
        ``recorder/stats`` queryable."""
        w = self._writer
        return {
            "messages": dict(self.seq.counts),
            "seq_gaps": dict(self.seq.gaps),
            "seq_restarts": dict(self.seq.restarts),
            "seq_gaps_total": self.seq.total_gaps,
            "rejected_headers": self.rejected_total,
            "rejected_by_key": dict(self.rejected),
            "error": self.error,
            "dropped": w.dropped,
            "overflow_dropped": w.overflow_dropped,
            "unwritable": w.unwritable,
            "backlog_waits": w.waits,
            "written": w.written,
            "synced": w.synced,
            "fsyncs": w.fsyncs,
            "queued_bytes": w.queued_bytes,
            "summary_bytes_held": w.summary_bytes_held,
            "memory": memory_fields(),
            "path": self.path,
        }

    def close(self) -> None:
        """Finish the file: queued messages, gap metadata, summary, index.

        Raises RecordingError if writing failed at any point of the recording.
        """
        if self._closed:
            return
        self._closed = True
        w = self._writer
        final = {
            "recorder": {
                **self.seq.as_metadata(),
                "dropped": str(w.dropped),
                "overflow_dropped": str(w.overflow_dropped),
                "unwritable": str(w.unwritable),
                "backlog_waits": str(w.waits),
                "fsyncs": str(w.fsyncs),
                "dropped_by_runtime": str(getattr(self._rt, "dropped", 0)),
                "rejected_headers": str(self.rejected_total),
                **{f"rejected/{key}": str(n) for key, n in sorted(self.rejected.items())},
                "start_ns": str(self._started_ns),
                "stop_ns": str(time.time_ns()),
            }
        }
        w.stop(final)
        log.info(
            "recording %s finished: %s messages, seq gaps: %s",
            self.path, w.written, self.gaps_text(),
        )
