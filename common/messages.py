"""Typed wire messages of comply: frozen dataclasses with a strict msgpack codec.

Every payload on the wire is one msgpack map whose keys are the field names. Five header keys
are in every payload: ``v`` (schema version, :data:`SCHEMA_VERSION`), ``type`` (the class's
tag, e.g. ``"state"``), ``seq`` (publisher's sequence number), ``t_sim`` (sim time [s]) and
``t_wall`` (wall clock, Unix time [s]). Float arrays travel as msgpack ``bin`` holding exactly
``8 * n`` bytes of little-endian float64 (``<f8``); ``bench/bench_codec.py`` measured this
against lists of floats (see ``docs/protocol.md``).

Validation is the same whether a message is built in a service or decoded from the wire: a
malformed message raises :class:`InvalidMessage` (a :class:`~common.errors.MessageError`) naming
the message type and field, e.g. ``state.q: expected 7 float64 values (56 bytes), got 48
bytes``. Under no input does :meth:`Message.decode` or :func:`decode_any` raise anything else.

Decoding runs a straight-line function compiled per class from its field specs (the common
case: every value of its canonical wire type), and falls back to the spec-by-spec checks for
anything else, so every rejection and its text are those of the specs. A service that sends
what it computed itself may skip the object and its validation with
``Cls.encode_trusted(**fields)``: the bytes :meth:`Message.encode` would give for valid fields,
checking only the arrays' lengths (the controller's command and telemetry, 1 kHz).

Arrays in a message are read-only float64 arrays of their declared length. Construction copies
the caller's data (a later change to the caller's array does not change the message). Decoding
does not copy: msgpack already copied each ``bin`` into a fresh immutable ``bytes`` object, and
the array is a read-only view of that object, never of the receive buffer.

Adding a message type::

    @message("score")
    class Score(Message):
        tick: Tick                          # state tick the score was computed for
        log_likelihood: float               # log p(F | v) under the sum rule [-]
        per_model: Annotated[np.ndarray, Vec(3)]

A field's wire rule comes from its annotation: ``int``, ``float``, ``bool`` and ``str`` get
:class:`Int`, :class:`Float`, :class:`Bool` and :class:`Str` with default bounds; use
``Annotated[T, Spec(...)]`` for bounds, allowed values, string lengths and array lengths.
The decorator makes the class a frozen, slotted, keyword-only dataclass, compiles its codec once
and registers the tag for :func:`decode_any`. Methods of a message class must not use
zero-argument ``super()`` (slotted dataclasses are re-created by the decorator).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import operator
import re
import struct
import threading
import types
import typing
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Annotated, Any, ClassVar, TypeVar

import msgpack
import numpy as np

from common.errors import MessageError
from common.spatial import all_finite

SCHEMA_VERSION = 1
"""Version of the wire schema; a decoder rejects every other value of ``v``."""

TICK_S = 0.001
"""The control period a tick counts [s]: a message of tick k refers to sim time k · TICK_S."""

MAX_PAYLOAD_BYTES = 1 << 20
"""Largest payload any decoder looks at [bytes]; larger input is rejected before unpacking."""

_MAX_STR_BYTES = 1 << 16  # longest msgpack str accepted by the unpacker [bytes]
_MAX_MAP_LEN = 64  # most keys in one payload (no message has more fields)
_MAX_ARRAY_LEN = 4096  # longest msgpack array; no message uses lists yet

_INT64_MIN = -(1 << 63)
_INT64_MAX = (1 << 63) - 1

_HEADER_KEYS = ("v", "type")  # wire keys that are not dataclass fields


class Reason(enum.StrEnum):
    """Why a message was rejected: the key :class:`DecodeStats` counts by."""

    NOT_BYTES = "not_bytes"
    TOO_LARGE = "too_large"
    MALFORMED = "malformed"  # invalid msgpack, invalid UTF-8, forbidden ext type, limits
    TRUNCATED = "truncated"
    TRAILING = "trailing"  # bytes after the one msgpack object
    NOT_MAP = "not_map"
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    WRONG_TYPE = "wrong_type"
    VERSION = "version"
    TYPE_TAG = "type_tag"
    LENGTH = "length"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    # Well-formed, but not for now: checked by the receiver against the clock it belongs to.
    FUTURE = "future"  # a tick the receiver's clock has not reached
    STALE = "stale"  # a tick too old to act on, or from before the receiver's episode


class InvalidMessage(MessageError):
    """A message failed validation, at construction or on decode.

    reason: machine-readable category, for counting.
    """

    def __init__(self, reason: Reason, text: str) -> None:
        super().__init__(text)
        self.reason = reason


class _FieldInvalid(Exception):
    """Raised by a field spec; the codec adds the ``<type>.<field>:`` prefix."""

    def __init__(self, reason: Reason, text: str) -> None:
        super().__init__(text)
        self.reason = reason


# --------------------------------------------------------------------------- field specs


class Spec:
    """Wire rule of one field: how it is checked, and how it travels.

    Subclasses implement :meth:`check` (a value given at construction: normalise to the stored
    Python value, or raise ``_FieldInvalid``) and may override :meth:`from_wire` (a value
    from msgpack) and ``to_wire`` (stored value → msgpack value; ``None`` means unchanged).
    """

    __slots__ = ()
    to_wire: Callable[[Any], Any] | None = None

    def check(self, value: Any) -> Any:
        raise NotImplementedError

    def from_wire(self, value: Any) -> Any:
        return self.check(value)

    def describe(self) -> str:
        """One line for documentation and error messages."""
        raise NotImplementedError


def _type_name(value: Any) -> str:
    if isinstance(value, bytes):
        return "bin"
    return type(value).__name__


class Int(Spec):
    """A signed integer in ``[ge, le]`` (default: the int64 range). ``bool`` is not an int."""

    __slots__ = ("ge", "le")

    def __init__(self, ge: int = _INT64_MIN, le: int = _INT64_MAX) -> None:
        self.ge = ge
        self.le = le

    def check(self, value: Any) -> int:
        if type(value) is not int:
            if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
                raise _FieldInvalid(Reason.WRONG_TYPE, f"expected int, got {_type_name(value)}")
            value = int(value)
        if not self.ge <= value <= self.le:
            raise _FieldInvalid(Reason.OUT_OF_RANGE, f"{value} is outside [{self.ge}, {self.le}]")
        return value

    def describe(self) -> str:
        lo = "" if self.ge == _INT64_MIN else f" ≥ {self.ge}"
        hi = "" if self.le == _INT64_MAX else f" ≤ {self.le}"
        return f"int{lo}{hi}"


_EXACT_INT = 1 << 53  # every int in [-2**53, 2**53] is exactly a float64; beyond, some are not


def _exact_float(i: int) -> float:
    """``float(i)`` if that is exactly ``i``; else raise (float64 would round it silently)."""
    try:
        f = float(i)
    except OverflowError:
        raise _FieldInvalid(Reason.OUT_OF_RANGE, "integer too large for a float64") from None
    if int(f) != i:
        raise _FieldInvalid(
            Reason.OUT_OF_RANGE,
            f"integer {i} is not exactly representable as a float64 (it would round to {f!r});"
            " send a float",
        )
    return f


class Float(Spec):
    """A finite float in ``[ge, le]`` (default: unbounded).

    An int is accepted and converted if float64 holds it exactly (always for ``|i| ≤ 2**53``);
    an int that would be rounded is rejected, so a decoded value is always the value sent.
    """

    __slots__ = ("ge", "le")

    def __init__(self, ge: float = -math.inf, le: float = math.inf) -> None:
        self.ge = ge
        self.le = le

    def check(self, value: Any) -> float:
        if type(value) is not float:
            if isinstance(value, bool | np.bool_) or not isinstance(
                value, int | float | np.integer | np.floating
            ):
                raise _FieldInvalid(Reason.WRONG_TYPE, f"expected float, got {_type_name(value)}")
            if isinstance(value, int | np.integer):
                value = int(value)
                value = float(value) if -_EXACT_INT <= value <= _EXACT_INT else _exact_float(value)
            else:
                value = float(value)
        if not math.isfinite(value):
            raise _FieldInvalid(Reason.NON_FINITE, f"{value} is not finite")
        if not self.ge <= value <= self.le:
            raise _FieldInvalid(Reason.OUT_OF_RANGE, f"{value} is outside [{self.ge}, {self.le}]")
        return value

    def describe(self) -> str:
        lo = "" if self.ge == -math.inf else f" ≥ {self.ge}"
        hi = "" if self.le == math.inf else f" ≤ {self.le}"
        return f"finite float{lo}{hi}"


class Bool(Spec):
    """A boolean (msgpack ``true``/``false``; ints are not booleans)."""

    __slots__ = ()

    def check(self, value: Any) -> bool:
        if type(value) is not bool:
            if not isinstance(value, np.bool_):
                raise _FieldInvalid(Reason.WRONG_TYPE, f"expected bool, got {_type_name(value)}")
            value = bool(value)
        return value

    def describe(self) -> str:
        return "bool"


class Str(Spec):
    """A string of at most ``max_len`` characters, optionally one of ``choices``."""

    __slots__ = ("choices", "max_len")

    def __init__(self, max_len: int = 1000, choices: tuple[str, ...] | None = None) -> None:
        self.max_len = max_len
        self.choices = None if choices is None else tuple(choices)

    def check(self, value: Any) -> str:
        if type(value) is not str:
            if not isinstance(value, str):
                raise _FieldInvalid(Reason.WRONG_TYPE, f"expected str, got {_type_name(value)}")
            value = str.__str__(value)  # a str subclass (an enum member) travels as plain str
        if self.choices is not None:
            if value not in self.choices:
                allowed = ", ".join(repr(c) for c in self.choices)
                raise _FieldInvalid(Reason.OUT_OF_RANGE, f"{value!r} is not one of {allowed}")
        elif len(value) > self.max_len:
            raise _FieldInvalid(
                Reason.OUT_OF_RANGE, f"{len(value)} characters, at most {self.max_len} allowed"
            )
        return value

    def describe(self) -> str:
        if self.choices is not None:
            return "str, one of " + ", ".join(f'"{c}"' for c in self.choices)
        return f"str, ≤ {self.max_len} chars"


_F8 = np.dtype("<f8")


def _non_finite(a: np.ndarray) -> _FieldInvalid:
    i = int(np.flatnonzero(~np.isfinite(a))[0])
    return _FieldInvalid(Reason.NON_FINITE, f"non-finite value {a[i]} at index {i}")


def _finite_view(value: bytes) -> np.ndarray:
    """The float64 values of a msgpack ``bin``, all finite.

    A view of the immutable bytes object msgpack created: read-only, owns its memory.
    """
    a = np.frombuffer(value, dtype="<f8")
    if not all_finite(a):
        raise _non_finite(a)
    return a


class Vec(Spec):
    """A read-only float64 array of shape ``(n,)``, all finite; ``bin`` of ``8 * n`` bytes.

    At construction a list, tuple or numeric ndarray is accepted and copied.
    """

    __slots__ = ("n", "nbytes")

    def __init__(self, n: int) -> None:
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"Vec length must be a positive int, got {n!r}")
        self.n = n
        self.nbytes = 8 * n

    @staticmethod
    def to_wire(value: np.ndarray) -> bytes:
        return value.tobytes()

    def _expected(self) -> str:
        return f"expected {self.n} float64 values ({self.nbytes} bytes)"

    def check(self, value: Any) -> np.ndarray:
        if type(value) is np.ndarray and value.dtype == _F8 and value.shape == (self.n,):
            # The common case (a service's own float64 array): copy, check, freeze.
            a = value.copy()
            if not all_finite(a):
                raise _non_finite(a)
            a.flags.writeable = False
            return a
        big_ints = False  # an int element beyond ±2**53, which float64 may round
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "fiu":
                raise _FieldInvalid(Reason.WRONG_TYPE, f"{self._expected()}, got {value.dtype}")
            if value.dtype.kind in "iu" and value.size:
                big_ints = bool(np.any(value > _EXACT_INT) or np.any(value < -_EXACT_INT))
        elif isinstance(value, list | tuple):
            for x in value:
                if isinstance(x, bool | np.bool_) or not isinstance(
                    x, int | float | np.integer | np.floating
                ):
                    raise _FieldInvalid(
                        Reason.WRONG_TYPE, f"{self._expected()}, got an element {_type_name(x)}"
                    )
                if isinstance(x, int | np.integer) and not -_EXACT_INT <= x <= _EXACT_INT:
                    big_ints = True
        else:
            raise _FieldInvalid(Reason.WRONG_TYPE, f"{self._expected()}, got {_type_name(value)}")
        try:
            a = np.array(value, dtype="<f8")
        except (OverflowError, ValueError, TypeError) as e:
            raise _FieldInvalid(Reason.WRONG_TYPE, f"{self._expected()}: {e}") from None
        if a.shape != (self.n,):
            raise _FieldInvalid(Reason.LENGTH, f"{self._expected()}, got shape {a.shape}")
        if not all_finite(a):
            raise _non_finite(a)
        if big_ints:
            self._check_exact(value, a)
        a.flags.writeable = False
        return a

    @staticmethod
    def _check_exact(value: Any, a: np.ndarray) -> None:
        # Rare path: compare each int element with its float64 in exact Python arithmetic.
        for i, x in enumerate(value.tolist() if isinstance(value, np.ndarray) else value):
            if isinstance(x, int | np.integer) and int(x) != int(a[i]):
                raise _FieldInvalid(
                    Reason.OUT_OF_RANGE,
                    f"element {i}: integer {int(x)} is not exactly representable as a float64"
                    f" (it would round to {float(a[i])!r}); send floats",
                )

    def from_wire(self, value: Any) -> np.ndarray:
        if type(value) is not bytes:
            raise _FieldInvalid(
                Reason.WRONG_TYPE, f"{self._expected()} as msgpack bin, got {_type_name(value)}"
            )
        if len(value) != self.nbytes:
            raise _FieldInvalid(Reason.LENGTH, f"{self._expected()}, got {len(value)} bytes")
        return _finite_view(value)

    def describe(self) -> str:
        return f"float64[{self.n}], bin of {self.nbytes} bytes <f8"


class VarVec(Spec):
    """A read-only float64 array of shape ``(n,)`` with ``lo ≤ n ≤ hi``, all finite.

    Travels like :class:`Vec` (``bin`` of ``8 * n`` bytes ``<f8``); for per-model lists.
    """

    __slots__ = ("hi", "lo")

    def __init__(self, lo: int = 0, hi: int = 64) -> None:
        self.lo = lo
        self.hi = hi

    to_wire = staticmethod(Vec.to_wire)

    def _expected(self) -> str:
        return f"expected {self.lo}..{self.hi} float64 values"

    def _check_len(self, n: int) -> None:
        if not self.lo <= n <= self.hi:
            raise _FieldInvalid(Reason.LENGTH, f"{self._expected()}, got {n}")

    def check(self, value: Any) -> np.ndarray:
        try:
            n = len(value)
        except TypeError:
            raise _FieldInvalid(
                Reason.WRONG_TYPE, f"{self._expected()}, got {_type_name(value)}"
            ) from None
        self._check_len(n)
        if n == 0:
            a = np.zeros(0, dtype="<f8")
            a.flags.writeable = False
            return a
        return Vec(n).check(value)

    def from_wire(self, value: Any) -> np.ndarray:
        if type(value) is not bytes:
            raise _FieldInvalid(
                Reason.WRONG_TYPE, f"{self._expected()} as msgpack bin, got {_type_name(value)}"
            )
        if len(value) % 8:
            raise _FieldInvalid(Reason.LENGTH, f"{len(value)} bytes is not a whole float64 count")
        self._check_len(len(value) // 8)
        return _finite_view(value)

    def describe(self) -> str:
        return f"float64[{self.lo}..{self.hi}], bin <f8"


class StrList(Spec):
    """A tuple of ``lo..hi`` strings of at most ``max_len`` characters (msgpack array)."""

    __slots__ = ("hi", "lo", "max_len")

    def __init__(self, lo: int = 0, hi: int = 64, max_len: int = 200) -> None:
        self.lo = lo
        self.hi = hi
        self.max_len = max_len

    @staticmethod
    def to_wire(value: tuple[str, ...]) -> list[str]:
        return list(value)

    def check(self, value: Any) -> tuple[str, ...]:
        if not isinstance(value, list | tuple):
            raise _FieldInvalid(
                Reason.WRONG_TYPE, f"expected a list of str, got {_type_name(value)}"
            )
        if not self.lo <= len(value) <= self.hi:
            raise _FieldInvalid(
                Reason.LENGTH, f"expected {self.lo}..{self.hi} strings, got {len(value)}"
            )
        item = Str(max_len=self.max_len)
        out = []
        for i, x in enumerate(value):
            try:
                out.append(item.check(x))
            except _FieldInvalid as e:
                raise _FieldInvalid(e.reason, f"element {i}: {e}") from None
        return tuple(out)

    def describe(self) -> str:
        return f"list of {self.lo}..{self.hi} str (≤ {self.max_len} chars)"


# Shorthands for field annotations.
Tick = Annotated[int, Int(ge=0)]
Vec3 = Annotated[np.ndarray, Vec(3)]
Vec4 = Annotated[np.ndarray, Vec(4)]
Vec6 = Annotated[np.ndarray, Vec(6)]
Vec7 = Annotated[np.ndarray, Vec(7)]
MAX_JOINTS = 12
"""The most joints a joint vector carries."""
Joints = Annotated[np.ndarray, VarVec(lo=1, hi=MAX_JOINTS)]
"""One value per joint of the arm (1 to :data:`MAX_JOINTS`, the robot description's count)."""


_DEFAULT_SPECS: dict[Any, Spec] = {int: Int(), float: Float(), bool: Bool(), str: Str()}


# --------------------------------------------------------------------------- msgpack


def _unpack(data: Any, what: str) -> dict[Any, Any]:
    """Bytes → one msgpack map, or InvalidMessage. ``what`` names the expected type."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise InvalidMessage(Reason.NOT_BYTES, f"{what}: expected bytes, got {_type_name(data)}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise InvalidMessage(
            Reason.TOO_LARGE, f"{what}: payload of {len(data)} bytes, limit {MAX_PAYLOAD_BYTES}"
        )
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=_MAX_STR_BYTES,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=_MAX_ARRAY_LEN,
            max_map_len=_MAX_MAP_LEN,
            max_ext_len=0,  # no ext types on the wire (this also refuses msgpack timestamps)
        )
    except msgpack.ExtraData:
        raise InvalidMessage(Reason.TRAILING, f"{what}: trailing bytes after the map") from None
    except Exception as e:  # msgpack raises ValueError subclasses, UnicodeDecodeError, ...
        text = str(e) or type(e).__name__
        reason = Reason.TRUNCATED if "incomplete input" in text else Reason.MALFORMED
        kind = "truncated" if reason is Reason.TRUNCATED else "invalid"
        raise InvalidMessage(reason, f"{what}: {kind} msgpack ({text})") from None
    if type(obj) is not dict:
        raise InvalidMessage(
            Reason.NOT_MAP, f"{what}: payload is not a msgpack map (got {_type_name(obj)})"
        )
    return obj


def _pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# --------------------------------------------------------------------------- messages


class _Codec:
    """Per-class field table, compiled once by :func:`message`."""

    __slots__ = (
        "check_all",
        "fast_decode",
        "fast_values",
        "fields",
        "keyset",
        "names",
        "tag",
        "to_wire",
    )

    def __init__(self, tag: str, fields: list[tuple[str, Spec]], check_all: bool) -> None:
        self.tag = tag
        self.fields = tuple(fields)
        self.names = tuple(name for name, _ in fields)
        self.keyset = frozenset((*_HEADER_KEYS, *self.names))
        self.to_wire = tuple((name, spec.to_wire) for name, spec in fields if spec.to_wire)
        self.check_all = check_all  # the class defines a cross-field check()
        self.fast_decode: Callable[[dict], Any] | None = None  # set by message()
        self.fast_values: Callable[[dict], tuple | None] | None = None  # set by message()


def _wrap(tag: str, name: str, e: _FieldInvalid) -> InvalidMessage:
    return InvalidMessage(e.reason, f"{tag}.{name}: {e}")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Message:
    """Base of every wire message: the header fields present in every payload.

    seq: sequence number of the publisher, counts up from 0 per publisher and key.
    t_sim: sim time [s] (robot time on a real robot) the content refers to.
    t_wall: wall clock when the message was built, Unix time [s].
    """

    TAG: ClassVar[str] = ""
    _codec: ClassVar[_Codec]

    seq: Annotated[int, Int(ge=0)]
    t_sim: Annotated[float, Float(ge=0.0)]
    t_wall: Annotated[float, Float(ge=0.0)]

    def __post_init__(self) -> None:
        codec = type(self).__dict__.get("_codec")
        if codec is None:
            raise TypeError(f"{type(self).__name__} is not a registered message: use @message")
        for name, spec in codec.fields:
            try:
                value = spec.check(getattr(self, name))
            except _FieldInvalid as e:
                raise _wrap(codec.tag, name, e) from None
            object.__setattr__(self, name, value)
        if codec.check_all:
            self.check()

    def check(self) -> None:
        """Cross-field rules of a message class; raise :class:`InvalidMessage`. Default: none."""

    def encode(self) -> bytes:
        """The msgpack payload of this message."""
        codec = self._codec
        d: dict[str, Any] = {"v": SCHEMA_VERSION, "type": codec.tag}
        for name in codec.names:
            d[name] = getattr(self, name)
        for name, to_wire in codec.to_wire:
            d[name] = to_wire(d[name])
        return _pack(d)

    @classmethod
    def encode_trusted(cls, **fields: Any) -> bytes:
        """The payload ``cls(**fields).encode()`` would give, built without the message object and
        without validation: for fields a service computed itself (the controller's command and
        telemetry, 1 kHz). Replaced per class by :func:`message` with a compiled function.

        The caller vouches for the values (finite floats and arrays within their field's range,
        a known mode, ...): nothing is checked but each array's length. Values are converted as
        the constructor converts them (numpy scalars to Python numbers, arrays of float64 to
        their bytes), so valid fields give exactly the bytes of :meth:`encode`
        (``tests/test_messages.py``). A receiver still validates what it decodes.
        """
        raise TypeError(f"{cls.__name__} is not a registered message: use @message")

    @classmethod
    def decode(cls: type[_M], data: bytes) -> _M:
        """Decode and validate a payload of this class; raise :class:`InvalidMessage` only."""
        if cls is Message:
            return decode_any(data)  # type: ignore[return-value]
        codec = cls.__dict__.get("_codec")
        if codec is None:
            raise TypeError(f"{cls.__name__} is not a registered message: use @message")
        return _decode_map(cls, codec, _unpack(data, codec.tag))

    def __eq__(self, other: object) -> bool:
        # dataclass eq compares arrays with ==, whose truth value is ambiguous.
        if type(other) is not type(self):
            return NotImplemented
        for name in self._codec.names:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # arrays are not hashable

    def to_dict(self) -> dict[str, Any]:
        """Header and fields as Python values (arrays as lists), e.g. for JSON or logs."""
        d: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self._codec.tag}
        for name in self._codec.names:
            value = getattr(self, name)
            d[name] = value.tolist() if isinstance(value, np.ndarray) else value
        return d


_M = TypeVar("_M", bound=Message)

_REGISTRY: dict[str, type[Message]] = {}
MESSAGE_TYPES: Mapping[str, type[Message]] = types.MappingProxyType(_REGISTRY)
"""Every registered message class by its type tag."""

_TAG = re.compile(r"^[a-z][a-z0-9_]*$")


def _spec_of(cls_name: str, name: str, hint: Any) -> Spec:
    if typing.get_origin(hint) is Annotated:
        specs = [m for m in hint.__metadata__ if isinstance(m, Spec)]
        if len(specs) != 1:
            raise TypeError(f"{cls_name}.{name}: Annotated[...] needs exactly one Spec")
        return specs[0]
    spec = _DEFAULT_SPECS.get(hint)
    if spec is None:
        raise TypeError(
            f"{cls_name}.{name}: no wire rule for {hint!r}; use int, float, bool, str or "
            "Annotated[..., Int/Float/Bool/Str/Vec(...)]"
        )
    return spec


def message(tag: str) -> Callable[[type], type]:
    """Class decorator: make a :class:`Message` subclass a wire message with type tag ``tag``."""
    if not isinstance(tag, str) or not _TAG.match(tag):
        raise ValueError(f"message tag {tag!r}: use lowercase letters, digits and '_'")

    def wrap(cls: type) -> type:
        if not issubclass(cls, Message):
            raise TypeError(f"{cls.__name__} must derive from Message")
        if tag in _REGISTRY:
            raise TypeError(f"message tag {tag!r} is already used by {_REGISTRY[tag].__name__}")
        dc = dataclasses.dataclass(frozen=True, slots=True, kw_only=True, eq=False)(cls)
        hints = typing.get_type_hints(dc, include_extras=True)
        fields = []
        for f in dataclasses.fields(dc):
            if f.name in _HEADER_KEYS:
                raise TypeError(f"{cls.__name__}.{f.name}: name reserved for the header")
            fields.append((f.name, _spec_of(cls.__name__, f.name, hints[f.name])))
        dc.TAG = tag
        dc._codec = _Codec(tag, fields, check_all=dc.check is not Message.check)
        dc._codec.fast_decode = _compile_fast_decode(dc, dc._codec)
        dc._codec.fast_values = _compile_fast_decode(dc, dc._codec, values=True)
        dc.encode_trusted = staticmethod(_compile_trusted_encode(dc, dc._codec))
        _REGISTRY[tag] = dc
        return dc

    return wrap


def _decode_map(cls: type[_M], codec: _Codec, m: dict[Any, Any]) -> _M:
    if codec.fast_decode is not None:
        obj = codec.fast_decode(m)
        if obj is not None:
            if codec.check_all:
                obj.check()
            return obj
    tag = codec.tag
    if m.keys() != codec.keyset:
        _reject_keys(tag, codec, m)
    v = m["v"]
    if type(v) is not int or v != SCHEMA_VERSION:
        raise InvalidMessage(
            Reason.VERSION, f"{tag}: schema version {v!r}, this build speaks {SCHEMA_VERSION}"
        )
    if m["type"] != tag:
        raise InvalidMessage(Reason.TYPE_TAG, f"{tag}: payload has type {m['type']!r}")
    obj = object.__new__(cls)
    for name, spec in codec.fields:
        try:
            value = spec.from_wire(m[name])
        except _FieldInvalid as e:
            raise _wrap(tag, name, e) from None
        object.__setattr__(obj, name, value)
    if codec.check_all:
        obj.check()
    return obj


def _reject_keys(tag: str, codec: _Codec, m: dict[Any, Any]) -> typing.NoReturn:
    # Version and tag first: a message of another schema or type is expected to differ in keys.
    if "v" in m and m["v"] != SCHEMA_VERSION:
        raise InvalidMessage(
            Reason.VERSION, f"{tag}: schema version {m['v']!r}, this build speaks {SCHEMA_VERSION}"
        )
    if "type" in m and m["type"] != tag:
        raise InvalidMessage(Reason.TYPE_TAG, f"{tag}: payload has type {m['type']!r}")
    missing = [k for k in (*_HEADER_KEYS, *codec.names) if k not in m]
    if missing:
        raise InvalidMessage(Reason.MISSING_FIELD, f"{tag}: missing field(s) {', '.join(missing)}")
    unknown = sorted(repr(k) for k in m if k not in codec.keyset)
    raise InvalidMessage(Reason.UNKNOWN_FIELD, f"{tag}: unknown field(s) {', '.join(unknown)}")


def decode_any(data: bytes) -> Message:
    """Decode a payload of any registered type, dispatching on its ``type`` tag."""
    m = _unpack(data, "message")
    cls = _class_of(m)
    return _decode_map(cls, cls._codec, m)


class Row(typing.NamedTuple):
    """A decoded message as its class and its field values (:func:`decode_row`)."""

    cls: type[Message]
    values: tuple[Any, ...]


def row_fields(cls: type[Message]) -> tuple[tuple[str, Spec], ...]:
    """The fields of a message class in the order of :attr:`Row.values`: (name, spec), the
    header's ``seq``, ``t_sim``, ``t_wall`` first."""
    return cls._codec.fields


def decode_row(data: bytes, tags: typing.Container[str]) -> Message | Row:
    """Decode a payload of any registered type, as :func:`decode_any` does; for a type whose tag
    is in ``tags``, return its :class:`Row` instead of the message object: the field values in
    :func:`row_fields` order, each ``Vec`` and ``VarVec`` field as its ``8·n`` little-endian
    bytes, not an array. For a consumer that gathers the fields of many messages into columns (the
    recorder): no object, no array per field.

    Accepts and rejects exactly what :func:`decode_any` does: the compiled checks of the fast
    decode, the spec-by-spec path for the rest (and for a class with a cross-field ``check``);
    raises :class:`InvalidMessage` only.
    """
    m = _unpack(data, "message")
    cls = _class_of(m)
    codec = cls._codec
    if codec.tag not in tags:
        return _decode_map(cls, codec, m)
    if codec.fast_values is not None and not codec.check_all:
        values = codec.fast_values(m)
        if values is not None:
            return Row(cls, values)
    return row_of(_decode_map(cls, codec, m))


def decode_values(cls: type[Message], data: bytes) -> tuple[Any, ...]:
    """The field values of a payload of ``cls`` in :func:`row_fields` order (each ``Vec`` as its
    ``8·n`` bytes), as :attr:`Row.values`: accepts and rejects exactly what ``cls.decode``
    does, with the same reasons and texts (raises :class:`InvalidMessage` only), without the
    message object where the compiled fast decode applies. For a consumer that takes one known
    type off its own key into columns (``comply eval``'s states and telemetry)."""
    codec = cls.__dict__.get("_codec")
    if codec is None:
        raise TypeError(f"{cls.__name__} is not a registered message: use @message")
    m = _unpack(data, codec.tag)
    if codec.fast_values is not None and not codec.check_all:
        values = codec.fast_values(m)
        if values is not None:
            return values
    return row_of(_decode_map(cls, codec, m)).values


def row_of(msg: Message) -> Row:
    """The :class:`Row` of a message object (what :func:`decode_row` gives for its payload)."""
    return Row(
        type(msg),
        tuple(
            getattr(msg, name).tobytes() if type(spec) in (Vec, VarVec) else getattr(msg, name)
            for name, spec in msg._codec.fields
        ),
    )


def _class_of(m: dict[Any, Any]) -> type[Message]:
    """The registered class of an unpacked payload's ``type`` tag, or InvalidMessage."""
    tag = m.get("type")
    cls = _REGISTRY.get(tag) if type(tag) is str else None
    if cls is None:
        if "v" in m and m["v"] != SCHEMA_VERSION:
            raise InvalidMessage(
                Reason.VERSION,
                f"message: schema version {m['v']!r}, this build speaks {SCHEMA_VERSION}",
            )
        known = ", ".join(sorted(_REGISTRY))
        raise InvalidMessage(
            Reason.TYPE_TAG if "type" in m else Reason.MISSING_FIELD,
            f"message: unknown type {tag!r} (known: {known})",
        )
    return cls


# --------------------------------------------------------------------------- compiled paths
#
# Both are generated once per class by :func:`message`, as dataclasses generate ``__init__``:
# straight-line code over the class's fields, without a call per field.
#
# The fast decode accepts exactly what the field specs accept when every value has its
# canonical wire type (an int for Int, a float for Float, a bin of the right length for Vec,
# ...) and returns None on anything else; the spec-by-spec path (_decode_map) then decides, so
# every rejection and its message are the ones that path gives. The finiteness of all Vec
# fields is one check on the sum of their values (a NaN or an infinity makes it non-finite; so
# does an overflow of finite values, which the slow path then accepts).


def _float_test(var: str, spec: Float) -> str:
    tests = [f"type({var}) is not float", f"{var} - {var} != 0.0"]  # not a float, inf or NaN
    if spec.ge != -math.inf:
        tests.append(f"{var} < {spec.ge!r}")
    if spec.le != math.inf:
        tests.append(f"{var} > {spec.le!r}")
    return " or ".join(tests)


def _compile_fast_decode(cls: type, codec: _Codec, values: bool = False) -> Callable[[dict], Any]:
    """``fast_decode(m)``: the message of unpacked map ``m``, or None to leave it to the
    spec-by-spec path (see the comment above). ``values``: ``fast_values(m)`` instead, which
    checks the same and returns the field values (a ``Vec``'s and a ``VarVec``'s as its bytes)
    as a tuple."""
    env: dict[str, Any] = {
        "cls": cls,
        "keyset": codec.keyset,
        "VERSION": SCHEMA_VERSION,
        "new": object.__new__,
        "setattr": object.__setattr__,
        "frombuffer": np.frombuffer,
        "F8": _F8,  # a dtype object, not its name: 0.2 µs a call instead of 0.7
        "isfinite": math.isfinite,
        "FieldInvalid": _FieldInvalid,
    }
    lines = [
        "def fast_decode(m):",
        "    if m.keys() != keyset:",
        "        return None",
        "    v = m['v']",
        f"    if type(v) is not int or v != VERSION or m['type'] != {codec.tag!r}:",
        "        return None",
    ]
    vec_vars, vec_count = [], 0
    for i, (name, spec) in enumerate(codec.fields):
        x = f"x{i}"
        lines.append(f"    {x} = m[{name!r}]")
        kind = type(spec)
        if kind is Int:
            test = f"type({x}) is not int or not {spec.ge} <= {x} <= {spec.le}"
        elif kind is Float:
            test = _float_test(x, spec)
        elif kind is Bool:
            test = f"type({x}) is not bool"
        elif kind is Str and spec.choices is not None:
            env[f"choices{i}"] = frozenset(spec.choices)
            test = f"type({x}) is not str or {x} not in choices{i}"
        elif kind is Str:
            test = f"type({x}) is not str or len({x}) > {spec.max_len}"
        elif kind is Vec:
            test = f"type({x}) is not bytes or len({x}) != {spec.nbytes}"
            vec_vars.append(x)
            vec_count += spec.n
        else:  # any other rule: its own from_wire (a row keeps a VarVec's bytes, as a Vec's)
            env[f"spec{i}"] = spec
            check = f"spec{i}.from_wire({x})"
            keep = values and kind is VarVec
            lines += [
                "    try:",
                f"        {check}" if keep else f"        {x} = {check}",
                "    except FieldInvalid:",
                "        return None",
            ]
            continue
        lines += [f"    if {test}:", "        return None"]
    if vec_vars:
        env["unpack_all"] = struct.Struct(f"<{vec_count}d").unpack
        lines += [
            f"    if not isfinite(sum(unpack_all({' + '.join(vec_vars)}))):",
            "        return None",
        ]
    if values:
        lines.append(f"    return ({''.join(f'x{i}, ' for i in range(len(codec.fields)))})")
        exec("\n".join(lines), env)  # the source comes from the field specs alone
        return env["fast_decode"]
    lines.append("    obj = new(cls)")
    for i, (name, spec) in enumerate(codec.fields):
        value = f"frombuffer(x{i}, F8)" if type(spec) is Vec else f"x{i}"  # as _finite_view
        lines.append(f"    setattr(obj, {name!r}, {value})")
    lines.append("    return obj")
    exec("\n".join(lines), env)  # the source comes from the field specs alone
    return env["fast_decode"]


_PACKERS = threading.local()


def _pack_trusted(obj: dict[str, Any]) -> bytes:
    """``packb(obj, use_bin_type=True)`` with this thread's packer (``packb`` builds one per
    call; the output is the same)."""
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    try:
        return packer.pack(obj)
    except Exception:
        _PACKERS.packer = None  # never reuse a packer an error may have left half full
        raise


def _vec_bytes(value: Any, n: int | None, what: str) -> bytes:
    """The ``<f8`` bytes of an array-like of ``n`` values (any number if None)."""
    b = np.asarray(value, dtype=_F8).tobytes()
    if n is not None and len(b) != 8 * n:
        raise InvalidMessage(
            Reason.LENGTH, f"{what}: expected {n} float64 values, got {len(b) // 8}"
        )
    return b


def _varvec_bytes(value: Any, lo: int, hi: int, what: str) -> bytes:
    """The ``<f8`` bytes of an array-like of ``lo`` to ``hi`` values."""
    b = np.asarray(value, dtype=_F8).tobytes()
    if not 8 * lo <= len(b) <= 8 * hi:
        raise InvalidMessage(
            Reason.LENGTH, f"{what}: expected {lo}..{hi} float64 values, got {len(b) // 8}"
        )
    return b


def _compile_trusted_encode(cls: type, codec: _Codec) -> Callable[..., bytes]:
    """``encode_trusted(**fields)`` of ``cls`` (:meth:`Message.encode_trusted`)."""
    # The function's parameters are the field names; its globals start with "_t_" so that no
    # field name (EpisodeEvent has an ``index``) can hide one.
    env: dict[str, Any] = {
        "_t_pack": _pack_trusted,
        "_t_index": operator.index,
        "_t_vec": _vec_bytes,
        "_t_varvec": _varvec_bytes,
        "_t_str": str.__str__,
        "_t_ndarray": np.ndarray,
        "_t_f8": _F8,
        "_t_version": SCHEMA_VERSION,
    }
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    params, items = [], ["'v': _t_version", f"'type': {codec.tag!r}"]
    for i, (name, spec) in enumerate(codec.fields):
        if defaults[name] is dataclasses.MISSING:
            params.append(name)
        else:
            env[f"_t_default{i}"] = defaults[name]
            params.append(f"{name}=_t_default{i}")
        kind = type(spec)
        if kind is Int:
            wire = f"_t_index({name})"
        elif kind is Float:
            wire = f"float({name})"
        elif kind is Bool:
            wire = f"bool({name})"
        elif kind is Str:
            wire = f"_t_str({name})"  # a str subclass (an enum member) travels as plain str
        elif kind is Vec:
            what = f"{codec.tag}.{name}"
            wire = (
                f"({name}.tobytes() if type({name}) is _t_ndarray and {name}.dtype is _t_f8"
                f" and {name}.shape == ({spec.n},) else _t_vec({name}, {spec.n}, {what!r}))"
            )
        elif kind is VarVec:
            what = f"{codec.tag}.{name}"
            wire = f"_t_varvec({name}, {spec.lo}, {spec.hi}, {what!r})"
        else:  # other rules (StrList): their wire form of the checked value
            env[f"_t_spec{i}"] = spec
            wire = f"_t_spec{i}.check({name})"
            if spec.to_wire is not None:
                wire = f"_t_spec{i}.to_wire({wire})"
        items.append(f"{name!r}: {wire}")
    src = f"def encode_trusted(*, {', '.join(params)}):\n    return _t_pack({{{', '.join(items)}}})"
    exec(src, env)  # the source comes from the field specs alone
    fn = env["encode_trusted"]
    fn.__doc__ = Message.encode_trusted.__doc__
    fn.__qualname__ = f"{cls.__name__}.encode_trusted"
    return fn


# --------------------------------------------------------------------------- counting


@dataclasses.dataclass
class DecodeStats:
    """Counts decoded and rejected messages of one subscription; a service keeps running.

    ok: messages decoded.
    rejected: rejected messages by :class:`Reason`.
    last_error: text of the last rejection ("" if none).
    """

    ok: int = 0
    rejected: Counter[Reason] = dataclasses.field(default_factory=Counter)
    last_error: str = ""

    def decode(self, cls: type[_M], data: bytes) -> _M | None:
        """``cls.decode(data)``, counted; None if the message was rejected."""
        try:
            msg = cls.decode(data)
        except InvalidMessage as e:
            self.count_rejected(e)
            return None
        self.ok += 1
        return msg

    def count_rejected(self, error: InvalidMessage) -> None:
        """Count one rejection (for callers that decode themselves)."""
        self.rejected[error.reason] += 1
        self.last_error = str(error)

    def reject(self, reason: Reason, text: str) -> None:
        """Count a decoded message the receiver refuses (e.g. :attr:`Reason.FUTURE`): it was
        counted as ok by :meth:`decode`, and now is not."""
        self.ok -= 1
        self.rejected[reason] += 1
        self.last_error = text

    @property
    def total_rejected(self) -> int:
        """Rejected messages, all reasons."""
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, Any]:
        """Plain counters, e.g. for a status message or a log line."""
        return {
            "ok": self.ok,
            "rejected": {str(k): n for k, n in sorted(self.rejected.items())},
            "last_error": self.last_error,
        }


# --------------------------------------------------------------------------- the messages

MODES: tuple[str, ...] = ("normal", "adaptive", "recovery")
"""Controller modes the supervisor can request."""

UNKNOWN_MODE = "unknown"
"""``Score.controller_mode`` of a predictor that does not report the controller's mode."""

EPISODE_EVENTS: tuple[str, ...] = (
    "start",
    "disturbance_start",
    "disturbance_onset",
    "disturbance_end",
    "end",
)
"""Kinds of :class:`EpisodeEvent`."""


@message("state")
class State(Message):
    """Robot bridge → controller, every control tick (1 kHz); key ``Keys.state``.

    tick: control tick index, ``t_sim = tick * dt``.
    q: joint positions [rad]  # (n,): one per joint, 1 to MAX_JOINTS
    dq: joint velocities [rad/s]  # (n,)
    tau_measured: joint torques actually applied / measured [N·m]  # (n,)
    p_world_tool: tool point position in the world frame [m]  # (3,)
    quat_world_tool: tool orientation in the world frame, unit quaternion (w, x, y, z)  # (4,)
    v_world_tool: twist of the tool at the tool point, world frame,
        (vx, vy, vz, wx, wy, wz) [m/s, rad/s]  # (6,)
    wrench_tool: wrench exerted by the environment on the tool, tool frame at the tool point,
        (fx, fy, fz, mx, my, mz) [N, N·m]  # (6,)
    contact: the tool touches the surface (or an obstacle).
    held: the bridge is holding (damped gravity compensation) because the last command was
        stale; ``tau_measured`` is then the hold torque, not the controller's.
    """

    tick: Tick
    q: Joints
    dq: Joints
    tau_measured: Joints
    p_world_tool: Vec3
    quat_world_tool: Vec4
    v_world_tool: Vec6
    wrench_tool: Vec6
    contact: bool
    held: bool


@message("command")
class Command(Message):
    """Controller → robot bridge, one per :class:`State`; key ``Keys.command``.

    tick: the state tick this command was computed for.
    tau: joint torque command, after the controller's clamps [N·m]  # (n,)
    """

    tick: Tick
    tau: Joints


@message("mode")
class Mode(Message):
    """Supervisor → controller, on change and periodically; key ``Keys.mode``.

    mode: "normal" (stiff, task force), "adaptive" (compliant), or "recovery" (stiffness
        ramping back up).
    effective_tick: state tick from which the controller applies the mode.
    cause: why the supervisor chose this mode, free text for logs.
    """

    mode: Annotated[str, Str(choices=MODES)]
    effective_tick: Tick
    cause: Annotated[str, Str(max_len=200)] = ""


@message("episode")
class EpisodeEvent(Message):
    """Robot bridge → anyone, when it happens; key ``Keys.episode``.

    event: "start", "disturbance_start", "disturbance_onset" (it first acts on the robot: an
        obstacle's first contact; the start for the other kinds), "disturbance_end" or "end".
    tick: state tick at which the event happened.
    scenario: scenario name.
    detail: e.g. the disturbance kind ("collision", "drag", ...); "" for start / end.
    index: index of the disturbance in the scenario's list, -1 for start / end.
    """

    event: Annotated[str, Str(choices=EPISODE_EVENTS)]
    tick: Tick
    scenario: Annotated[str, Str(max_len=200)]
    detail: Annotated[str, Str(max_len=200)] = ""
    index: Annotated[int, Int(ge=-1)] = -1


PATTERN_NAMES: tuple[str, ...] = ("circle", "line", "figure8", "zigzag")
"""Wiping patterns a :class:`Task` can ask for (``common.pattern.PATTERNS``)."""


@message("task")
class Task(Message):
    """Supervisor → controller, at episode start and then at 1 Hz; key ``Keys.task``.

    The wiping task of one episode: a periodic pattern in the tangent plane of the surface at the
    anchor, and the target force profile F(t) = force_n − force_amplitude_n·sin(2πt/period_s)
    with t the time since wiping started.

    episode: episode name (the scenario's), to tell tasks of successive episodes apart.
    pattern: one of "circle", "line", "figure8", "zigzag".
    size_m: pattern size [m] (circle diameter, line length, figure-8 / zig-zag width).
    period_s: one loop of the pattern [s].
    force_n, force_amplitude_n: target force profile [N].
    settle_s: time from the first state to the start of the motion, spent pressing [s].
    anchor_world: the pattern's centre on the surface (the wiping area's centre), world
        frame [m]  # (3,)
    quat_world_task: orientation of the task frame in world (w, x, y, z): x, y span the
        tangent plane, z is the surface normal pointing out of the surface  # (4,)
    """

    episode: Annotated[str, Str(max_len=200)]
    pattern: Annotated[str, Str(choices=PATTERN_NAMES)]
    size_m: Annotated[float, Float(ge=0.0, le=1.0)]
    period_s: Annotated[float, Float(ge=0.1, le=600.0)]
    force_n: Annotated[float, Float(ge=0.0, le=100.0)]
    force_amplitude_n: Annotated[float, Float(ge=0.0, le=100.0)]
    settle_s: Annotated[float, Float(ge=0.0, le=60.0)]
    anchor_world: Vec3
    quat_world_task: Vec4


TELEMETRY_LIMITS = {
    "position": 1,
    "velocity": 2,
    "velocity_clamp": 4,
    "torque": 8,
    "torque_rate": 16,
}
"""The bits of ``Telemetry.limits`` by name: a joint inside its position margin, velocity
damping, velocity clamp, torque limit, torque-rate limit."""


@message("telemetry")
class Telemetry(Message):
    """Controller → predictor, recorder; one per control tick, in batches (:func:`encode_batch`);
    key ``Keys.telemetry``.

    tick: the state tick this telemetry belongs to (the command of the same tick).
    mode: the controller's mode ("normal", "adaptive", "recovery").
    phase: pattern phase in loops since wiping started (0 before; grows by 1 per period).
    f_target_n: target force along the target direction [N].
    f_measured_n: measured contact force along the target direction [N].
    n_target_world: target force direction: unit surface normal estimate, world frame  # (3,)
    v_tool: twist of the tool in the tool frame (vx, vy, vz, wx, wy, wz) [m/s, rad/s]  # (6,)
    wrench_tool: the state's wrench, tool frame (fx, fy, fz, mx, my, mz) [N, N·m]  # (6,)
    p_ref_world: reference position of the impedance law [m]  # (3,)
    p_path_world: the VMP path point of the current phase on the surface plane [m]  # (3,)
    pose_error: impedance pose error (p_ref − p, log(R_ref Rᵀ)) in world [m, rad]  # (6,)
    stiffness_scale: adaptation factor of all adaptive parameters, 1 = full, 0 = compliant.
    k_trans_n_per_m: current translational stiffness K_c [N/m].
    kp_force: current proportional gain of the force PID [m/s/N].
    friction_mu: online estimate of the friction coefficient.
    tau_computed: torque the control law computed [N·m]  # (n,)
    tau_applied: torque sent after the torque guard's clamps [N·m]  # (n,)
    compute_us: controller compute time of this tick [µs].
    q, dq, tau_measured: the joint state of the answered State (``State.q``, ``dq``,
        ``tau_measured``): what a momentum observer on the telemetry needs  # (n,) each
    limits: the limits that acted on this tick's torque, bits: 1 a joint's position margin,
        2 velocity damping, 4 velocity clamp, 8 torque limit, 16 torque-rate limit (0: none;
        ``services.controller.safety.LIMIT_*``).
    """

    tick: Tick
    mode: Annotated[str, Str(choices=MODES)]
    phase: Annotated[float, Float(ge=0.0)]
    f_target_n: float
    f_measured_n: float
    n_target_world: Vec3
    v_tool: Vec6
    wrench_tool: Vec6
    p_ref_world: Vec3
    p_path_world: Vec3
    pose_error: Vec6
    stiffness_scale: Annotated[float, Float(ge=0.0, le=1.0)]
    k_trans_n_per_m: Annotated[float, Float(ge=0.0)]
    kp_force: Annotated[float, Float(ge=0.0)]
    friction_mu: Annotated[float, Float(ge=0.0)]
    tau_computed: Joints
    tau_applied: Joints
    compute_us: Annotated[float, Float(ge=0.0)]
    q: Joints
    dq: Joints
    tau_measured: Joints
    limits: Annotated[int, Int(ge=0, le=31)] = 0


BATCH_ROW_TYPES = ("telemetry", "state", "command")
"""The messages that travel in batches: the controller's telemetry on ``Keys.telemetry``, and
the robot bridge's log of the states it published and of the commands it took, on
``Keys.state_log`` and ``Keys.command_log`` (:func:`encode_batch`)."""

BATCH_TAGS = {row: f"{row}_batch" for row in BATCH_ROW_TYPES}
"""Row type → type tag of its batch (``telemetry_batch``, ``state_batch``, ``command_batch``)."""

BATCH_TAG = BATCH_TAGS["telemetry"]
"""Type tag of a batch of telemetry payloads on ``Keys.telemetry``."""

BATCH_MAX_ROWS = 64
"""Most payloads one batch carries."""

_BATCH_KEYS = ("v", "type", "seq", "t_sim", "t_wall", "rows")


def _prefix(tag: str) -> bytes:
    """The bytes after a map's header of a payload that starts ``{"v": 1, "type": tag, ...``."""
    return msgpack.packb({"v": SCHEMA_VERSION, "type": tag}, use_bin_type=True)[1:]


_BATCH_PREFIXES = {_prefix(tag): row for row, tag in BATCH_TAGS.items()}
_BATCH_PREFIX_LENS = tuple(sorted({len(p) for p in _BATCH_PREFIXES}))
_ROW_PREFIX = {row: _prefix(row) for row in BATCH_ROW_TYPES}
_MAP_HEADER_LEN = {0xDE: 3, 0xDF: 5}  # map 16 / map 32; a fixmap's header is 1 byte


def encode_batch(
    rows: list[bytes], seq: int, t_sim: float, t_wall: float, row_type: str = "telemetry"
) -> bytes:
    """One payload carrying the payloads ``rows`` of ``row_type`` (one of
    :data:`BATCH_ROW_TYPES`; 1 to :data:`BATCH_MAX_ROWS`, oldest first; each a whole payload
    whose map starts with ``v`` and ``type``, see :func:`starts_canonical`): a msgpack map with
    the keys ``v``, ``type`` (``BATCH_TAGS[row_type]``), ``seq``, ``t_sim`` (of the newest
    row), ``t_wall`` and ``rows`` (a list of bin), in this order."""
    tag = BATCH_TAGS[row_type]
    if not 1 <= len(rows) <= BATCH_MAX_ROWS:
        raise ValueError(f"a {tag} holds 1 to {BATCH_MAX_ROWS} rows, got {len(rows)}")
    return _pack_trusted(
        {"v": SCHEMA_VERSION, "type": tag, "seq": int(seq), "t_sim": float(t_sim),
         "t_wall": float(t_wall), "rows": rows}
    )  # fmt: skip


_BATCH_HEADER = (("seq", Int(ge=0)), ("t_sim", Float(ge=0.0)), ("t_wall", Float(ge=0.0)))


def batch_type(payload: bytes) -> str | None:
    """The row type of a batch (``"telemetry"``, ``"state"`` or ``"command"``), or None for
    any other payload; from the payload's first bytes only."""
    if type(payload) is not bytes:
        return None
    for n in _BATCH_PREFIX_LENS:
        row = _BATCH_PREFIXES.get(payload[1 : 1 + n])
        if row is not None:
            return row
    return None


def starts_canonical(payload: bytes, row_type: str) -> bool:
    """Whether ``payload`` starts as a row of a ``row_type`` batch must: a map whose first
    keys are ``v`` = 1 and ``type`` = ``row_type`` (every encoder here writes them first; a
    decoder accepts any key order, a batch does not)."""
    if type(payload) is not bytes or not payload:
        return False
    start = _MAP_HEADER_LEN.get(payload[0], 1)
    prefix = _ROW_PREFIX[row_type]
    return payload[start : start + len(prefix)] == prefix


def batch_rows(payload: bytes) -> tuple[bytes, ...] | list[bytes]:
    """The payloads one payload carries: the rows of a batch (:func:`encode_batch`, of any
    type of :data:`BATCH_ROW_TYPES`), checked as a whole (its header, 1 to
    :data:`BATCH_MAX_ROWS` rows, each a bin whose map starts with ``v`` and the batch's row
    ``type``; each row is then decoded, and counted, as one message by the caller), or
    ``(payload,)`` for any other payload (one message, or whatever the caller's decode
    rejects). Raises :class:`InvalidMessage` for a batch that is not well-formed: none of its
    rows is used then."""
    row_type = batch_type(payload)
    if row_type is None:
        return (payload,)
    tag = BATCH_TAGS[row_type]
    m = _unpack(payload, tag)
    if tuple(m) != _BATCH_KEYS:
        raise InvalidMessage(
            Reason.UNKNOWN_FIELD if set(m) - set(_BATCH_KEYS) else Reason.MISSING_FIELD,
            f"{tag}: keys {sorted(map(str, m))}, expected {', '.join(_BATCH_KEYS)} in this order",
        )
    for name, spec in _BATCH_HEADER:  # the header's rules, as in every message
        try:
            spec.check(m[name])
        except _FieldInvalid as e:
            raise _wrap(tag, name, e) from None
    rows = m["rows"]
    if type(rows) is not list or not 1 <= len(rows) <= BATCH_MAX_ROWS:
        got = f"{len(rows)} rows" if type(rows) is list else _type_name(rows)
        raise InvalidMessage(
            Reason.LENGTH if type(rows) is list else Reason.WRONG_TYPE,
            f"{tag}.rows: expected a list of 1 to {BATCH_MAX_ROWS} {row_type} payloads, got {got}",
        )
    for i, row in enumerate(rows):
        if not starts_canonical(row, row_type):
            raise InvalidMessage(
                Reason.TYPE_TAG,
                f"{tag}.rows[{i}]: not a {row_type} payload (a bin whose map starts with "
                f"v and type = {row_type!r})",
            )
    return rows


@message("score")
class Score(Message):
    """Predictor → supervisor, recorder: one per scoring tick; key ``Keys.score``.

    The paper's score is log p(F | V): the log-probability of the observed force under the
    distribution each model predicts from the velocity window. Physical units: log-density of a
    3-D force [log N⁻³], summed over the window's judged samples (the newest ``score_samples``
    of the predictor's config; all L for the paper's window score). The models are combined by
    the sum rule the supervisor decides on, ``common.forcemodel.sumrule.relative_score`` of
    ``per_model``, ``references`` and ``weights``; the message carries its terms, not its value
    (the supervisor may be configured with another reference).

    tick: telemetry tick of the window's newest sample.
    models: the models that scored this window, ``name@version``, in a fixed order.
    weights: sum-rule weight of each model, summing to 1  # (n_models,)
    per_model: each model's log-likelihood of the window's judged samples  # (n_models,)
    f_measured_tool: newest window sample of the measured tool-frame force [N]  # (3,)
    f_mean_tool: predicted mean of that sample, models mixed by their posterior weight [N]  # (3,)
    f_sigma_tool: predicted standard deviation of that sample [N]  # (3,)
    compute_us: time to score this window, all models [µs].
    references: each model's calibrated normal-score reference from its manifest (the window
        score that held-out normal data stays above), or empty when a model has none  # (n,)
    controller_mode, stiffness_scale: the controller's mode and adaptation factor at ``tick``
        (from the same telemetry), so the supervisor sees when recovery has finished, and
        which scores describe a controller that had not applied its last mode yet;
        ``"unknown"`` (the default) for a predictor that does not report the mode.
    phase: the pattern's phase at ``tick`` (``Telemetry.phase``: 0 until the wiping starts,
        after the planned approach and the settling), so the supervisor judges wiping only;
        −1 (the default) for a predictor that does not report it.
    """

    tick: Tick
    models: Annotated[tuple, StrList(lo=1, hi=16)]
    weights: Annotated[np.ndarray, VarVec(lo=1, hi=16)]
    per_model: Annotated[np.ndarray, VarVec(lo=1, hi=16)]
    f_measured_tool: Vec3
    f_mean_tool: Vec3
    f_sigma_tool: Vec3
    compute_us: Annotated[float, Float(ge=0.0)]
    references: Annotated[np.ndarray, VarVec(lo=0, hi=16)] = ()
    controller_mode: Annotated[str, Str(choices=(*MODES, UNKNOWN_MODE))] = UNKNOWN_MODE
    stiffness_scale: Annotated[float, Float(ge=0.0, le=1.0)] = 1.0
    phase: Annotated[float, Float(ge=-1.0)] = -1.0

    def check(self) -> None:
        n = len(self.models)
        if self.weights.size != n or self.per_model.size != n:
            raise InvalidMessage(
                Reason.LENGTH,
                f"score.models: {n} models but {self.weights.size} weights and "
                f"{self.per_model.size} per-model scores",
            )
        if self.references.size not in (0, n):
            raise InvalidMessage(
                Reason.LENGTH,
                f"score.references: {self.references.size} references for {n} models",
            )


@message("status")
class Status(Message):
    """Supervisor → anyone, one per score it decided on (and one at start-up); key
    ``Keys.status``.

    In lockstep the robot bridge waits at every decision tick for the status of that tick, so
    the mode a score causes applies from the very next tick whatever the compute speed.

    tick: the score tick this decision belongs to (the newest telemetry tick scored).
    mode: the mode in force after this decision.
    score: the relative score decided on: the models' window log-likelihoods, each relative to
        its reference, combined by the sum rule (``common.forcemodel.sumrule.relative_score``).
    reference: the level the deficit is measured from (``detector.reference_offset``).
    abnormal_score: the paper's abnormal score after this score (≤ 0) [log-likelihood·s].
    threshold: the abnormal score below which the supervisor goes adaptive (< 0).
    detecting: scores are arriving and being judged (False while fail-safe or idle).
    failsafe: the supervisor holds the robot compliant because the predictor is gone or silent.
    cause: the reason of the last transition, for logs.
    """

    tick: Tick
    mode: Annotated[str, Str(choices=MODES)]
    score: float
    reference: float
    abnormal_score: Annotated[float, Float(le=0.0)]
    threshold: Annotated[float, Float(le=0.0)]
    detecting: bool
    failsafe: bool
    cause: Annotated[str, Str(max_len=200)] = ""


__all__ = [
    "BATCH_MAX_ROWS",
    "BATCH_ROW_TYPES",
    "BATCH_TAG",
    "BATCH_TAGS",
    "EPISODE_EVENTS",
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "MODES",
    "PATTERN_NAMES",
    "SCHEMA_VERSION",
    "Bool",
    "Command",
    "DecodeStats",
    "EpisodeEvent",
    "Float",
    "Int",
    "InvalidMessage",
    "Message",
    "Mode",
    "Reason",
    "Row",
    "Score",
    "Spec",
    "State",
    "Status",
    "Str",
    "StrList",
    "Task",
    "Telemetry",
    "Tick",
    "VarVec",
    "Vec",
    "Vec3",
    "Vec4",
    "Vec6",
    "Vec7",
    "batch_rows",
    "batch_type",
    "decode_any",
    "decode_row",
    "encode_batch",
    "message",
    "row_fields",
    "row_of",
    "starts_canonical",
]
