"""Faults of the recorder (issue 14): bad input, restarts, kills, NaN in an export.

Each test runs a real recorder process on a real zenoh session (loopback, no
multicast) and reads the file back with the mcap library (through mcapio).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import IO, cast

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from common import messages as m
from services.recorder import mcapio
from services.recorder.recorder import SeqTracker, WriterThread, numbered_path
from tests.conftest import PYTHON, ServiceProcess, find_free_port, wait_until
from tests.services.recorder import helpers as h
from tests.services.recorder.conftest import wait_matching

RIG = "slipgrip/rig0"
WRENCH = f"{RIG}/force/wrench"
FRAME = f"{RIG}/camera/frame"
ODD = f"{RIG}/odd/key"


def _stats(session) -> dict:
    for reply in session.get(f"{RIG}/recorder/stats", timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def _start(procs, path, *extra: str):
    port = find_free_port()
    proc = procs(["-m", "services.recorder", "-o", str(path),
                  "--listen", f"tcp/127.0.0.1:{port}", *extra], name="recorder")
    return proc, port


def _publisher(session, key: str):
    """A publisher that waits rather than drops when zenoh's queue is full."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def _on_disk(path: Path, key: str = WRENCH) -> int:
    """Wrenches readable in the file now (a live recorder's file has no footer)."""
    try:
        return sum(1 for msg in mcapio.iter_messages(path) if msg.key == key)
    except mcapio.RecordingError:
        return 0


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _poison(t0: int) -> list[tuple[str, bytes]]:
    """Every odd header: (key, payload). None of them can be indexed by seq and stamp."""
    odd = [
        {"v": 1, "seq": 0, "stamp_ns": -1},  # the one of issue 14
        {"v": 1, "seq": 0, "stamp_ns": -(2**63)},
        {"v": 1, "seq": -5, "stamp_ns": t0},
        {"v": 1, "seq": 0, "stamp_ns": 2.0**70},  # huge: beyond uint64 (a float: msgpack has no bigger int)
        {"v": 1, "seq": 0, "stamp_ns": 1.7e18},  # float
        {"v": 1, "seq": 0, "stamp_ns": math.nan},
        {"v": 1, "seq": 0, "stamp_ns": math.inf},
        {"v": 1, "seq": "7", "stamp_ns": t0},  # strings
        {"v": 1, "seq": 0, "stamp_ns": str(t0)},
        {"v": 1, "seq": None, "stamp_ns": t0},
        {"v": 1, "seq": True, "stamp_ns": t0},  # bool is not an int here
        {"v": 1},  # missing fields
        {"v": 1, "seq": 3},
        {"v": 1, "stamp_ns": t0},
        {},
        {1: 2, b"seq": 3},  # keys that are not strings
        {"v": 1, "seq": 0, "stamp_ns": msgpack.Timestamp(1, 2)},
        {"v": 1, "seq": [0], "stamp_ns": {"a": 1}},
    ]
    payloads = [_pack(obj) for obj in odd]
    payloads += [
        b"",  # empty
        b"\xc1garbage",  # 0xc1: never used by msgpack
        b"not msgpack at all",
        _pack([1, 2, 3]),  # not a map
        _pack(42),
        b"\x83\xa3seq",  # cut short inside the map
        b"\x91" * 100_000,  # nested deeper than any decoder goes
        b"\xdf\xff\xff\xff\xff",  # a map claiming 4 billion entries
        os.urandom(16 * 1024 * 1024),  # 16 MB of noise
    ]
    keys = [WRENCH if i % 2 == 0 else ODD for i in range(len(payloads))]
    return list(zip(keys, payloads, strict=True))


def test_poison_payloads_are_counted_recorded_raw_and_never_fatal(procs, session_to, tmp_path):
    path = tmp_path / "poison.mcap"
    proc, port = _start(procs, path)
    session = session_to(port)
    pubs = {key: _publisher(session, key) for key in (WRENCH, ODD)}
    for pub in pubs.values():
        wait_matching(pub, 40)
    t0 = time.time_ns()
    poison = _poison(t0)
    for key, payload in poison:
        pubs[key].put(payload)
    # valid headers the file can hold, though odd: a seq far above (a new sequence,
    # not a gap of 2^63) and the largest stamp
    pubs[WRENCH].put(_pack({"v": 1, "seq": 2**63, "stamp_ns": 2**64 - 1}))
    # 16 MB cut short after its header: the header is all the recorder reads
    big = _pack({"v": 1, "seq": 0, "stamp_ns": t0, "data": b"\x00" * (16 * 1024 * 1024)})[:-10]
    pubs[ODD].put(big)
    for i in range(50):
        pubs[WRENCH].put(m.encode(h.wrench(i, t0 + i)))
    expected = {WRENCH: sum(k == WRENCH for k, _ in poison), ODD: sum(k == ODD for k, _ in poison)}

    seen: dict = {}

    def all_in() -> bool:
        stats = seen["stats"] = _stats(session)
        return (
            stats.get("rejected_by_key") == expected
            and stats["messages"].get(WRENCH) == 51
            and stats["messages"].get(ODD) == 1
        )

    try:
        wait_until(all_in, 30, what="the recorder to take every poison payload and 51 wrenches")
    except AssertionError:
        raise AssertionError(f"{seen.get('stats')}\n{proc.output()[-3000:]}") from None
    stats = _stats(session)
    assert proc.alive
    assert stats["rejected_headers"] == len(poison)
    assert stats["seq_gaps_total"] == 0  # the seq of 2^63 started a sequence of its own
    assert stats["seq_restarts"][WRENCH] == 1
    assert stats["error"] is None and stats["unwritable"] == 0
    proc.popen.send_signal(signal.SIGINT)
    assert proc.wait(30) == 0, proc.output()[-3000:]

    assert mcapio.check_file(path).complete
    got: dict[str, list[bytes]] = {WRENCH: [], ODD: []}
    with open(path, "rb") as f:  # the mcap library's own reader
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append(bytes(message.data))
    assert _wrench_seqs(got[WRENCH]) == list(range(50))
    for key, payload in poison:  # every poison payload is in the file, byte for byte
        assert payload in got[key]
    assert big in got[ODD]
    meta = mcapio.read_metadata(path)["recorder"]
    assert meta[f"rejected/{WRENCH}"] == str(expected[WRENCH])
    assert meta["rejected_headers"] == str(len(poison))


def _wrench_seqs(payloads: list[bytes]) -> list[int]:
    seqs = []
    for payload in payloads:
        try:
            seqs.append(m.decode(payload, m.Wrench).seq)
        except m.MessageError:  # the poison payloads beside the wrenches
            continue
    return seqs


def test_restart_with_the_same_output_keeps_the_first_file(procs, session_to, tmp_path):
    path = tmp_path / "run.mcap"
    proc, port = _start(procs, path)
    session = session_to(port)
    pub = _publisher(session, WRENCH)
    wait_matching(pub, 40)
    t0 = time.time_ns()
    for i in range(100):
        pub.put(m.encode(h.wrench(i, t0 + i)))
    wait_until(lambda: _on_disk(path) == 100, 30, what="100 wrenches in the file")
    proc.popen.send_signal(signal.SIGKILL)  # a crash: compose / slipgrip up restart it
    assert proc.wait(30) == -signal.SIGKILL
    first = _sha(path)
    size = path.stat().st_size

    again, port2 = _start(procs, path)  # the restart, same -o
    session2 = session_to(port2)
    pub2 = _publisher(session2, WRENCH)
    wait_matching(pub2, 40)
    new_path = wait_until(lambda: _stats(session2).get("path"), 30, what="the stats")
    assert new_path == str(tmp_path / "run.1.mcap")
    for i in range(30):
        pub2.put(m.encode(h.wrench(i, t0 + 1000 + i)))
    wait_until(lambda: _stats(session2)["messages"].get(WRENCH) == 30, 30, what="30 wrenches taken")
    again.popen.send_signal(signal.SIGINT)
    assert again.wait(30) == 0, again.output()[-3000:]
    assert "run.mcap exists: recording to" in again.output()

    assert _sha(path) == first and path.stat().st_size == size  # byte for byte
    assert [msg.seq for msg in mcapio.iter_messages(path) if msg.key == WRENCH] == list(range(100))
    second = tmp_path / "run.1.mcap"
    assert mcapio.is_complete(second)
    assert [msg.seq for msg in mcapio.iter_messages(second) if msg.key == WRENCH] == list(range(30))

    refused, _ = _start(procs, path, "--if-exists", "refuse")
    assert refused.wait(60) == 2
    assert "exists: not replacing it" in refused.output()
    assert _sha(path) == first and not (tmp_path / "run.2.mcap").exists()


def test_sigkill_keeps_everything_before_the_last_fsync(procs, session_to, tmp_path):
    path = tmp_path / "synced.mcap"
    # chunks would age out only after 30 s: the fsync alone closes them
    proc, port = _start(procs, path, "--fsync-s", "0.2", "--chunk-age-s", "10")
    session = session_to(port)
    pub = _publisher(session, WRENCH)
    wait_matching(pub, 40)
    t0 = time.time_ns()
    for i in range(300):
        pub.put(m.encode(h.wrench(i, t0 + i)))
    # with chunks this old, only an fsync (which closes the chunk) puts them in the file
    # (the fsync's flush makes them readable a moment before the fsync returns)
    wait_until(lambda: _on_disk(path) == 300 and _stats(session)["synced"] >= 300, 30,
               what="300 wrenches fsynced")
    fsyncs = _stats(session)["fsyncs"]
    assert fsyncs >= 1
    for i in range(300, 400):  # after the last fsync: may or may not survive
        pub.put(m.encode(h.wrench(i, t0 + i)))
    proc.popen.send_signal(signal.SIGKILL)
    assert proc.wait(30) == -signal.SIGKILL

    assert not mcapio.is_complete(path)
    seqs = [msg.seq for msg in mcapio.iter_messages(path) if msg.key == WRENCH]
    assert seqs[:300] == list(range(300))
    assert seqs == list(range(len(seqs)))  # a clean prefix
    print(f"fsyncs before the kill: {fsyncs}; messages readable after it: {len(seqs)} of 400")


def test_two_publishers_and_a_restart_on_one_key_are_no_gap(procs, session_to, tmp_path):
    path = tmp_path / "pubs.mcap"
    proc, port = _start(procs, path)
    session = session_to(port)
    camera = _publisher(session, FRAME)
    flood = _publisher(session, FRAME)  # a second publisher of frames (issue 14's flood)
    wait_matching(camera, 40)
    t0 = time.time_ns()
    sent = 0
    for i in range(40):
        camera.put(m.encode(h.frame(1000 + i, t0 + i)))  # a camera up for a while
        for j in range(5):
            flood.put(m.encode(h.frame(5 * i + j, t0 + i)))  # from 0, five times faster
        sent += 6
    for i in range(20):  # the camera restarts: seq from 0
        camera.put(m.encode(h.frame(i, t0 + 100 + i)))
        sent += 1
    for seq in (20, 21, 25):  # then a real gap of three on the restarted camera
        camera.put(m.encode(h.frame(seq, t0 + 200 + seq)))
        sent += 1
    wait_until(lambda: _stats(session).get("messages", {}).get(FRAME) == sent, 30,
               what=f"{sent} frames")
    stats = _stats(session)
    assert stats["seq_gaps"][FRAME] == 3
    assert stats["seq_restarts"][FRAME] == 2  # the flood's sequence and the camera's restart
    proc.popen.send_signal(signal.SIGINT)
    assert proc.wait(30) == 0
    assert mcapio.read_metadata(path)["recorder"][f"gaps/{FRAME}"] == "3"


def test_seq_tracker_gaps_are_per_publisher():
    tracker = SeqTracker()
    t = 0
    for a in range(100, 110):  # two publishers interleaved
        t += 1
        tracker.observe("k", a, t)
        tracker.observe("k", a - 100, t)
    assert tracker.gaps == {"k": 0} and tracker.restarts == {"k": 1}
    tracker.observe("k", 112, t)  # 110 and 111 of the first are lost
    tracker.observe("k", 10, t)
    assert tracker.gaps == {"k": 2}
    tracker.observe("k", 10**12, t)  # no gap of 10^12: a sequence of its own
    assert tracker.gaps == {"k": 2} and tracker.restarts == {"k": 2}
    # a restart to 0: the old sequences are forgotten once idle for 2 s while the new one runs
    for seq in range(111):  # 2.2 s
        t += 20_000_000
        tracker.observe("k", seq, t)
    assert tracker.restarts == {"k": 3} and tracker.gaps == {"k": 2}
    # 111 to 114 lost: the gap is the new sequence's, though the old one stopped at 112
    tracker.observe("k", 115, t)
    assert tracker.gaps == {"k": 6}


class _StuckFile:
    """A raw file whose writes wait until ``release`` is set."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.size = 0

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.size

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.size

    def write(self, b) -> int:
        self.release.wait()
        self.size += len(b)
        return len(b)

    def flush(self) -> None:
        self.release.wait()


def test_full_backlog_drops_and_counts_without_holding_the_caller_back():
    stuck = _StuckFile()
    stuck.release.set()
    writer = mcapio.RecordingWriter(cast(IO[bytes], stuck), chunk_size_bytes=64 * 1024)  # a duck-typed raw file
    stuck.release.clear()  # from now on the disk hangs
    thread = WriterThread(writer, chunk_age_s=0.05, max_queue_bytes=1 << 20, on_error=print,
                          overflow="drop")
    thread.start()
    payload = os.urandom(200_000)
    accepted = [thread.put(WRENCH, payload, i, i, i) for i in range(20)]  # 4 MB, 1 MiB backlog
    assert thread.overflow_dropped == accepted.count(False) > 0
    assert thread.waits == 0
    stuck.release.set()
    thread.stop({})
    assert thread.written == accepted.count(True)


def test_export_of_a_nan_wrench_completes_with_the_count(tmp_path):
    src = tmp_path / "nan.mcap"
    with mcapio.RecordingWriter(src) as writer:
        for i in range(10):
            fields = m.encode(h.wrench(i, h.T0_NS + i))
            if i == 4:  # encode() refuses NaN: the bad wrench is packed by hand
                obj = msgpack.unpackb(fields)
                obj["force_n"] = [math.nan, 0.4, -2.0]
                fields = _pack(obj)
            writer.write(WRENCH, fields, h.T0_NS + i, h.T0_NS + i, i)
        writer.write(WRENCH, b"\xc1 not msgpack", h.T0_NS + 20, h.T0_NS + 20, 20)
    dst = tmp_path / "fox.mcap"
    export = ServiceProcess([PYTHON, "-m", "services.cli", "export", "--foxglove", str(src), str(dst)],
                            tmp_path / "export.log")
    code = export.wait(60)
    out = export.output()
    assert code == 0, out
    assert "wrote 10 messages" in out and "skipped 1 that did not decode" in out
    assert "1 with NaN or infinity written as null" in out
    with open(dst, "rb") as f:
        msgs = [(ch.topic, json.loads(msg.data)) for _, ch, msg in make_reader(f).iter_messages()]
    assert [obj["seq"] for _, obj in msgs] == list(range(10))
    assert msgs[4][1]["force_n"] == [None, 0.4, -2.0]
    assert msgs[4][1]["tangential_force_n"] is None
    assert msgs[3][1]["tangential_force_n"] == pytest.approx(0.5)


def test_numbered_path():
    assert numbered_path("/d/run.mcap", 1) == "/d/run.1.mcap"
    assert numbered_path("/d/run", 2) == "/d/run.2"
