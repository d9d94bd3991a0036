"""The recorder's memory over a long recording: the MCAP summary it holds (chunk
indexes, one a chunk) packed as bytes, the file unchanged; the tracemalloc diagnostic."""

from __future__ import annotations

import io
import logging
import tracemalloc

from mcap.reader import make_reader

from common import messages as m
from services.recorder import mcapio
from services.recorder.recorder import MemoryTrace
from tests.services.recorder import helpers as h

KEYS = [f"slipgrip/rig0/k{i}/wrench" for i in range(12)]  # a rig's dozen channels


def _record(out, chunks: int, on_chunk=None) -> mcapio.RecordingWriter:
    """``chunks`` chunks of one wrench on each of KEYS, closed by flush() as the
    recorder's writer thread does every chunk_age_s."""
    writer = mcapio.RecordingWriter(out, metadata={"slipgrip": {"rig": "rig0"}})
    for c in range(chunks):
        stamp = h.T0_NS + c * 500_000_000
        for k, key in enumerate(KEYS):
            writer.write(key, m.encode(h.wrench(c, stamp + k)), stamp + k + 1000, stamp + k, c)
        writer.flush()
        if on_chunk is not None:
            on_chunk(c)
    return writer


def test_packed_chunk_indexes_leave_the_file_byte_identical(monkeypatch):
    packed, plain = io.BytesIO(), io.BytesIO()
    writer = _record(packed, 40)
    assert writer.summary_bytes_held > 40 * (77 + 10 * len(KEYS)) - 1
    writer.close()
    monkeypatch.setattr(mcapio, "_held_chunk_indexes", lambda w: None)  # the library as it is
    unpacked = _record(plain, 40)
    assert unpacked.summary_bytes_held == 0
    unpacked.close()
    assert packed.getvalue() == plain.getvalue()
    summary = make_reader(io.BytesIO(packed.getvalue())).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 40
    assert all(len(ci.message_index_offsets) == len(KEYS) for ci in summary.chunk_indexes)


def test_the_summary_held_grows_by_its_packed_record_a_chunk(tmp_path):
    """Python memory held per chunk, after the file's first chunks: about the chunk
    index record (77 + 10 bytes a channel = 197 B here), where the library's objects
    take over 1 KB."""
    marks: dict[int, int] = {}

    def mark(c: int) -> None:
        if c == 49:
            tracemalloc.start()  # what is allocated from here on and still held at the end
        elif c == 299:
            marks[c] = tracemalloc.get_traced_memory()[0]

    try:
        writer = _record(tmp_path / "long.mcap", 300, mark)
    finally:
        tracemalloc.stop()
    held = writer.summary_bytes_held
    writer.close()
    per_chunk = marks[299] / 250
    record = 77 + 10 * len(KEYS)
    assert held == 300 * record
    assert per_chunk < 2 * record, f"{per_chunk:.0f} B of Python memory a chunk"
    assert len(list(mcapio.iter_messages(tmp_path / "long.mcap"))) == 300 * len(KEYS)


def test_memory_trace_logs_the_growth_since_its_first_snapshot(caplog):
    trace = MemoryTrace(top=3)
    tracemalloc.start(4)
    try:
        assert MemoryTrace.enabled()
        with caplog.at_level(logging.INFO, logger="services.recorder.recorder"):
            trace.check()
            kept = [bytearray(1000) for _ in range(500)]
            trace.check()
    finally:
        tracemalloc.stop()
    assert len(kept) == 500
    assert "first snapshot" in caplog.records[0].getMessage()
    growth = caplog.records[1].getMessage()
    assert "growth since the first snapshot" in growth
    assert "test_memory.py" in growth.splitlines()[1]
