"""The recorder as a real process on a real zenoh session (loopback, no multicast)."""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import signal
import struct
import threading
import time

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from common import messages as m
from services.recorder import mcapio
from services.recorder.recorder import Recorder, RecorderConfig, SeqTracker, WriterThread
from tests.conftest import find_free_port, wait_until
from tests.services.recorder import helpers as h
from tests.services.recorder.conftest import wait_matching

WRENCH = "slipgrip/rig0/force/wrench"
FRAME = "slipgrip/rig0/camera/frame"


def _stats(session) -> dict:
    for reply in session.get("slipgrip/rig0/recorder/stats", timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def _received(session, key: str) -> int:
    return _stats(session).get("messages", {}).get(key, 0)


def _start_recorder(procs, path, *extra: str):
    port = find_free_port()
    proc = procs(["-m", "services.recorder", "-o", str(path),
                  "--listen", f"tcp/127.0.0.1:{port}", *extra], name="recorder")
    return proc, port


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_file_with_gaps_in_metadata(procs, session_to, tmp_path, signum):
    path = tmp_path / "rec.mcap"
    proc, port = _start_recorder(procs, path)
    session = session_to(port)
    wrench_pub = session.declare_publisher(WRENCH)
    frame_pub = session.declare_publisher(FRAME)
    wait_matching(wrench_pub)
    wait_matching(frame_pub)
    t0 = time.time_ns()
    sent = {}
    for i in range(60):
        stamp = t0 + i * 1_000_000
        if i not in (20, 21, 22):  # three wrenches never sent: a gap of 3
            payload = m.encode(h.wrench(i, stamp))
            wrench_pub.put(payload)
            sent[(WRENCH, i)] = (payload, stamp)
        if i % 5 == 0:
            payload = m.encode(h.frame(i // 5, stamp))
            frame_pub.put(payload)
            sent[(FRAME, i // 5)] = (payload, stamp)
    wait_until(lambda: _received(session, WRENCH) == 57 and _received(session, FRAME) == 12, 15, what="the recorder to take every message")
    stats = _stats(session)
    assert stats["seq_gaps"][WRENCH] == 3 and stats["seq_gaps"][FRAME] == 0
    assert stats["seq_gaps_total"] == 3
    proc.popen.send_signal(signum)
    assert proc.wait(15) == 0, proc.output()

    check = mcapio.check_file(path)  # every CRC, and the summary agrees
    assert check.complete
    assert check.message_counts[WRENCH] == 57 and check.message_counts[FRAME] == 12
    assert check.schemas[FRAME] == ("slipgrip.Frame", "jsonschema")
    got = {(msg.key, msg.seq): msg for msg in mcapio.iter_messages(path)
           if msg.key in (WRENCH, FRAME)}
    assert set(got) == set(sent)
    for k, (payload, stamp) in sent.items():
        assert got[k].payload == payload  # byte-identical
        assert got[k].publish_time_ns == stamp  # publish time = stamp_ns
        assert got[k].log_time_ns >= t0  # log time = receive time
    meta = mcapio.read_metadata(path)
    assert meta["recorder"][f"gaps/{WRENCH}"] == "3"
    assert meta["recorder"]["total_gaps"] == "3"
    assert meta["slipgrip"]["command_line"].startswith("slipgrip record -o ")
    assert meta["slipgrip"]["rig"] == "rig0"
    assert meta["rig_settings"]["finger.youngs_modulus_pa"] == "50000.0"


def test_sigkill_keeps_every_chunk_older_than_the_age_bound(procs, session_to, tmp_path):
    path = tmp_path / "killed.mcap"
    proc, port = _start_recorder(procs, path, "--chunk-age-s", "0.2")
    session = session_to(port)
    pub = session.declare_publisher(WRENCH)
    wait_matching(pub)
    t0 = time.time_ns()
    for i in range(200):
        pub.put(m.encode(h.wrench(i, t0 + i)))
    wait_until(lambda: _received(session, WRENCH) == 200, 15, what="the recorder to take 200 wrenches")

    # small messages only: the chunk (4 MiB) never fills, so only its age gets it written
    def on_disk() -> int:
        try:
            return sum(1 for msg in mcapio.iter_messages(path) if msg.key == WRENCH)
        except mcapio.RecordingError:
            return 0

    wait_until(lambda: on_disk() == 200, 15, what="the aged chunk to reach the file")
    for i in range(200, 260):  # in the open chunk when the kill comes
        pub.put(m.encode(h.wrench(i, t0 + i)))
    proc.popen.send_signal(signal.SIGKILL)
    assert proc.wait(10) == -signal.SIGKILL

    assert not mcapio.is_complete(path)
    seqs = [msg.seq for msg in mcapio.iter_messages(path, validate_crcs=True) if msg.key == WRENCH]
    assert seqs[:200] == list(range(200))
    assert seqs == list(range(len(seqs)))  # whatever else survived is a clean prefix
    meta = mcapio.read_metadata(path)
    assert meta["slipgrip"]["keys"] == "slipgrip/rig0/**"
    # the mcap library's own stream reader gets the same messages, then meets the cut
    plain: list[int] = []
    with open(path, "rb") as f, contextlib.suppress(McapError, struct.error):
        reader = NonSeekingReader(f, validate_crcs=True)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == WRENCH:
                plain.append(message.sequence)
    assert plain == seqs


def test_unwritable_path_exits_non_zero(procs, tmp_path):
    proc, _ = _start_recorder(procs, tmp_path / "missing" / "dir" / "x.mcap")
    assert proc.wait(30) == 1
    assert "cannot create" in proc.output()


def test_full_disk_exits_non_zero(procs):
    proc, _ = _start_recorder(procs, "/dev/full")
    assert proc.wait(30) == 1
    assert "No space left" in proc.output()


def test_bad_flags_exit_2(procs, tmp_path):
    proc, _ = _start_recorder(procs, tmp_path / "x.mcap", "--chunk-age-s", "0")
    assert proc.wait(30) == 2
    assert "chunk_age_s" in proc.output()


class _FillsUp(io.RawIOBase):
    """A file that takes ``room`` bytes, then fails every write with ENOSPC."""

    def __init__(self, room: int) -> None:
        self.room = room
        self.data = bytearray()

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return len(self.data)  # only tell() is used: the position is the end

    def write(self, b) -> int:
        if len(self.data) + len(b) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.data += b
        return len(b)


def test_disk_full_mid_recording_is_reported_not_swallowed():
    errors: list[str] = []
    stream = _FillsUp(room=20_000)
    writer = mcapio.RecordingWriter(io.BufferedWriter(stream, buffer_size=1024))
    thread = WriterThread(writer, chunk_age_s=0.05, max_queue_bytes=1 << 24,
                          on_error=errors.append)
    thread.start()
    for i in range(200):
        thread.put(WRENCH, m.encode(h.wrench(i, i)) + os.urandom(400), i, i, i)
    wait_until(lambda: errors, 10, what="the writer to report the full disk")
    assert "No space left" in errors[0]
    assert not thread.put(WRENCH, b"x", 0, 0, 0)  # no more accepted
    with pytest.raises(mcapio.RecordingError, match="No space left"):
        thread.stop({})


def test_recorder_counts_gaps_and_bad_headers():
    recorder = Recorder(RecorderConfig(path="/dev/null", key_expr="slipgrip/rig0/**"))
    recorder.on_sample(WRENCH, m.encode(h.wrench(0, 1)), 5)
    recorder.on_sample(WRENCH, m.encode(h.wrench(4, 2)), 6)
    recorder.on_sample(WRENCH, b"not msgpack", 7)
    assert recorder.seq.gaps == {WRENCH: 3}
    assert recorder.rejected == {WRENCH: 1}
    recorder.close()


def test_seq_tracker_counts_gaps_and_restarts():
    tracker = SeqTracker()
    for seq in (0, 1, 2, 5, 6, 0, 1, 3):
        tracker.observe("k", seq)
    assert tracker.gaps == {"k": 3}  # 3, 4; then 2 after the restart
    assert tracker.restarts == {"k": 1}
    assert tracker.as_metadata()["messages/k"] == "8"


class _StubRuntime:
    """Just what Recorder.attach uses; call_soon runs at once."""

    rig = "rig0"

    def __init__(self) -> None:
        self.errors: list[str] = []
        self.stop_code: int | None = None

    def subscribe_raw(self, key_expr, handler, *, max_delay_s=0.0) -> None:
        self.handler = handler

    def queryable(self, key, handler) -> None:
        self.stats = handler

    def every(self, period_s, fn) -> None:
        self.tick = fn

    def call_soon(self, fn) -> None:
        fn()

    def report_error(self, text: str) -> None:
        self.errors.append(text)

    def request_stop(self, exit_code: int = 0) -> None:
        self.stop_code = exit_code


def test_recorder_stops_the_service_with_exit_1_on_a_write_error():
    rt = _StubRuntime()
    output = io.BufferedWriter(_FillsUp(room=30_000), buffer_size=1024)
    recorder = Recorder(RecorderConfig(path="<stream>", key_expr="slipgrip/rig0/**",
                                       chunk_age_s=0.05), output=output)
    recorder.attach(rt)
    for i in range(300):
        rt.handler(WRENCH, m.encode(h.wrench(i, i)) + os.urandom(300), i)
    wait_until(lambda: rt.stop_code is not None, 10, what="the recorder to ask for a stop")
    assert rt.stop_code == 1
    assert "No space left" in rt.errors[0]
    assert json.loads(rt.stats(None))["error"].endswith("No space left on device")
    with pytest.raises(mcapio.RecordingError):
        recorder.close()


def test_recorder_reports_gaps_in_the_status_once_per_change(tmp_path):
    rt = _StubRuntime()
    recorder = Recorder(RecorderConfig(path=str(tmp_path / "g.mcap"), key_expr="slipgrip/rig0/**"))
    recorder.attach(rt)
    for seq in (0, 1, 4):
        rt.handler(WRENCH, m.encode(h.wrench(seq, seq)), seq)
    rt.tick()
    rt.tick()
    assert rt.errors == [f"seq gaps: {WRENCH} 2"]
    recorder.close()
    assert mcapio.read_metadata(tmp_path / "g.mcap")["recorder"][f"gaps/{WRENCH}"] == "2"


class _SlowFile(io.RawIOBase):
    """A file whose writes wait until ``release`` is set."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.size = 0

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.size

    def write(self, b) -> int:
        self.release.wait()
        self.size += len(b)
        return len(b)


def test_full_backlog_holds_the_producer_back_instead_of_dropping():
    slow = _SlowFile()
    slow.release.set()
    # small chunks: the writer blocks on the file at its first chunk
    writer = mcapio.RecordingWriter(io.BufferedWriter(slow, buffer_size=1024),
                                    chunk_size_bytes=64 * 1024)
    slow.release.clear()
    thread = WriterThread(writer, chunk_age_s=0.05, max_queue_bytes=1 << 20, on_error=print)
    thread.start()
    payload = os.urandom(200_000)
    done = threading.Event()

    def produce() -> None:
        for i in range(20):  # 4 MB through a 1 MiB backlog
            assert thread.put(WRENCH, payload, i, i, i)
        done.set()

    producer = threading.Thread(target=produce)
    producer.start()
    wait_until(lambda: thread.waits > 0, 10, what="the producer to wait for the writer")
    assert not done.is_set()
    slow.release.set()
    producer.join(30)
    assert done.is_set() and thread.dropped == 0
    thread.stop({})
    assert thread.written == 20
