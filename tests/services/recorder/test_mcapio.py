"""MCAP writing and reading: no network, real files read back by the mcap reader."""

from __future__ import annotations

import json
import os
import random

import msgpack
import pytest
from mcap.reader import make_reader

from common import messages as m
from services.recorder import mcapio
from tests.services.recorder import helpers as h

FRAME_KEY = "slipgrip/rig0/camera/frame"
WRENCH_KEY = "slipgrip/rig0/force/wrench"


def _write_sample(path, n=50):
    written = []
    with mcapio.RecordingWriter(path, metadata={"slipgrip": {"rig": "rig0"}}) as writer:
        for i in range(n):
            stamp = h.T0_NS + i * 5_000_000
            for key, msg in ((FRAME_KEY, h.frame(i, stamp)), (WRENCH_KEY, h.wrench(i, stamp))):
                payload = m.encode(msg)
                writer.write(key, payload, stamp + 1000, stamp, i)
                written.append((key, payload, stamp + 1000, stamp, i))
    return written


def test_round_trip_is_byte_identical_in_log_time_order(tmp_path):
    path = tmp_path / "a.mcap"
    written = _write_sample(path)
    got = list(mcapio.iter_messages(path))
    assert [tuple(g) for g in got] == sorted(written, key=lambda w: w[2])
    assert m.decode(got[0].payload, m.Frame).width == 32


def test_channels_schemas_and_crcs(tmp_path):
    path = tmp_path / "a.mcap"
    _write_sample(path, n=10)
    check = mcapio.check_file(path)
    assert check.complete
    assert check.message_counts == {FRAME_KEY: 10, WRENCH_KEY: 10}
    assert check.schemas[FRAME_KEY] == ("slipgrip.Frame", "jsonschema")
    assert check.encodings[WRENCH_KEY] == "msgpack"
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        schema = next(s for s in summary.schemas.values() if s.name == "slipgrip.Wrench")
        body = json.loads(schema.data)
        assert body["properties"]["force_n"]["maxItems"] == 3
        assert "force_n" in body["required"]
        assert len(list(reader.iter_messages())) == 20


def test_corrupt_chunk_fails_crc(tmp_path):
    path = tmp_path / "a.mcap"
    _write_sample(path, n=20)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(mcapio.RecordingError):
        mcapio.check_file(path)


def test_cut_short_file_reads_up_to_last_flushed_chunk(tmp_path):
    path = tmp_path / "cut.mcap"
    writer = mcapio.RecordingWriter(path, metadata={"slipgrip": {"command": "test"}})
    for i in range(30):
        writer.write(WRENCH_KEY, m.encode(h.wrench(i, h.T0_NS + i)), h.T0_NS + i, h.T0_NS + i, i)
    writer.flush()
    flushed_size = path.stat().st_size
    for i in range(30, 40):  # in the open chunk: lost
        writer.write(WRENCH_KEY, m.encode(h.wrench(i, h.T0_NS + i)), h.T0_NS + i, h.T0_NS + i, i)
    # simulate a kill: the file as it is on disk, plus half a record of garbage
    with open(path, "ab") as f:
        f.write(b"\x06\xff\xff")
    assert path.stat().st_size == flushed_size + 3
    assert not mcapio.is_complete(path)
    seqs = [msg.seq for msg in mcapio.iter_messages(path)]
    assert seqs == list(range(30))
    assert mcapio.read_metadata(path) == {"slipgrip": {"command": "test"}}
    writer.abandon()


def test_key_filter_is_a_zenoh_expression(tmp_path):
    path = tmp_path / "a.mcap"
    _write_sample(path, n=5)
    keys = {msg.key for msg in mcapio.iter_messages(path, keys="slipgrip/*/force/**")}
    assert keys == {WRENCH_KEY}
    assert list(mcapio.iter_messages(path, keys="slipgrip/rig1/**")) == []
    both = {msg.key for msg in mcapio.iter_messages(path, keys=[FRAME_KEY, "slipgrip/*/force/*"])}
    assert both == {FRAME_KEY, WRENCH_KEY}


def test_unknown_key_gets_no_schema(tmp_path):
    path = tmp_path / "a.mcap"
    with mcapio.RecordingWriter(path) as writer:
        writer.write("slipgrip/rig0/custom/thing", msgpack.packb({"x": 1}), 1, 1, 0)
    check = mcapio.check_file(path)
    assert check.message_counts == {"slipgrip/rig0/custom/thing": 1}
    assert "slipgrip/rig0/custom/thing" not in check.schemas


def test_read_header_takes_seq_and_stamp():
    payload = m.encode(h.frame(41, h.T0_NS + 9))
    assert mcapio.read_header(payload) == (41, h.T0_NS + 9)
    late = msgpack.packb({"data": b"x" * 5000, "stamp_ns": 5, "seq": 2})
    assert mcapio.read_header(late) == (2, 5)
    with pytest.raises(ValueError):
        mcapio.read_header(b"\x93\x01\x02\x03")
    with pytest.raises(ValueError):
        mcapio.read_header(msgpack.packb({"seq": "1", "stamp_ns": 2}))


def _header_or_error(read, payload: bytes) -> tuple[int, int] | str:
    try:
        return read(payload)
    except ValueError:
        return "ValueError"


def test_read_header_fast_path_reads_what_the_streaming_one_reads():
    """The encoder's header, matched whole, against the entry-by-entry unpacking: the
    same (seq, stamp_ns) or the same ValueError on every edge value, every way an int
    can be packed, every truncation and every one-byte change of a header."""
    edges = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**64 - 1]
    payloads = [m.encode(h.wrench(seq, stamp)) for seq in edges for stamp in edges]
    payloads += [m.encode(h.frame(41, h.T0_NS + 9)), m.encode(h.slip(3, h.T0_NS, 0.4))]
    for seq, stamp in [(5, 7), (300, 2**40)]:  # ints not in their shortest form
        for wide in (b"\xcc", b"\xcd", b"\xce", b"\xcf"):
            size = {b"\xcc": 1, b"\xcd": 2, b"\xce": 4, b"\xcf": 8}[wide]
            if seq < 256**size and stamp < 256**size:
                payloads.append(b"\x85\xa1v\x01\xa3seq" + wide + seq.to_bytes(size, "big")
                                + b"\xa8stamp_ns" + wide + stamp.to_bytes(size, "big") + b"\xa1x\xc0\xa1y\xc3")
    payloads.append(msgpack.packb({"v": 1, "seq": 2, "stamp_ns": 3, **{f"f{i}": i for i in range(20)}}))  # map16
    payloads += [b"\x82\xa1v\x01\xa3seq\x05\xa8stamp_ns\x06", b"\xde\x00\x02\xa1v\x01\xa3seq\x05\xa8stamp_ns\x06"]
    rng = random.Random(7)
    header = m.encode(h.wrench(70000, h.T0_NS))
    cases = list(payloads)
    cases += [header[:n] for n in range(len(header))]
    cases += [header[:i] + bytes([b]) + header[i + 1 :] for i in range(40) for b in rng.sample(range(256), 24)]
    for payload in cases:
        assert _header_or_error(mcapio.read_header, payload) == _header_or_error(
            mcapio._read_header_streaming, payload
        ), payload[:40]
    assert all(isinstance(_header_or_error(mcapio.read_header, p), tuple) for p in payloads[:-2])
    assert [bool(mcapio._ENCODER_HEADER.match(p)) for p in payloads] == [True] * (len(payloads) - 2) + [False] * 2


def test_json_schema_nullable_fields_are_optional():
    schema = mcapio.json_schema_for(m.GripCommand)
    assert "mu_hat" not in schema["required"]
    assert schema["properties"]["mu_hat"] == {"anyOf": [{"type": "number"}, {"type": "null"}]}
    assert {"v", "seq", "stamp_ns", "grip_force_n"} <= set(schema["required"])


def test_unwritable_path_is_a_clear_error(tmp_path):
    with pytest.raises(mcapio.RecordingError, match="cannot create"):
        mcapio.RecordingWriter(tmp_path / "no" / "such" / "dir.mcap")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_full_disk_is_a_clear_error():
    with pytest.raises(mcapio.RecordingError, match="No space left"):
        mcapio.RecordingWriter("/dev/full")


def test_not_mcap_is_a_clear_error(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello, not mcap at all")
    with pytest.raises(mcapio.RecordingError):
        list(mcapio.iter_messages(path))


def test_write_message_takes_seq_and_stamp_from_the_message(tmp_path):
    path = tmp_path / "w.mcap"
    with mcapio.RecordingWriter(path) as writer:
        payload = writer.write_message(WRENCH_KEY, h.wrench(7, h.T0_NS + 3))
        writer.write_message(WRENCH_KEY, h.wrench(8, h.T0_NS + 4), log_time_ns=h.T0_NS + 99)
    first, second = mcapio.iter_messages(path)
    assert first == (WRENCH_KEY, payload, h.T0_NS + 3, h.T0_NS + 3, 7)
    assert (second.log_time_ns, second.publish_time_ns, second.seq) == (h.T0_NS + 99, h.T0_NS + 4, 8)
