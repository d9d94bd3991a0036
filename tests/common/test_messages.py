"""Messages and keys of the wire contract: round trips, every rejection, fuzzing."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import keys, messages
from common.errors import MessageError
from common.messages import (
    MAX_FRAME_PIXELS,
    MESSAGE_TYPES,
    CurrentCommand,
    Estop,
    Frame,
    GripCommand,
    Message,
    MotorState,
    SimTruth,
    SlipEstimate,
    Status,
    Wrench,
    decode,
    encode,
    fields_of,
    json_schema,
)

NAN = math.nan


def samples() -> list[Message]:
    """One filled-in message of every type."""
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    return [
        Frame.from_image(img, stamp_ns=1_700_000_000_000_000_000, seq=5),
        Wrench(seq=1, stamp_ns=2, force_n=(0.1, -0.2, 1.5), torque_nm=(0.0, 0.01, -0.02), status=0x10, valid=True),
        SlipEstimate(
            seq=3, stamp_ns=4, phi=0.2, gamma=0.8, alpha=0.7, contact_radius_m=0.004,
            eccentricity=(0.01, -0.05), displacement_m=1e-4, tangential_force_n=0.5,
            normal_force_n=2.0, valid=True, reason=None, frame_seq=3, wrench_skew_ns=-1500,
        ),
        GripCommand(seq=0, stamp_ns=5, grip_force_n=2.5, phi_target=0.2, phi=0.25, law="normalized", mu_hat=0.8),
        CurrentCommand(seq=7, stamp_ns=6, current_a=0.3, grip_force_n=2.5, cause_stamp_ns=5),
        MotorState(seq=8, stamp_ns=7, current_a=0.29, position_m=0.001, velocity_m_s=-0.0001, enabled=True, fault=None),
        SimTruth(
            seq=9, stamp_ns=8, phi=0.21, mu=0.8, grip_force_n=2.5, load_force_n=0.4,
            contact_radius_m=0.004, displacement_m=1e-4, gross_slip=False, object_slip_m=0.0,
        ),
        Estop(seq=10, stamp_ns=9, reason="operator"),
        Status(seq=11, stamp_ns=10, service="camera", rates_hz={"out:camera/frame": 30.0}, rejected=2, last_error="x"),
    ]


M = TypeVar("M", bound=Message)


def wire(msg: Message) -> dict[str, Any]:
    """The decoded msgpack map of a message."""
    out: dict[str, Any] = msgpack.unpackb(encode(msg), raw=False)
    return out


def packed(obj: Any) -> bytes:
    """msgpack bytes of any value (a map, or what a reader must refuse)."""
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


def sample_of(cls: type[M]) -> M:
    return next(m for m in samples() if isinstance(m, cls))  # no message type subclasses another


def test_every_message_type_has_a_sample() -> None:
    assert {type(m) for m in samples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg: Message) -> None:
    d = wire(msg)
    assert d["v"] == 1 and d["seq"] == msg.seq and d["stamp_ns"] == msg.stamp_ns
    assert set(d) == {"v"} | {f.name for f in dataclasses.fields(msg)}
    assert decode(encode(msg), type(msg)) == msg


def test_wire_types() -> None:
    frame = wire(sample_of(Frame))
    assert isinstance(frame["data"], bytes)  # bin, not str
    assert all(isinstance(k, str) for k in frame)
    w = wire(sample_of(Wrench))
    assert w["force_n"] == [0.1, -0.2, 1.5] and isinstance(w["valid"], bool)


def test_nullable_fields_round_trip_as_none_and_may_be_missing() -> None:
    for cls, name in [(SlipEstimate, "reason"), (GripCommand, "mu_hat"), (MotorState, "fault"), (Status, "last_error")]:
        d = wire(sample_of(cls))
        d[name] = None
        assert getattr(decode(packed(d), cls), name) is None
        del d[name]
        assert getattr(decode(packed(d), cls), name) is None


def test_unknown_fields_are_ignored() -> None:
    d = wire(sample_of(Wrench))
    d["future_field"] = {"nested": [1, 2]}
    assert decode(packed(d), Wrench) == sample_of(Wrench)


def test_ints_accepted_for_floats_and_become_floats() -> None:
    d = wire(sample_of(Wrench))
    d["force_n"] = [0, 1, 2]
    msg = decode(packed(d), Wrench)
    assert msg.force_n == (0.0, 1.0, 2.0) and all(type(x) is float for x in msg.force_n)


def test_invalid_slip_estimate_may_carry_nan() -> None:
    est = dataclasses.replace(
        sample_of(SlipEstimate), phi=NAN, gamma=NAN, alpha=NAN, eccentricity=(NAN, NAN),
        displacement_m=NAN, valid=False, reason="no_contact",
    )
    back = decode(encode(est), SlipEstimate)
    assert math.isnan(back.phi) and back.reason == "no_contact" and not back.valid
    gc = dataclasses.replace(sample_of(GripCommand), phi=NAN)
    assert math.isnan(decode(encode(gc), GripCommand).phi)


def test_encode_accepts_numpy_values() -> None:
    w = Wrench(
        force_n=np.array([1.0, 2.0, 3.0], dtype=np.float32),  # type: ignore[arg-type]  # numpy on purpose: encode converts it
        torque_nm=(np.float64(0.5), 0, 0),
        status=np.int64(3),  # type: ignore[arg-type]  # numpy on purpose: encode converts it
        valid=np.bool_(True),  # type: ignore[arg-type]  # numpy on purpose: encode converts it
    )
    back = decode(encode(w), Wrench)
    assert back.force_n == (1.0, 2.0, 3.0) and back.status == 3 and back.valid is True


def test_encode_refuses_what_decode_would_reject() -> None:
    with pytest.raises(MessageError, match="force_n"):
        encode(Wrench(force_n=(NAN, 0, 0), torque_nm=(0, 0, 0), status=0, valid=True))
    with pytest.raises(MessageError, match="data has 3 bytes"):
        encode(Frame(width=2, height=2, data=b"abc"))
    # the cross-field rule, on plain values and on numpy ones (which encode converts)
    for nan in (NAN, np.float64(NAN)):
        with pytest.raises(MessageError, match="'phi': NaN in a valid estimate"):
            encode(dataclasses.replace(sample_of(SlipEstimate), valid=True, phi=nan))


# ---------------------------------------------------------------------------- rejections


def _mutate(cls: type[Message], **changes: Any) -> bytes:
    d = wire(sample_of(cls))
    for name, value in changes.items():
        if value is _DELETE:
            del d[name]
        else:
            d[name] = value
    return packed(d)


_DELETE = object()

REJECTIONS: list[tuple[str, type[Message], bytes, str]] = [
    ("not msgpack", Wrench, b"\xc1", "not msgpack"),
    ("truncated", Wrench, encode(sample_of(Wrench))[:-3], "not msgpack"),
    ("trailing bytes", Wrench, encode(sample_of(Wrench)) + b"\x00", "not msgpack"),
    ("not a map", Wrench, packed([1, 2, 3]), "not a map"),
    ("empty", Wrench, b"", "not msgpack"),
    ("missing v", Wrench, _mutate(Wrench, v=_DELETE), "missing field 'v'"),
    ("wrong version", Wrench, _mutate(Wrench, v=2), "schema version 2"),
    ("missing seq", Wrench, _mutate(Wrench, seq=_DELETE), "missing field 'seq'"),
    ("missing stamp", Wrench, _mutate(Wrench, stamp_ns=_DELETE), "missing field 'stamp_ns'"),
    ("negative seq", Wrench, _mutate(Wrench, seq=-1), "'seq': negative"),
    ("missing field", Wrench, _mutate(Wrench, force_n=_DELETE), "missing field 'force_n'"),
    ("float seq", Wrench, _mutate(Wrench, seq=1.0), "'seq': expected int, got float"),
    ("bool is not int", Wrench, _mutate(Wrench, status=True), "'status': expected int, got bool"),
    ("int is not bool", Wrench, _mutate(Wrench, valid=1), "'valid': expected bool, got int"),
    ("str for float", CurrentCommand, _mutate(CurrentCommand, current_a="1"), "'current_a': expected a number"),
    ("bool for float", CurrentCommand, _mutate(CurrentCommand, current_a=False), "'current_a': expected a number"),
    ("null for float", CurrentCommand, _mutate(CurrentCommand, current_a=None), "'current_a': null"),
    ("nan", CurrentCommand, _mutate(CurrentCommand, current_a=NAN), "'current_a': nan is not finite"),
    ("inf", SimTruth, _mutate(SimTruth, mu=math.inf), "'mu': inf is not finite"),
    ("short vector", Wrench, _mutate(Wrench, force_n=[1.0, 2.0]), "'force_n': expected 3 numbers, got 2"),
    ("long vector", SlipEstimate, _mutate(SlipEstimate, eccentricity=[0, 0, 0]), "expected 2 numbers, got 3"),
    ("vector not a list", Wrench, _mutate(Wrench, torque_nm=1.0), "'torque_nm': expected a list"),
    ("nan in vector", Wrench, _mutate(Wrench, torque_nm=[0, NAN, 0]), "'torque_nm': nan is not finite"),
    ("inf in invalid estimate", SlipEstimate, _mutate(SlipEstimate, valid=False, phi=math.inf), "'phi': inf"),
    ("nan in valid estimate", SlipEstimate, _mutate(SlipEstimate, phi=NAN), "'phi': NaN in a valid estimate"),
    ("str for bytes", Frame, _mutate(Frame, data="abc"), "'data': expected bytes, got str"),
    ("bytes for str", Estop, _mutate(Estop, reason=b"x"), "'reason': expected str, got bytes"),
    ("encoding", Frame, _mutate(Frame, encoding="rgb8"), "encoding 'rgb8'"),
    ("data length", Frame, _mutate(Frame, data=b"\x00" * 11), "data has 11 bytes, 4x3 mono8 needs 12"),
    ("zero width", Frame, _mutate(Frame, width=0, data=b""), "width and height must be >= 1"),
    ("negative height", Frame, _mutate(Frame, height=-3), "width and height must be >= 1"),
    ("absurd size", Frame, _mutate(Frame, width=100_000, height=100_000), f"over {MAX_FRAME_PIXELS} px"),
    ("rates not a map", Status, _mutate(Status, rates_hz=[1.0]), "'rates_hz': expected a map"),
    ("rate not a number", Status, _mutate(Status, rates_hz={"a": "x"}), "'rates_hz.a': expected a number"),
    ("rate key not str", Status, packed({**wire(sample_of(Status)), "rates_hz": {1: 1.0}}), "key 1 is not a str"),
    ("ext type", Estop, _mutate(Estop, reason=msgpack.ExtType(5, b"x")), "'reason': expected str, got ExtType"),
]


@pytest.mark.parametrize(("cls", "payload", "reason"), [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS])
def test_rejections(cls: type[Message], payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError) as info:
        decode(payload, cls)
    assert reason in info.value.reason
    assert info.value.reason.startswith(cls.__name__ + ": ")
    assert len(info.value.reason) < 120


def test_payload_of_the_wrong_python_type() -> None:
    with pytest.raises(MessageError, match="not bytes"):
        decode("text", Wrench)  # type: ignore[arg-type]  # a str on purpose: decode must refuse it


def test_accepts_bytearray_and_memoryview() -> None:
    payload = encode(sample_of(Wrench))
    assert decode(bytearray(payload), Wrench) == decode(memoryview(payload), Wrench) == sample_of(Wrench)


# ---------------------------------------------------------------------------- fuzzing

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8), st.binary(max_size=16),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.one_of(st.text(max_size=8), st.integers()), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=200), cls=st.sampled_from(MESSAGE_TYPES))
def test_fuzz_random_bytes(payload: bytes, cls: type[Message]) -> None:
    try:
        msg = decode(payload, cls)
    except MessageError:
        return
    assert type(msg) is cls


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), cls=st.sampled_from(MESSAGE_TYPES))
def test_fuzz_maps_near_valid(data: st.DataObject, cls: type[Message]) -> None:
    """Start from a valid map, then replace, drop or add fields at random."""
    d = wire(sample_of(cls))
    names = list(fields_of(cls))
    for _ in range(data.draw(st.integers(0, 3))):
        action = data.draw(st.sampled_from(["replace", "drop", "add"]))
        name = data.draw(st.sampled_from(names))
        if action == "replace":
            d[name] = data.draw(values)
        elif action == "drop":
            d.pop(name, None)
        else:
            d[data.draw(st.text(max_size=6))] = data.draw(values)
    try:
        payload = packed(d)
    except (OverflowError, ValueError, TypeError):
        return  # not representable in msgpack: not a wire payload
    try:
        msg = decode(payload, cls)
    except MessageError:
        return
    assert type(msg) is cls
    assert decode(encode(msg), cls) == msg or _has_nan(msg)


def _has_nan(msg: Message) -> bool:
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        items = v if isinstance(v, tuple) else (v,)
        if any(isinstance(x, float) and math.isnan(x) for x in items):
            return True
    return False


# ---------------------------------------------------------------------------- frames


def test_frame_image_is_a_zero_copy_read_only_view() -> None:
    img = np.random.default_rng(0).integers(0, 256, size=(240, 320), dtype=np.uint8)
    frame = decode(encode(Frame.from_image(img, stamp_ns=42)), Frame)
    view = frame.image()
    assert view.shape == (240, 320) and view.dtype == np.uint8
    assert np.array_equal(view, img)
    assert not view.flags.writeable
    assert np.shares_memory(view, np.frombuffer(frame.data, dtype=np.uint8))
    assert len(encode(frame)) < 240 * 320 + 100  # bin payload, no per-byte overhead


def test_frame_from_image_takes_non_contiguous_arrays_and_refuses_others() -> None:
    img = np.arange(64, dtype=np.uint8).reshape(8, 8)[:, ::2]
    frame = Frame.from_image(img, stamp_ns=1)
    assert (frame.width, frame.height) == (4, 8) and np.array_equal(frame.image(), img)
    for bad in (np.zeros((4, 4), dtype=np.uint16), np.zeros((4, 4, 3), dtype=np.uint8), [[1, 2]]):
        with pytest.raises(ValueError, match="2-D uint8"):
            Frame.from_image(bad, stamp_ns=1)  # type: ignore[arg-type]  # on purpose: from_image must refuse it


# ---------------------------------------------------------------------------- field table


def test_fields_of_matches_the_dataclass_and_the_contract() -> None:
    table = fields_of(Wrench)
    assert list(table) == ["v", "seq", "stamp_ns", "force_n", "torque_nm", "status", "valid"]
    assert table["force_n"].kind == "floats" and table["force_n"].length == 3
    assert table["status"].kind == "int" and table["valid"].kind == "bool"
    assert fields_of(Frame)["data"].kind == "bytes"
    assert fields_of(Status)["rates_hz"].kind == "float_map"
    assert fields_of(GripCommand)["mu_hat"].nullable and fields_of(GripCommand)["phi"].nan_ok
    for cls in MESSAGE_TYPES:
        assert set(fields_of(cls)) == {"v"} | {f.name for f in dataclasses.fields(cls)}


def test_json_schema() -> None:
    schema = json_schema(MotorState)
    assert schema["title"] == "MotorState" and schema["type"] == "object"
    assert schema["properties"]["fault"]["type"] == ["string", "null"]
    assert "fault" not in schema["required"] and "enabled" in schema["required"]
    assert json_schema(Frame)["properties"]["data"]["contentEncoding"] == "base64"
    assert json_schema(Wrench)["properties"]["force_n"]["maxItems"] == 3


# ---------------------------------------------------------------------------- keys


def test_keys() -> None:
    assert keys.full_key("rig0", keys.FRAME) == "slipgrip/rig0/camera/frame"
    assert keys.full_key("rig7", "*/status") == "slipgrip/rig7/*/status"
    assert keys.status_key("force") == "force/status"
    assert keys.alive_key("rig0", "force") == "slipgrip/rig0/alive/force"
    assert keys.split_key("slipgrip/rig0/motor/state") == ("rig0", "motor/state")
    for bad_rig in ("", "a/b", "*", "r$", " rig"):
        with pytest.raises(ValueError):
            keys.full_key(bad_rig, "x")
    for bad_key in ("", "/x", "x/", "a//b"):
        with pytest.raises(ValueError):
            keys.full_key("rig0", bad_key)
    with pytest.raises(ValueError):
        keys.split_key("other/rig0/x")


@pytest.mark.parametrize(
    ("key", "cls"),
    [
        (keys.FRAME, Frame), (keys.WRENCH, Wrench), (keys.SLIP, SlipEstimate), (keys.GRIP, GripCommand),
        (keys.CURRENT_CMD, CurrentCommand), (keys.MOTOR_STATE, MotorState), (keys.SIM_TRUTH, SimTruth),
        (keys.ESTOP, Estop), ("camera/status", Status), ("recorder/status", Status),
        ("slipgrip/rig0/force/wrench", Wrench), ("slipgrip/rig0/sim/status", Status),
        ("camera/other", None), ("a/b/status", None), ("slipgrip/x", None),
    ],
)
def test_message_type_for(key: str, cls: type[Message] | None) -> None:
    assert keys.message_type_for(key) is cls


@pytest.mark.parametrize(
    ("expr", "key", "hit"),
    [
        ("a/b", "a/b", True), ("a/b", "a/c", False), ("a/*", "a/b", True), ("a/*", "a/b/c", False),
        ("a/**", "a", True), ("a/**", "a/b/c", True), ("**/c", "a/b/c", True), ("a/**/c", "a/c", True),
        ("a/**/c", "a/x/y/c", True), ("a/**/c", "a/x/y", False), ("*/status", "force/status", True),
        ("slipgrip/*/**", "slipgrip/rig0/camera/frame", True), ("**", "x", True),
    ],
)
def test_key_matches(expr: str, key: str, hit: bool) -> None:
    assert keys.key_matches(expr, key) is hit


# ---------------------------------------------------------------------------- fast paths
# decode and encode take a compiled fast path for plain values (common.messages, "fast
# paths"); every other message takes the general path. The fast path may only agree.

def _general_decode(payload: bytes, cls: type[M]) -> M | str:
    """The general path's message, or its reason (decode without the fast path)."""
    obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    try:
        return messages._build(cls, {k: v for k, v in obj.items() if isinstance(k, str)})
    except messages._Bad as err:
        return f"{cls.__name__}: {err}"


def _decode_or_reason(payload: bytes, cls: type[M]) -> M | str:
    try:
        return decode(payload, cls)
    except MessageError as err:
        return err.reason


EDGE_VALUES: list[Any] = [NAN, math.inf, -math.inf, -1, 0, 1, 2**64 - 1, -1.5, 2.0, True, False, None, "", "x",
                          b"", msgpack.ExtType(1, b""), {}, {"a": 1.0}]
# a vector of every length up to 4, one element an edge value
EDGE_VECTORS: list[Any] = [[0.5] * n for n in range(5)] + [[0.5, x, 0.5] for x in EDGE_VALUES] + [[x, x] for x in EDGE_VALUES]
edge_values = st.sampled_from(EDGE_VALUES + EDGE_VECTORS)
plain_values = st.one_of(edge_values, st.integers(min_value=-(2**63), max_value=2**64 - 1), st.floats(), st.text(max_size=3))


def _assert_agrees(payload: bytes, cls: type[Message]) -> None:
    """decode's message or reason is the general path's, to the field's type (repr tells
    1 from 1.0 and a list from a tuple); a decoded message encodes to its bytes."""
    got, want = _decode_or_reason(payload, cls), _general_decode(payload, cls)
    assert repr(got) == repr(want)
    if isinstance(got, Message):
        general = msgpack.packb({"v": 1, **messages._checked(cls, vars(got), True)}, use_bin_type=True)
        assert encode(got) == general


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_fast_path_agrees_on_every_field_set_to_every_edge_value(cls: type[Message]) -> None:
    for name in fields_of(cls):
        for value in [_DELETE, *EDGE_VALUES, *EDGE_VECTORS]:
            _assert_agrees(_mutate(cls, **{name: value}), cls)


def _general_encode(msg: Message) -> bytes | str:
    """The general path's bytes, or its reason (encode without the fast path)."""
    cls = type(msg)
    try:
        checked = messages._checked(cls, vars(msg), True)
        reason = cls(**checked)._check()  # type: ignore[arg-type]  # keys are exactly the fields
    except messages._Bad as err:
        reason = str(err)
    if reason is not None:
        return f"{cls.__name__}: {reason}"
    out: bytes = msgpack.packb({"v": 1, **checked}, use_bin_type=True)
    return out


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_fast_encode_agrees_on_every_field_set_to_every_edge_value(cls: type[Message]) -> None:
    for name in fields_of(cls):
        if name == "v":
            continue
        for value in [*EDGE_VALUES, *EDGE_VECTORS, tuple(EDGE_VECTORS[3]), np.float64(0.5), np.array([0.5] * 3)]:
            msg = dataclasses.replace(sample_of(cls))
            setattr(msg, name, value)
            try:
                got: bytes | str = encode(msg)
            except MessageError as err:
                got = err.reason
            assert got == _general_encode(msg), (name, value)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_the_samples_take_the_fast_path(msg: Message) -> None:
    fast = messages._fast_of(type(msg))
    if isinstance(msg, Status):
        assert fast is None  # its map of rates has no fast path
        return
    assert fast is not None
    assert fast.decode(msgpack.unpackb(encode(msg), raw=False)) == msg
    general = msgpack.packb({"v": 1, **messages._checked(type(msg), vars(msg), True)}, use_bin_type=True)
    assert packed(fast.encode(msg)) == general


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), cls=st.sampled_from(MESSAGE_TYPES))
def test_fast_path_agrees_on_fuzzed_maps(data: st.DataObject, cls: type[Message]) -> None:
    """Near-valid maps, up to three fields changed or dropped: as above."""
    d = wire(sample_of(cls))
    for name in data.draw(st.lists(st.sampled_from(list(fields_of(cls))), max_size=3)):
        if data.draw(st.booleans()):
            d[name] = data.draw(plain_values)
        else:
            d.pop(name, None)
    _assert_agrees(packed(d), cls)
