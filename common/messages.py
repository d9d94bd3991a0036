"""The messages of the wire contract (docs/contract.md) and their msgpack codec.

One dataclass per message, with exactly the contract's field names. On the wire a
message is a msgpack map with string keys and ``"v": 1``; ``encode`` writes it and
``decode`` reads it back, validating every field, so a service only ever sees a
well-formed message or a ``MessageError`` with a short reason. Both take a path compiled
per message type for plain values (see "fast paths" below); what it cannot accept goes
through the general checks, which give every rejection and its reason.

Validation rules (the same in ``encode`` and ``decode``):

- ``v`` must be 1; ``seq`` and ``stamp_ns`` are non-negative ints on every message.
- Every field is required except the nullable ones (``SlipEstimate.reason``,
  ``GripCommand.mu_hat``, ``MotorState.fault``, ``Status.last_error``), which may be
  missing or null. Unknown fields are ignored.
- ``int`` fields take ints, not bools; ``float`` fields take ints or floats; ``bool``
  fields take bools only.
- Floats must be finite, except where NaN means "unknown": every float of a
  ``SlipEstimate`` whose ``valid`` is false (an invalid estimate may carry NaN for
  what it could not measure; infinities are never allowed), and ``GripCommand.phi``
  (the controller may hold its force before the first valid estimate). A valid
  ``SlipEstimate`` must have every float finite.
- Vectors have their exact length (``force_n`` and ``torque_nm`` 3, ``eccentricity`` 2).
- A ``Frame`` is ``mono8``, 1 <= width, height, width*height <= ``MAX_FRAME_PIXELS``,
  and ``data`` holds exactly width*height bytes.
"""

from __future__ import annotations

import math
import numbers
import threading
import types
import typing
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from common.errors import MessageError

SCHEMA_VERSION = 1
MAX_FRAME_PIXELS = 16 * 1024 * 1024  # 16 Mpx: far beyond any camera here, well below OOM
MONO8 = "mono8"

M = TypeVar("M", bound="Message")


@dataclass(kw_only=True)
class Message:
    """Base of every message: ``seq`` per publisher and key, ``stamp_ns`` the
    CLOCK_REALTIME time in ns when the data was measured (not when published).
    ``v`` is not a field: ``encode`` writes it, ``decode`` checks it."""

    seq: int = 0
    stamp_ns: int = 0

    # Float fields that may be NaN (see the module docstring). Per class.
    NAN_OK: ClassVar[frozenset[str]] = frozenset()

    def _check(self) -> str | None:
        """Cross-field rule of this message, or None; the reason string otherwise."""
        return None


@dataclass(kw_only=True)
class Frame(Message):
    """One camera image: ``data`` is row-major mono8, width*height bytes."""

    width: int
    height: int
    encoding: str = MONO8
    data: bytes

    def _check(self) -> str | None:
        if self.encoding != MONO8:
            return f"encoding {self.encoding!r}: only {MONO8!r} is supported"
        if self.width < 1 or self.height < 1:
            return f"size {self.width}x{self.height}: width and height must be >= 1"
        if self.width * self.height > MAX_FRAME_PIXELS:
            return f"size {self.width}x{self.height}: over {MAX_FRAME_PIXELS} px"
        if len(self.data) != self.width * self.height:
            return (
                f"data has {len(self.data)} bytes, {self.width}x{self.height} "
                f"mono8 needs {self.width * self.height}"
            )
        return None

    @classmethod
    def from_image(cls, img: np.ndarray, stamp_ns: int, seq: int = 0) -> Frame:
        """A Frame from a 2-D uint8 image (H, W), captured at ``stamp_ns`` (CLOCK_REALTIME ns).

        Raises ValueError if ``img`` is not a 2-D uint8 array.
        """
        if not isinstance(img, np.ndarray) or img.ndim != 2 or img.dtype != np.uint8:
            shape = getattr(img, "shape", None)
            dtype = getattr(img, "dtype", type(img).__name__)
            raise ValueError(f"image must be a 2-D uint8 array (H, W), got {shape} {dtype}")
        height, width = img.shape
        return cls(
            seq=seq,
            stamp_ns=stamp_ns,
            width=int(width),
            height=int(height),
            encoding=MONO8,
            data=np.ascontiguousarray(img).tobytes(),
        )

    def image(self) -> np.ndarray:
        """The image as a (height, width) uint8 array: a read-only view of ``data``
        (no copy) when ``data`` is ``bytes``. Raises ValueError if the size is wrong."""
        if len(self.data) != self.width * self.height:
            raise ValueError(self._check() or "frame data does not match its size")
        return np.frombuffer(self.data, dtype=np.uint8).reshape(self.height, self.width)


@dataclass(kw_only=True)
class Wrench(Message):
    """Force/torque sample: N and N*m, z along the contact normal, x/y on the image axes."""

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    status: int
    valid: bool


@dataclass(kw_only=True)
class SlipEstimate(Message):
    """The slip margin estimated from one frame and the nearest wrench."""

    phi: float
    gamma: float
    alpha: float
    contact_radius_m: float
    eccentricity: tuple[float, float]
    displacement_m: float
    tangential_force_n: float
    normal_force_n: float
    valid: bool
    reason: str | None = None
    frame_seq: int
    wrench_skew_ns: int
    # slipgrip addition to the contract (optional; None when unknown): the one-sigma
    # error of phi from the measurement noise and the stamps' error while the load
    # changes, see common.estimation.phi_uncertainty and the estimator's _estimate
    phi_std: float | None = None
    # slipgrip addition (optional): how far the dot moved since the previous frame, m.
    # The dot cannot move while the contact sticks: a jump is gross slip.
    dot_shift_m: float | None = None

    NAN_OK: ClassVar[frozenset[str]] = frozenset(
        {
            "phi",
            "gamma",
            "alpha",
            "contact_radius_m",
            "eccentricity",
            "displacement_m",
            "tangential_force_n",
            "normal_force_n",
        }
    )

    #: NAN_OK in the order ``_check`` names the first NaN in
    _NAN_OK_ORDER: ClassVar[tuple[str, ...]] = tuple(sorted(NAN_OK))

    def _check(self) -> str | None:
        if not self.valid:
            return None
        isfinite = math.isfinite
        for name in self._NAN_OK_ORDER:
            value = getattr(self, name)
            if type(value) is float:  # all but the vector: no tuple to make
                if isfinite(value):
                    continue
            elif all(isfinite(x) for x in (value if isinstance(value, tuple | list) else (value,))):
                continue
            return f"field {name!r}: NaN in a valid estimate"
        return None


@dataclass(kw_only=True)
class GripCommand(Message):
    """The grip force the controller asks for, and what it based it on."""

    grip_force_n: float
    phi_target: float
    phi: float
    law: str
    mu_hat: float | None = None

    NAN_OK: ClassVar[frozenset[str]] = frozenset({"phi"})


@dataclass(kw_only=True)
class CurrentCommand(Message):
    """Motor current set-point in A; ``cause_stamp_ns`` is the stamp of the input that led to it."""

    current_a: float
    grip_force_n: float
    cause_stamp_ns: int


@dataclass(kw_only=True)
class MotorState(Message):
    """What the drive reports; ``fault`` is None when there is none."""

    current_a: float
    position_m: float
    velocity_m_s: float
    enabled: bool
    fault: str | None = None


@dataclass(kw_only=True)
class SimTruth(Message):
    """Ground truth of the simulated rig."""

    phi: float
    mu: float
    grip_force_n: float
    load_force_n: float
    contact_radius_m: float
    displacement_m: float
    gross_slip: bool
    object_slip_m: float


@dataclass(kw_only=True)
class Estop(Message):
    """Emergency stop request."""

    reason: str


@dataclass(kw_only=True)
class Status(Message):
    """A service's health at 1 Hz: message rates per key, bad messages, last error."""

    service: str
    rates_hz: dict[str, float] = field(default_factory=dict)
    rejected: int = 0
    last_error: str | None = None


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Frame,
    Wrench,
    SlipEstimate,
    GripCommand,
    CurrentCommand,
    MotorState,
    SimTruth,
    Estop,
    Status,
)


# ---------------------------------------------------------------------------- field table


@dataclass(frozen=True)
class FieldSpec:
    """How one field looks on the wire.

    ``kind`` is one of "int", "float", "bool", "str", "bytes", "floats" (a list of
    ``length`` floats) or "float_map" (a map of string to float). ``nullable``: may be
    null or missing. ``nan_ok``: NaN allowed (subject to the message's own rule).
    """

    name: str
    kind: str
    length: int | None = None
    nullable: bool = False
    nan_ok: bool = False


_SCALAR_KINDS: dict[Any, str] = {int: "int", float: "float", bool: "bool", str: "str", bytes: "bytes"}


def _spec_of(name: str, hint: Any, nan_ok: bool) -> FieldSpec:
    nullable = False
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"field {name}: unsupported union {hint}")
        nullable, hint = True, args[0]
        origin = typing.get_origin(hint)
    if hint in _SCALAR_KINDS:
        return FieldSpec(name, _SCALAR_KINDS[hint], nullable=nullable, nan_ok=nan_ok)
    if origin is tuple and all(a is float for a in typing.get_args(hint)):
        return FieldSpec(name, "floats", len(typing.get_args(hint)), nullable, nan_ok)
    if origin is dict and typing.get_args(hint) == (str, float):
        return FieldSpec(name, "float_map", nullable=nullable, nan_ok=nan_ok)
    raise TypeError(f"field {name}: unsupported type {hint}")


_FIELDS: dict[type[Message], dict[str, FieldSpec]] = {}


def fields_of(cls: type[Message]) -> dict[str, FieldSpec]:
    """The wire fields of a message class, in order: ``v``, ``seq``, ``stamp_ns``, then
    the contract's fields. For a recorder's schema (see ``json_schema``). Do not modify
    the returned table: it is cached."""
    table = _FIELDS.get(cls)
    if table is None:
        hints = typing.get_type_hints(cls)
        table = {"v": FieldSpec("v", "int")}
        for f in fields(cls):
            table[f.name] = _spec_of(f.name, hints[f.name], f.name in cls.NAN_OK)
        _FIELDS[cls] = table
    return table


_JSON_TYPES = {"int": "integer", "float": "number", "bool": "boolean", "str": "string"}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A JSON schema (draft 2020-12) of the message as decoded to JSON, ``bytes``
    fields as base64 strings (``contentEncoding``), as Foxglove expects."""
    props: dict[str, Any] = {}
    required = []
    for spec in fields_of(cls).values():
        prop: dict[str, Any]
        if spec.kind == "bytes":
            prop = {"type": "string", "contentEncoding": "base64"}
        elif spec.kind == "floats":
            prop = {
                "type": "array",
                "items": {"type": "number"},
                "minItems": spec.length,
                "maxItems": spec.length,
            }
        elif spec.kind == "float_map":
            prop = {"type": "object", "additionalProperties": {"type": "number"}}
        else:
            prop = {"type": _JSON_TYPES[spec.kind]}
        if spec.nullable:
            prop["type"] = [prop["type"], "null"]
        else:
            required.append(spec.name)
        props[spec.name] = prop
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": cls.__name__,
        "type": "object",
        "properties": props,
        "required": required,
    }


# ---------------------------------------------------------------------------- validation


class _Bad(Exception):
    """Internal: a field failed its check; carries the reason."""


def _type_name(value: object) -> str:
    return type(value).__name__


def _as_float(name: str, value: object, nan_ok: bool, lenient: bool) -> float:
    if isinstance(value, bool) or not (
        isinstance(value, int | float) or (lenient and isinstance(value, numbers.Real))
    ):
        raise _Bad(f"field {name!r}: expected a number, got {_type_name(value)}")
    x = float(value)
    if not math.isfinite(x) and not (nan_ok and math.isnan(x)):
        raise _Bad(f"field {name!r}: {x} is not finite")
    return x


def _as_int(name: str, value: object, lenient: bool) -> int:
    if isinstance(value, bool) or not (
        isinstance(value, int) or (lenient and isinstance(value, numbers.Integral))
    ):
        raise _Bad(f"field {name!r}: expected int, got {_type_name(value)}")
    return int(value)


def _check_field(spec: FieldSpec, value: object, lenient: bool) -> object:
    """The field's value as the message holds it, or raise _Bad. ``lenient`` (encode side)
    also accepts numpy scalars and any sequence for vectors."""
    name = spec.name
    if value is None:
        if spec.nullable:
            return None
        raise _Bad(f"field {name!r}: null")
    kind = spec.kind
    if kind == "float":
        return _as_float(name, value, spec.nan_ok, lenient)
    if kind == "int":
        return _as_int(name, value, lenient)
    if kind == "bool":
        if isinstance(value, bool) or (lenient and isinstance(value, np.bool_)):
            return bool(value)
        raise _Bad(f"field {name!r}: expected bool, got {_type_name(value)}")
    if kind == "str":
        if isinstance(value, str):
            return value
        raise _Bad(f"field {name!r}: expected str, got {_type_name(value)}")
    if kind == "bytes":
        if isinstance(value, bytes):
            return value
        if lenient and isinstance(value, bytearray | memoryview):
            return bytes(value)
        raise _Bad(f"field {name!r}: expected bytes, got {_type_name(value)}")
    if kind == "floats":
        if lenient and isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list | tuple):
            raise _Bad(f"field {name!r}: expected a list of {spec.length}, got {_type_name(value)}")
        if len(value) != spec.length:
            raise _Bad(f"field {name!r}: expected {spec.length} numbers, got {len(value)}")
        return tuple(_as_float(name, x, spec.nan_ok, lenient) for x in value)
    if kind == "float_map":
        if not isinstance(value, dict):
            raise _Bad(f"field {name!r}: expected a map, got {_type_name(value)}")
        out: dict[str, float] = {}
        for k, x in value.items():
            if not isinstance(k, str):
                raise _Bad(f"field {name!r}: key {k!r} is not a str")
            out[k] = _as_float(f"{name}.{k}", x, spec.nan_ok, lenient)
        return out
    raise AssertionError(f"unknown kind {kind}")


_Checker = typing.Callable[[object, bool], object]
_CHECKERS: dict[type[Message], tuple[tuple[str, _Checker, bool], ...]] = {}
_MISSING = object()


def _checker(spec: FieldSpec) -> _Checker:
    """``_check_field`` for one field, with a fast path for the plain Python value the
    field usually holds (a float for a float, a list or tuple of floats for a vector);
    anything else takes the general path, which says what is wrong."""
    name, nan_ok, isfinite = spec.name, spec.nan_ok, math.isfinite

    def general(value: object, lenient: bool) -> object:
        return _check_field(spec, value, lenient)

    if spec.kind == "float":
        def check_float(value: object, lenient: bool) -> object:
            if type(value) is float and (isfinite(value) or (nan_ok and value != value)):
                return value
            return _as_float(name, value, nan_ok, lenient)
        return check_float
    if spec.kind == "int":
        def check_int(value: object, lenient: bool) -> object:
            return value if type(value) is int else _as_int(name, value, lenient)
        return check_int
    if spec.kind in ("bool", "str", "bytes"):
        plain = {"bool": bool, "str": str, "bytes": bytes}[spec.kind]

        def check_plain(value: object, lenient: bool) -> object:
            return value if type(value) is plain else general(value, lenient)
        return check_plain
    if spec.kind == "floats":
        length = spec.length

        def check_floats(value: object, lenient: bool) -> object:
            if (
                (type(value) is list or type(value) is tuple)
                and len(value) == length
                and all(type(x) is float and isfinite(x) for x in value)
            ):
                return tuple(value)
            return general(value, lenient)
        return check_floats
    return general


def _checkers_of(cls: type[Message]) -> tuple[tuple[str, _Checker, bool], ...]:
    """(name, checker, nullable) of each field of ``cls`` (``v`` not among them)."""
    table = _CHECKERS.get(cls)
    if table is None:
        table = tuple(
            (spec.name, _checker(spec), spec.nullable) for spec in fields_of(cls).values() if spec.name != "v"
        )
        _CHECKERS[cls] = table
    return table


def _checked(cls: type[Message], values: dict[str, object], lenient: bool) -> dict[str, object]:
    """The fields of ``cls`` in ``values``, checked (``v`` is not looked at); raises _Bad."""
    checked: dict[str, object] = {}
    for name, check, nullable in _checkers_of(cls):
        value = values.get(name, _MISSING)
        if value is None or value is _MISSING:
            if nullable:
                checked[name] = None
                continue
            raise _Bad(f"missing field {name!r}" if value is _MISSING else f"field {name!r}: null")
        checked[name] = check(value, lenient)
    for name in ("seq", "stamp_ns"):
        if typing.cast(int, checked[name]) < 0:
            raise _Bad(f"field {name!r}: negative")
    return checked


def _build(cls: type[M], values: dict[str, object]) -> M:
    """The message of a wire map: ``v`` first, then the fields; raises _Bad."""
    if "v" not in values:
        raise _Bad("missing field 'v'")
    version = _check_field(fields_of(cls)["v"], values["v"], False)
    if version != SCHEMA_VERSION:
        raise _Bad(f"schema version {version}, only {SCHEMA_VERSION} is supported")
    msg = cls(**_checked(cls, values, lenient=False))  # type: ignore[arg-type]  # keys are exactly the fields
    reason = msg._check()
    if reason is not None:
        raise _Bad(reason)
    return msg


# ---------------------------------------------------------------------------- fast paths
#
# ``decode`` and ``encode`` run at 500 Hz in several processes (issue 16). Each message
# type gets two functions compiled from its field table (as ``dataclasses`` compiles
# ``__init__``): straight-line code that *accepts* a message whose every field is the
# plain Python value it usually is (a finite float, an int, a list of finite floats, a
# None for a nullable field), and returns None for anything else. None sends the message
# down the general path above (``_build``, ``_checked``), which checks it again from the
# start: every rejection, and every reason, is the general path's, so the fast path can
# only agree with it (tests/common/test_messages.py compares the two on fuzzed maps).


def _fast_condition(spec: FieldSpec, x: str) -> str | None:
    """A Python expression, true when the value ``x`` (a variable name) of field ``spec``
    is one the general path accepts and returns unchanged (for a vector: as a tuple of the
    same floats); None for a kind without a fast path."""
    def finite(item: str) -> str:
        return f"isfinite({item})" if not spec.nan_ok else f"(isfinite({item}) or {item} != {item})"

    kind = spec.kind
    if kind == "float":
        cond = f"type({x}) is float and {finite(x)}"
    elif kind in ("int", "bool", "str", "bytes"):
        cond = f"type({x}) is {kind}"
    elif kind == "floats":
        items = [f"{x}[{i}]" for i in range(typing.cast(int, spec.length))]
        cond = " and ".join(
            [f"(type({x}) is list or type({x}) is tuple)", f"len({x}) == {spec.length}"]
            + [f"type({item}) is float and {finite(item)}" for item in items]
        )
    else:
        return None
    return f"{x} is None or ({cond})" if spec.nullable else cond


class _Fast(typing.NamedTuple):
    """The fast paths of one message type (``_compile_fast``)."""

    #: the message of a wire map (msgpack's dict, any keys), or None
    decode: typing.Callable[[dict[Any, Any]], Message | None]
    #: the wire map of a message of the type, its own rule (``_check``) passed, or None
    encode: typing.Callable[[Message], dict[str, Any] | None]


def _compile_fast(cls: type[Message]) -> _Fast | None:
    """The fast paths of ``cls``, or None if one of its fields has none (``Status``)."""
    specs = [spec for spec in fields_of(cls).values() if spec.name != "v"]
    assert [spec.name for spec in specs[:2]] == ["seq", "stamp_ns"]  # x0, x1 below
    conditions = [_fast_condition(spec, f"x{i}") for i, spec in enumerate(specs)]
    if any(cond is None for cond in conditions) or hasattr(cls, "__post_init__"):
        return None
    checks: list[str] = []
    for i, (spec, cond) in enumerate(zip(specs, conditions, strict=True)):
        checks += [f"    x{i} = get({spec.name!r})", f"    if not ({cond}):", "        return None"]
    checks += ["    if x0 < 0 or x1 < 0:", "        return None"]
    own_rule = cls._check is not Message._check
    rule = ["    if msg._check() is not None:", "        return None"] if own_rule else []
    # decode: the message built as its __init__ would (every field set, in order)
    lines = ["def decode(values):", "    get = values.get", "    v = get('v')",
             "    if type(v) is not int or v != SCHEMA_VERSION:", "        return None", *checks,
             "    msg = new(cls)"]
    for i, spec in enumerate(specs):
        value = f"x{i}"
        if spec.kind == "floats":
            value = f"tuple(x{i})" if not spec.nullable else f"None if x{i} is None else tuple(x{i})"
        lines.append(f"    msg.{spec.name} = {value}")
    lines += [*rule, "    return msg"]
    # encode: the wire map, "v" first (a vector's list or tuple goes out as an array)
    entries = ", ".join(f"{spec.name!r}: x{i}" for i, spec in enumerate(specs))
    lines += ["def encode(msg):", "    get = vars(msg).get", *checks, *rule,
              f"    return {{'v': SCHEMA_VERSION, {entries}}}"]
    namespace: dict[str, Any] = {"isfinite": math.isfinite, "SCHEMA_VERSION": SCHEMA_VERSION,
                                 "new": object.__new__, "cls": cls}
    exec("\n".join(lines), namespace)  # code made here from the field table only
    return _Fast(namespace["decode"], namespace["encode"])


_FAST: dict[type[Message], _Fast | None] = {}


def _fast_of(cls: type[Message]) -> _Fast | None:
    try:
        return _FAST[cls]
    except KeyError:
        fast = _FAST[cls] = _compile_fast(cls)
        return fast


_packers = threading.local()


def _pack(wire: dict[str, Any]) -> bytes:
    """msgpack bytes of a wire map, by this thread's own ``Packer`` (``msgpack.packb``
    makes a new one each call; a Packer is not for two threads at once)."""
    try:
        packer = _packers.packer
    except AttributeError:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
    return typing.cast(bytes, packer.pack(wire))


_BYTES_LIKE = (bytes, bytearray, memoryview)


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg`` (a map with string keys, ``"v": 1``, ``Frame.data`` as bin).

    Numpy scalars and arrays are accepted for numbers and vectors. Raises MessageError
    if the message would be rejected by ``decode`` (a NaN force, a short vector, a
    frame whose data does not match its size), so a bad message fails where it is made.
    """
    cls = type(msg)
    fast = _fast_of(cls)
    if fast is not None:
        wire = fast.encode(msg)
        if wire is not None:
            return _pack(wire)
    fields_now = vars(msg)
    try:
        checked = _checked(cls, fields_now, lenient=True)
        # the cross-field rule on the values as decode will see them: the message
        # itself when every check returned its own value (plain Python values do)
        same = all(value is fields_now[name] for name, value in checked.items())
        reason = (msg if same else cls(**checked))._check()  # type: ignore[arg-type]  # keys are exactly the fields
        if reason is not None:
            raise _Bad(reason)
    except _Bad as err:
        raise MessageError(f"{cls.__name__}: {err}") from None
    # tuples go out as msgpack arrays, as lists would
    return _pack({"v": SCHEMA_VERSION, **checked})


def decode(payload: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """The message of type ``cls`` in ``payload`` (msgpack bytes from ``encode``).

    Raises MessageError (``.reason`` a short text, e.g. "Wrench: missing field 'force_n'")
    if the payload is not msgpack, not a map, lacks a required field, has a field of the
    wrong type, length or range, or a NaN where the contract wants a number. Unknown
    fields are ignored.
    """
    name = cls.__name__
    if not isinstance(payload, _BYTES_LIKE):
        raise MessageError(f"{name}: payload is {_type_name(payload)}, not bytes")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False, use_list=True)
    except Exception as err:  # msgpack raises a zoo of types (ExtraData, FormatError, ...)
        raise MessageError(f"{name}: not msgpack ({type(err).__name__})") from err
    if not isinstance(obj, dict):
        raise MessageError(f"{name}: not a map but {_type_name(obj)}")
    fast = _fast_of(cls)
    if fast is not None:
        # a non-str key equals no field name: the fast path reads the map as it is
        msg = fast.decode(obj)
        if msg is not None:
            return typing.cast(M, msg)
    values = {k: v for k, v in obj.items() if isinstance(k, str)}
    try:
        return _build(cls, values)
    except _Bad as err:
        raise MessageError(f"{name}: {err}") from None
