"""MCAP files of slipgrip recordings: writing, reading back, JSON schemas.

A recording holds one channel per full key (``slipgrip/<rig>/<key>``), message
encoding ``msgpack`` (the payload exactly as it was on the wire), and a JSON
schema (schema encoding ``jsonschema``) derived from the message dataclass of
``common.messages`` for the key. Per message: log time = receive time,
publish time = the message's ``stamp_ns``, sequence = its ``seq``.

Everything here is plain file I/O with no network, so the recorder, replay,
plot, export and the offline estimator all share it:

    with RecordingWriter("out.mcap", metadata={"slipgrip": {...}}) as writer:
        writer.write(key, payload, log_time_ns, publish_time_ns, seq)

    for msg in iter_messages("out.mcap"):          # log-time order
        msg.key, msg.payload, msg.log_time_ns, msg.publish_time_ns, msg.seq

A file cut short (the writer was killed) is read up to its last complete chunk.
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import logging
import os
import re
import struct
import types
import typing
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, NamedTuple

import msgpack
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common import keys
from common.errors import SlipgripError
from common.messages import encode

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "slipgrip"
SCHEMA_NAME_PREFIX = "slipgrip."
# Bounded chunks: at most this many uncompressed bytes are held before a chunk
# is compressed and written (the age bound is the caller's, see flush()).
DEFAULT_CHUNK_SIZE_BYTES = 4 * 1024 * 1024


class RecordingError(SlipgripError):
    """A recording could not be written or read (unwritable path, full disk,
    not an MCAP file, a CRC mismatch)."""


class RecordingExistsError(RecordingError):
    """The output file exists and the writer was told never to replace one."""


class RecordedMessage(NamedTuple):
    """One message of a recording, as it was on the wire."""

    key: str  # full key, slipgrip/<rig>/<key>
    payload: bytes  # msgpack, byte-identical to what was received
    log_time_ns: int  # receive time, CLOCK_REALTIME ns
    publish_time_ns: int  # the message's stamp_ns
    seq: int  # the message's seq


# --- JSON schemas ----------------------------------------------------------------------


def _json_type(hint: Any) -> dict[str, Any]:
    """JSON schema of one Python type hint (the subset used by common.messages)."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [_json_type(arg) for arg in args]
        return options[0] if len(options) == 1 else {"anyOf": options}
    if hint is type(None):
        return {"type": "null"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is float:
        return {"type": "number"}
    if hint is str:
        return {"type": "string"}
    if hint in (bytes, bytearray):
        # msgpack bin; in a JSON rendering it is base64 text
        return {"type": "string", "contentEncoding": "base64"}
    if origin in (list, tuple) or hint in (list, tuple):
        if origin is tuple and args and args[-1] is not Ellipsis:
            item_types = [_json_type(arg) for arg in args]
            first = item_types[0]
            items = first if all(t == first for t in item_types) else {}
            return {"type": "array", "items": items, "minItems": len(args), "maxItems": len(args)}
        return {"type": "array", "items": _json_type(args[0]) if args else {}}
    if origin is dict or hint is dict:
        value = _json_type(args[1]) if len(args) == 2 else {}
        return {"type": "object", "additionalProperties": value}
    if hint is typing.Any:
        return {}
    return {}


def json_schema_for(cls: type) -> dict[str, Any]:
    """JSON schema (draft 2020-12) of a message dataclass as encoded on the wire.

    ``v`` (the schema version written by ``encode``) is added; every field is
    required except the nullable ones (as ``common.messages.decode`` checks). Raises TypeError if ``cls`` is not a dataclass.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    properties: dict[str, Any] = {"v": {"type": "integer"}}
    required = ["v"]
    for field in dataclasses.fields(cls):
        if not field.init or field.name.startswith("_"):
            continue
        properties[field.name] = _json_type(hints.get(field.name, Any))
        hint = hints.get(field.name, Any)
        nullable = type(None) in typing.get_args(hint) or hint is type(None)
        if not nullable:  # the contract: every field is required except the nullable ones
            required.append(field.name)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_NAME_PREFIX + cls.__name__,
        "type": "object",
        "properties": properties,
        "required": required,
    }


def message_type_for_key(full_key: str) -> type | None:
    """The message dataclass of a full key, or None when the key is not one of ours.

    Uses ``common.keys.message_type_for`` on the part after ``slipgrip/<rig>/``.
    """
    try:
        return keys.message_type_for(full_key)
    except ValueError:  # a bad key
        return None


def schema_for_key(full_key: str) -> tuple[str, bytes] | None:
    """(schema name, JSON schema bytes) of a full key, or None if it has no known type."""
    cls = message_type_for_key(full_key)
    if cls is None:
        return None
    data = json.dumps(json_schema_for(cls), sort_keys=True).encode()
    return SCHEMA_NAME_PREFIX + cls.__name__, data


# --- header decoding ----------------------------------------------------------------------


UINT64_MAX = (1 << 64) - 1  # MCAP times are uint64


# The header as common.messages.encode writes it: a map of 3 or more entries (fixmap or
# map16) opening with "v" (a positive fixint), "seq" and "stamp_ns" (unsigned ints, in
# their shortest form or not). What matches is read exactly as _read_header_streaming
# reads it; anything else goes the streaming way.
_UINT = rb"(?:([\x00-\x7f])|\xcc(.)|\xcd(.{2})|\xce(.{4})|\xcf(.{8}))"
_ENCODER_HEADER = re.compile(
    rb"(?:[\x83-\x8f]|\xde(?!\x00[\x00-\x02]).{2})\xa1v[\x00-\x7f]\xa3seq" + _UINT + rb"\xa8stamp_ns" + _UINT,
    re.DOTALL,
)


def read_header(payload: bytes) -> tuple[int, int]:
    """``(seq, stamp_ns)`` of a msgpack message, decoding only those two fields.

    Stops at the first map entries when the encoder writes them first (it
    does); the rest of the payload (a frame's pixels) is not touched. Raises
    ValueError when the payload is not a msgpack map with integer seq and
    stamp_ns in [0, 2^64) (what an MCAP message can carry).
    """
    found = _ENCODER_HEADER.match(payload)
    if found is None:
        return _read_header_streaming(payload)
    g = found.groups()  # one of each five is the int's big-endian bytes
    return (
        int.from_bytes(g[0] or g[1] or g[2] or g[3] or g[4], "big"),
        int.from_bytes(g[5] or g[6] or g[7] or g[8] or g[9], "big"),
    )


def _read_header_streaming(payload: bytes) -> tuple[int, int]:
    """``read_header`` for any payload: the map's entries unpacked one by one until
    seq and stamp_ns are both found."""
    unpacker = msgpack.Unpacker(io.BytesIO(payload), read_size=256, raw=False)
    try:
        count = unpacker.read_map_header()
        seq = stamp_ns = None
        for _ in range(count):
            name = unpacker.unpack()
            if name == "seq":
                seq = unpacker.unpack()
            elif name == "stamp_ns":
                stamp_ns = unpacker.unpack()
            else:
                unpacker.skip()
            if seq is not None and stamp_ns is not None:
                break
    except (msgpack.UnpackException, ValueError, TypeError) as err:
        raise ValueError(f"not a msgpack map: {err}") from err
    if type(seq) is not int or type(stamp_ns) is not int:
        raise ValueError(f"seq and stamp_ns must be integers, got {seq!r} and {stamp_ns!r}")
    if not (0 <= seq <= UINT64_MAX and 0 <= stamp_ns <= UINT64_MAX):
        raise ValueError(f"seq and stamp_ns must be in [0, 2^64), got {seq} and {stamp_ns}")
    return seq, stamp_ns


# --- writing ------------------------------------------------------------------------------


class PackedRecord:
    """One summary record (a ChunkIndex) held as its serialised bytes.

    The MCAP writer keeps a ChunkIndex object per chunk for the summary it writes
    at the end: about 1.2 KB of Python objects each (a dataclass, a dict of the
    message index offset of every channel, their ints), 8 MB an hour at the
    recorder's two chunks a second. Its record is 77 + 10 bytes a channel; this
    holds exactly that and writes it back unchanged (``write``, as the writer's
    ``finish`` calls it).
    """

    __slots__ = ("data",)

    def __init__(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.data = builder.end()

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


def _held_chunk_indexes(writer: Writer) -> list[Any] | None:
    """The writer's list of chunk indexes for the summary (mcap-python keeps it in
    a private attribute), or None when this version of the library has no such list
    (then nothing is packed: the file is the same, only the memory differs)."""
    held = getattr(writer, "_Writer__chunk_indices", None)
    return held if isinstance(held, list) else None


class RecordingWriter:
    """Writes a slipgrip recording: one channel per full key, zstd chunks.

    ``path`` is a file name or a binary stream. ``metadata`` records
    (name -> {str: str}) are written at the start, so they survive a kill.
    Raises RecordingError when the file cannot be created or written (the
    cause, e.g. ENOSPC, is chained).
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | IO[bytes],
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        metadata: dict[str, dict[str, str]] | None = None,
        schema_for: Callable[[str], tuple[str, bytes] | None] = schema_for_key,
        message_encoding: str = MESSAGE_ENCODING,
        exclusive: bool = False,
    ) -> None:
        """``exclusive``: create ``path`` only if it does not exist (O_EXCL), else
        RecordingExistsError; an existing file is never truncated."""
        if chunk_size_bytes <= 0:
            raise ValueError(f"chunk_size_bytes must be > 0, got {chunk_size_bytes}")
        self.path = path if isinstance(path, (str, os.PathLike)) else getattr(path, "name", "<stream>")
        self._own_stream = isinstance(path, (str, os.PathLike))
        try:
            self._stream: IO[bytes] = (
                open(path, "xb" if exclusive else "wb")  # noqa: SIM115
                if isinstance(path, (str, os.PathLike))
                else path
            )
        except FileExistsError as err:
            raise RecordingExistsError(f"{path} exists: not replacing it") from err
        except OSError as err:
            raise RecordingError(f"cannot create {path}: {err.strerror or err}") from err
        self._writer = Writer(
            self._stream,
            chunk_size=chunk_size_bytes,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._chunk_indexes = _held_chunk_indexes(self._writer)
        self._packed = 0  # chunk indexes packed so far (PackedRecord)
        self._packed_bytes = 0
        self._schema_for = schema_for
        self._message_encoding = message_encoding
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self.message_count = 0
        self._guard(lambda: self._writer.start(profile=PROFILE))
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)
        self.flush()  # the header and metadata reach the file now: a bad path fails here

    def _guard(self, action: Callable[[], object]) -> None:
        try:
            action()
        except OSError as err:
            raise RecordingError(f"cannot write {self.path}: {err.strerror or err}") from err

    def _channel_id(self, key: str) -> int:
        channel_id = self._channels.get(key)
        if channel_id is not None:
            return channel_id
        schema_id = 0
        schema = self._schema_for(key)
        if schema is not None:
            name, data = schema
            schema_id = self._schemas.get(name, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(name, SCHEMA_ENCODING, data)
                self._schemas[name] = schema_id
        channel_id = self._writer.register_channel(key, self._message_encoding, schema_id)
        self._channels[key] = channel_id
        return channel_id

    def write(
        self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int
    ) -> None:
        """Append one message on ``key`` (a full key); times in ns. Raises RecordingError
        on a write error, ValueError (before anything is written) for a time outside
        MCAP's uint64."""
        if self._closed:
            raise RecordingError(f"{self.path} is closed")
        if not (0 <= log_time_ns <= UINT64_MAX and 0 <= publish_time_ns <= UINT64_MAX):
            raise ValueError(
                f"times must be in [0, 2^64): log {log_time_ns}, publish {publish_time_ns}"
            )
        channel_id = self._channel_id(key)
        self._guard(
            lambda: self._writer.add_message(
                channel_id,
                log_time=log_time_ns,
                data=payload,
                publish_time=publish_time_ns,
                sequence=seq & 0xFFFFFFFF,  # the MCAP field is uint32
            )
        )
        self.message_count += 1
        self._pack_chunk_indexes()

    def _pack_chunk_indexes(self) -> None:
        """The chunk indexes written since the last call, as PackedRecord: the summary
        the writer holds grows by about 250 bytes a chunk instead of 1.2 KB."""
        held = self._chunk_indexes
        if held is None:
            return
        while self._packed < len(held):
            packed = held[self._packed] = PackedRecord(held[self._packed])
            self._packed_bytes += len(packed.data)
            self._packed += 1

    @property
    def summary_bytes_held(self) -> int:
        """Bytes of chunk index the writer holds for the summary (grows by one record
        a chunk: the summary's size, less its fixed part); 0 when not known."""
        return self._packed_bytes

    def write_message(self, key: str, msg: Any, log_time_ns: int | None = None) -> bytes:
        """Encode a ``common.messages`` message and append it on ``key`` (a full key):
        publish time and sequence from its ``stamp_ns`` and ``seq``, log time
        ``log_time_ns`` (default: its ``stamp_ns``). Returns the payload written.
        Raises MessageError for an invalid message, RecordingError on a write error."""
        payload = encode(msg)
        stamp_ns = int(msg.stamp_ns)
        self.write(key, payload, stamp_ns if log_time_ns is None else log_time_ns, stamp_ns,
                   int(msg.seq))
        return payload

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (string values only). Raises RecordingError."""
        clean = {str(k): str(v) for k, v in data.items()}
        self._guard(lambda: self._writer.add_metadata(name, clean))

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS, so a kill
        after this loses nothing written before it. Raises RecordingError."""

        def _flush() -> None:
            self._writer.flush()
            self._stream.flush()

        self._guard(_flush)
        self._pack_chunk_indexes()

    def sync(self) -> bool:
        """``flush()``, then fsync the file: what was written survives a crash of the
        machine too. False (nothing synced) for a stream without a file descriptor
        or a file that cannot be synced (/dev/null); raises RecordingError on an
        I/O error."""
        self.flush()
        try:
            fd = self._stream.fileno()
        except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is both
            return False
        try:
            os.fsync(fd)
        except OSError as err:
            if err.errno in (errno.EINVAL, errno.EROFS, errno.ENOTSUP):
                return False  # a special file: nothing to sync
            raise RecordingError(f"cannot sync {self.path}: {err.strerror or err}") from err
        return True

    def close(self) -> None:
        """Write the summary, the indexes and the footer, and close the file."""
        if self._closed:
            return
        self._closed = True
        try:
            self._guard(self._writer.finish)
            self._guard(self._stream.flush)
            if self._own_stream:
                self.sync_quietly()
        finally:
            if self._own_stream:
                self._stream.close()

    def sync_quietly(self) -> None:
        """fsync the file if it can be, logging (not raising) a failure (at close)."""
        try:
            os.fsync(self._stream.fileno())
        except (AttributeError, OSError, ValueError) as err:
            log.debug("fsync of %s: %s", self.path, err)

    def abandon(self) -> None:
        """Close the file without finishing it (after a write error)."""
        self._closed = True
        if self._own_stream:
            try:
                self._stream.close()
            except OSError as err:
                log.debug("closing %s after an error: %s", self.path, err)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
        else:
            self.abandon()


# --- reading ------------------------------------------------------------------------------


KeyFilter = Callable[[str], bool]


def key_filter(key_expr: str | None) -> KeyFilter:
    """A predicate on full keys from a zenoh key expression (``None``: every key)."""
    if not key_expr:
        return lambda key: True
    import zenoh

    expr = zenoh.KeyExpr(key_expr)
    cache: dict[str, bool] = {}

    def matches(key: str) -> bool:
        hit = cache.get(key)
        if hit is None:
            hit = cache[key] = expr.intersects(zenoh.KeyExpr(key))
        return hit

    return matches


def is_complete(path: str | os.PathLike[str]) -> bool:
    """True when the file ends with an MCAP footer and magic (it was finished)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < 8 + 29:
                return False
            f.seek(size - 8)
            return f.read(8) == b"\x89MCAP0\r\n"
    except OSError as err:
        raise RecordingError(f"cannot read {path}: {err.strerror or err}") from err


_MAGIC = b"\x89MCAP0\r\n"


def _complete_prefix_size(f: IO[bytes], size: int) -> int:
    """Bytes from the start of ``f`` up to the end of its last complete record.

    Walks the record headers (opcode, length) of the data section; a record
    whose length runs past the end of the file is the one a kill cut off.
    """
    pos = len(_MAGIC)
    while pos + 9 <= size:
        f.seek(pos)
        header = f.read(9)
        length = struct.unpack_from("<Q", header, 1)[0]
        if pos + 9 + length > size:
            break
        pos += 9 + length
    return min(pos, size)


class _Prefix(io.RawIOBase):
    """The first ``limit`` bytes of a binary file, as a readable stream."""

    def __init__(self, f: IO[bytes], limit: int) -> None:
        self._f = f
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        n = min(len(buffer), self._left)
        if n <= 0:
            return 0
        data = self._f.read(n)
        buffer[: len(data)] = data
        self._left -= len(data)
        return len(data)


def _stream_records(path: str | os.PathLike[str], validate_crcs: bool) -> Iterator[Any]:
    """Records of a file in file order; a record cut off at the end (a killed
    writer) and everything after it is left out."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(len(_MAGIC)) != _MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        complete = is_complete(path)
        limit = size if complete else _complete_prefix_size(f, size)
        f.seek(0)
        reader = StreamReader(
            io.BufferedReader(_Prefix(f, limit), buffer_size=1 << 20),
            validate_crcs=validate_crcs,
        )
        try:
            yield from reader.records
        except EndOfFile:
            if complete:
                raise
            log.info("%s ends without a footer (cut short); read up to byte %s of %s",
                     path, limit, size)


def iter_messages(
    path: str | os.PathLike[str],
    *,
    keys: str | Sequence[str] | KeyFilter | None = None,
    validate_crcs: bool = True,
) -> Iterator[RecordedMessage]:
    """The messages of a recording in log-time order, optionally only some keys.

    ``keys`` is a zenoh key expression, a list of them (a key matching any is
    kept), or a predicate on full keys. A finished
    file is read through its index; a file cut short (killed writer) is read
    sequentially up to its last complete chunk, in file order (the recorder
    writes in log-time order). Raises RecordingError for a file that is not
    MCAP or fails a CRC check.
    """
    if callable(keys):
        wanted = keys
    elif isinstance(keys, str) or keys is None:
        wanted = key_filter(keys)
    else:
        filters = [key_filter(expr) for expr in keys]

        def wanted(key: str) -> bool:
            return any(f(key) for f in filters)

    try:
        if is_complete(path):
            with open(path, "rb") as f:
                reader = make_reader(f, validate_crcs=validate_crcs)
                for _schema, channel, message in reader.iter_messages(
                    topics=None, log_time_order=True
                ):
                    if wanted(channel.topic):
                        yield _recorded(channel, message)
            return
        channels: dict[int, Channel] = {}
        for record in _stream_records(path, validate_crcs):
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                known = channels.get(record.channel_id)
                if known is not None and wanted(known.topic):
                    yield _recorded(known, record)
    except (McapError, ValueError, struct.error, zstandard.ZstdError) as err:
        # CRCValidationError is a ValueError; a corrupt chunk fails zstd
        raise RecordingError(f"{path}: {err}") from err


def _recorded(channel: Channel, message: Message) -> RecordedMessage:
    return RecordedMessage(
        channel.topic, bytes(message.data), message.log_time, message.publish_time,
        message.sequence,
    )


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Every metadata record of a recording, name -> {key: value}; a later
    record of the same name updates the earlier one. Works on files cut short."""
    out: dict[str, dict[str, str]] = {}
    try:
        records: Iterable[Any] = _stream_records(path, validate_crcs=False)
        for record in records:
            if isinstance(record, Metadata):
                out.setdefault(record.name, {}).update(record.metadata)
    except (McapError, ValueError, struct.error, zstandard.ZstdError) as err:
        raise RecordingError(f"{path}: {err}") from err
    return out


class FileCheck(NamedTuple):
    """What ``check_file`` found."""

    complete: bool  # finished with summary and footer
    message_counts: dict[str, int]  # per full key
    schemas: dict[str, tuple[str, str]]  # full key -> (schema name, schema encoding)
    encodings: dict[str, str]  # full key -> message encoding


def check_file(path: str | os.PathLike[str]) -> FileCheck:
    """Read a whole file with every CRC checked (chunks and data section).

    Raises RecordingError when the file is not valid MCAP or a CRC fails.
    """
    counts: dict[str, int] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    footer_seen = False
    try:
        for record in _stream_records(path, validate_crcs=True):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                topic = channels[record.channel_id].topic
                counts[topic] = counts.get(topic, 0) + 1
            elif isinstance(record, Footer):
                footer_seen = True
    except (McapError, ValueError, KeyError, struct.error, zstandard.ZstdError) as err:
        raise RecordingError(f"{path}: {err}") from err
    if footer_seen:
        # the indexed reader must agree with the sequential one
        try:
            with open(path, "rb") as f:
                reader = make_reader(f, validate_crcs=True)
                summary = reader.get_summary()
        except (McapError, ValueError) as err:
            raise RecordingError(f"{path}: summary unreadable: {err}") from err
        if summary is None or summary.statistics is None:
            raise RecordingError(f"{path}: finished file without statistics")
        if summary.statistics.message_count != sum(counts.values()):
            raise RecordingError(
                f"{path}: statistics say {summary.statistics.message_count} messages, "
                f"the file holds {sum(counts.values())}"
            )
    schema_of = {
        ch.topic: (schemas[ch.schema_id].name, schemas[ch.schema_id].encoding)
        for ch in channels.values()
        if ch.schema_id in schemas
    }
    encodings = {ch.topic: ch.message_encoding for ch in channels.values()}
    return FileCheck(footer_seen, counts, schema_of, encodings)


def recording_path(path: str) -> Path:
    """``path`` as a Path, with a clear error when it does not exist."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"no such recording: {path}")
    return p
