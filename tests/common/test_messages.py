"""Tests of common/messages.py: round trips, validation, and hostile input to every decoder."""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Annotated, Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import messages
from common.errors import MessageError
from common.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Bool,
    Command,
    DecodeStats,
    EpisodeEvent,
    Float,
    Int,
    InvalidMessage,
    Message,
    Mode,
    Reason,
    State,
    Str,
    Task,
    Vec,
    decode_any,
    message,
    row_fields,
)
from tests.support.paths import REPO

ROOT = REPO
CLASSES = sorted(MESSAGE_TYPES.values(), key=lambda c: c.TAG)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _state(**over: Any) -> State:
    kw: dict[str, Any] = {
        "seq": 7,
        "t_sim": 0.007,
        "t_wall": 1.7e9,
        "tick": 7,
        "q": np.linspace(-1.0, 1.0, 7),
        "dq": np.full(7, 0.1),
        "tau_measured": [1, 2, 3, 4, 5, 6, -0.0],
        "p_world_tool": (0.5, 0.0, 0.3),
        "quat_world_tool": [1.0, 0.0, 0.0, 0.0],
        "v_world_tool": np.zeros(6),
        "wrench_tool": np.array([0.0, 0.0, -10.0, 0.0, 0.0, 0.0]),
        "contact": True,
        "held": False,
    }
    kw.update(over)
    return State(**kw)


def _var_len(spec: messages.VarVec | messages.StrList) -> int:
    return min(max(spec.lo, 2), spec.hi)


def _example_value(spec: messages.Spec, i: int) -> Any:
    """A valid, unremarkable value of one field; ``i`` (field index) makes fields differ.

    Floats and arrays get non-round values inside the bounds, so a round trip exercises all
    mantissa bits; a new Spec subclass needs a case here (and in ``_field_strategy``).
    """
    if isinstance(spec, Int):
        return min(max(i + 1, spec.ge), spec.le)
    if isinstance(spec, Float):
        if math.isfinite(spec.ge) and math.isfinite(spec.le):
            return spec.ge + (spec.le - spec.ge) * 0.3125
        if math.isfinite(spec.ge):
            return spec.ge + 1.1 * (i + 1)
        if math.isfinite(spec.le):
            return spec.le - 1.1 * (i + 1)
        return -0.7 * (i + 1)
    if isinstance(spec, Bool):
        return i % 2 == 0
    if isinstance(spec, Str):
        return spec.choices[i % len(spec.choices)] if spec.choices else "example"[: spec.max_len]
    if isinstance(spec, Vec):
        return np.linspace(-1.0, 1.0, spec.n) / 3.0 + 0.1 * i
    # Variable-length fields of one message share one length (cross-field checks need it).
    if isinstance(spec, messages.VarVec):
        return np.linspace(-1.0, 1.0, _var_len(spec)) / 3.0 + 0.1 * i
    if isinstance(spec, messages.StrList):
        return tuple(f"item{k}"[: spec.max_len] for k in range(_var_len(spec)))
    raise AssertionError(f"no example value for {spec!r}: add a case to _example_value")


def derived_example(cls: type[Message]) -> Message:
    """An instance of ``cls`` with every field (defaults included) set from its spec."""
    return cls(**{name: _example_value(spec, i) for i, (name, spec) in enumerate(row_fields(cls))})  # type: ignore[call-arg]


# Hand-written where a realistic message reads better; every other class gets derived_example.
_EXPLICIT: dict[type[Message], Message] = {
    State: _state(),
    Command: Command(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=np.arange(7.0)),
    Mode: Mode(seq=3, t_sim=1.5, t_wall=1.7e9, mode="adaptive", effective_tick=1500, cause="x"),
    EpisodeEvent: EpisodeEvent(
        seq=1,
        t_sim=12.0,
        t_wall=1.7e9,
        event="disturbance_start",
        tick=12000,
        scenario="slope-sine",
        detail="collision",
        index=0,
    ),
    Task: Task(
        seq=0,
        t_sim=0.0,
        t_wall=1.7e9,
        episode="slope-sine",
        pattern="figure8",
        size_m=0.12,
        period_s=4.0,
        force_n=10.0,
        force_amplitude_n=2.5,
        settle_s=1.0,
        anchor_world=(0.5, 0.0, 0.2),
        quat_world_task=(0.9961946980917455, 0.0, 0.08715574274765817, 0.0),  # 10° about y
    ),
}
EXAMPLES: dict[type[Message], Message] = {
    c: _EXPLICIT.get(c) or derived_example(c) for c in CLASSES
}


def test_every_registered_class_has_an_example() -> None:
    assert set(EXAMPLES) == set(CLASSES)
    assert {"state", "command", "mode", "episode", "task", "telemetry"} <= {c.TAG for c in CLASSES}


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_derived_example_round_trips(cls: type[Message]) -> None:
    # Also for classes with an explicit example: the derivation must cover every spec in use.
    msg = derived_example(cls)
    back = cls.decode(msg.encode())
    _assert_bit_identical(msg, back)
    assert decode_any(msg.encode()) == msg


# --------------------------------------------------------------------------- strategies


def _field_strategy(spec: messages.Spec) -> st.SearchStrategy[Any]:
    """Valid values of one field, derived from its spec (so new classes are covered too)."""
    if isinstance(spec, Int):
        return st.integers(spec.ge, spec.le)
    if isinstance(spec, Float):
        return st.floats(spec.ge, spec.le, allow_nan=False, allow_infinity=False)
    if isinstance(spec, Bool):
        return st.booleans()
    if isinstance(spec, Str):
        if spec.choices is not None:
            return st.sampled_from(spec.choices)
        return st.text(max_size=spec.max_len)
    if isinstance(spec, Vec):
        finite = st.floats(allow_nan=False, allow_infinity=False)
        return st.lists(finite, min_size=spec.n, max_size=spec.n).map(np.array)
    if isinstance(spec, messages.VarVec):
        finite = st.floats(allow_nan=False, allow_infinity=False)
        n = _var_len(spec)
        return st.lists(finite, min_size=n, max_size=n).map(np.array)
    if isinstance(spec, messages.StrList):
        n = _var_len(spec)
        return st.lists(st.text(max_size=spec.max_len), min_size=n, max_size=n).map(tuple)
    raise AssertionError(f"no strategy for {spec!r}")


def messages_of(cls: type[Message]) -> st.SearchStrategy[Message]:
    return st.builds(cls, **{name: _field_strategy(spec) for name, spec in row_fields(cls)})  # type: ignore[call-arg]


_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(1 << 63), (1 << 64) - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=80)
)
msgpack_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=12,
)


def _wire_map(msg: Message) -> dict[str, Any]:
    return msgpack.unpackb(msg.encode(), raw=False)


def _pack(d: Any) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _rejected(decoder: Any, data: Any) -> InvalidMessage:
    with pytest.raises(InvalidMessage) as info:
        decoder(data)
    assert isinstance(info.value, MessageError)
    assert isinstance(info.value.reason, Reason)
    return info.value


def _only_message_error(decoder: Any, data: Any) -> None:
    try:
        decoder(data)
    except MessageError:
        pass


def _bits(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, float):
        return struct.pack("<d", value)
    return (type(value), value)


def _assert_bit_identical(a: Message, b: Message) -> None:
    assert type(a) is type(b)
    for name in tuple(n for n, _ in row_fields(a)):
        assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_round_trip_example(cls: type[Message]) -> None:
    msg = EXAMPLES[cls]
    data = msg.encode()
    back = cls.decode(data)
    _assert_bit_identical(msg, back)
    assert back == msg
    assert back.encode() == data
    assert decode_any(data) == msg
    assert Message.decode(data) == msg


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(data=st.data())
def test_round_trip_random(cls: type[Message], data: st.DataObject) -> None:
    msg = data.draw(messages_of(cls))
    payload = msg.encode()
    back = cls.decode(payload)
    _assert_bit_identical(msg, back)
    assert back.encode() == payload


def test_payload_layout() -> None:
    m = _wire_map(EXAMPLES[State])
    assert list(m)[:5] == ["v", "type", "seq", "t_sim", "t_wall"]
    assert m["v"] == SCHEMA_VERSION and m["type"] == "state"
    assert m["q"] == np.linspace(-1.0, 1.0, 7).astype("<f8").tobytes()
    assert set(m) == {"v", "type", *tuple(n for n, _ in row_fields(State))}


def test_equality() -> None:
    assert _state() == _state()
    assert _state() != _state(q=np.zeros(7))
    assert _state() != _state(contact=False)
    assert _state() != EXAMPLES[Command]
    with pytest.raises(TypeError):
        hash(_state())


# --------------------------------------------------------------------------- construction


def test_arrays_are_read_only_copies() -> None:
    q = np.zeros(7)
    s = _state(q=q)
    q[0] = 5.0
    assert s.q[0] == 0.0
    assert s.q.dtype == np.dtype("<f8") and not s.q.flags.writeable
    with pytest.raises(ValueError):
        s.q[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.tick = 3  # type: ignore[misc]


def test_decoded_arrays_do_not_alias_the_receive_buffer() -> None:
    buf = bytearray(EXAMPLES[State].encode())
    s = State.decode(buf)
    before = s.q.copy()
    buf[:] = bytes(len(buf))
    assert np.array_equal(s.q, before)
    assert not s.q.flags.writeable


def test_construction_normalises_types() -> None:
    s = _state(tick=np.int64(4), t_sim=1, contact=np.bool_(True), q=np.arange(7))
    assert type(s.tick) is int and s.tick == 4
    assert type(s.t_sim) is float
    assert type(s.contact) is bool
    assert s.q.dtype == np.float64
    assert State.decode(s.encode()) == s


@pytest.mark.parametrize(
    ("over", "reason", "text"),
    [
        ({"q": np.zeros(13)}, Reason.LENGTH, "state.q: expected 1..12 float64 values"),
        ({"q": np.zeros((7, 1))}, Reason.LENGTH, "state.q:"),
        ({"dq": [0.0] * 6 + [math.nan]}, Reason.NON_FINITE, "state.dq: non-finite"),
        ({"tau_measured": np.full(7, np.inf)}, Reason.NON_FINITE, "state.tau_measured"),
        ({"q": ["0"] * 7}, Reason.WRONG_TYPE, "state.q"),
        ({"q": [True] * 7}, Reason.WRONG_TYPE, "state.q"),
        ({"q": np.zeros(7, dtype=bool)}, Reason.WRONG_TYPE, "state.q"),
        ({"q": "0000000"}, Reason.WRONG_TYPE, "state.q"),
        ({"q": [10**400] + [0] * 6}, Reason.WRONG_TYPE, "state.q"),
        ({"tick": -1}, Reason.OUT_OF_RANGE, "state.tick: -1 is outside"),
        ({"tick": True}, Reason.WRONG_TYPE, "state.tick: expected int, got bool"),
        ({"tick": 1.0}, Reason.WRONG_TYPE, "state.tick"),
        ({"seq": 1 << 64}, Reason.OUT_OF_RANGE, "state.seq"),
        ({"t_sim": math.nan}, Reason.NON_FINITE, "state.t_sim: nan is not finite"),
        ({"t_wall": -math.inf}, Reason.NON_FINITE, "state.t_wall"),
        ({"t_sim": -1.0}, Reason.OUT_OF_RANGE, "state.t_sim"),
        ({"t_sim": 10**400}, Reason.OUT_OF_RANGE, "state.t_sim"),
        ({"contact": 1}, Reason.WRONG_TYPE, "state.contact: expected bool, got int"),
    ],
)
def test_construction_rejects(over: dict[str, Any], reason: Reason, text: str) -> None:
    with pytest.raises(InvalidMessage) as info:
        _state(**over)
    assert info.value.reason is reason
    assert str(info.value).startswith(text), str(info.value)


def test_construction_rejects_other_messages() -> None:
    with pytest.raises(InvalidMessage, match=r"mode.mode: 'stiff' is not one of 'normal'"):
        Mode(seq=0, t_sim=0.0, t_wall=0.0, mode="stiff", effective_tick=0)
    with pytest.raises(InvalidMessage, match=r"mode.cause: 201 characters, at most 200"):
        Mode(seq=0, t_sim=0.0, t_wall=0.0, mode="normal", effective_tick=0, cause="x" * 201)
    with pytest.raises(InvalidMessage, match=r"command.tau: non-finite"):
        Command(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=[0.0] * 6 + [math.nan])
    with pytest.raises(InvalidMessage, match=r"episode.index: -2 is outside"):
        EpisodeEvent(seq=0, t_sim=0.0, t_wall=0.0, event="end", tick=0, scenario="s", index=-2)
    with pytest.raises(InvalidMessage, match=r"episode.event: 'stop' is not one of"):
        EpisodeEvent(seq=0, t_sim=0.0, t_wall=0.0, event="stop", tick=0, scenario="s")


def test_replace_validates() -> None:
    s = _state()
    assert dataclasses.replace(s, tick=8).tick == 8
    with pytest.raises(InvalidMessage):
        dataclasses.replace(s, q=np.zeros(13))  # more joints than a joint vector carries
    with pytest.raises(InvalidMessage):
        dataclasses.replace(s, p_world_tool=np.zeros(2))


# --------------------------------------------------------------------------- decode: specific


def test_decode_error_texts() -> None:
    m = _wire_map(EXAMPLES[State])
    e = _rejected(State.decode, _pack({**m, "p_world_tool": m["p_world_tool"][:16]}))
    assert str(e) == "state.p_world_tool: expected 3 float64 values (24 bytes), got 16 bytes"
    assert e.reason is Reason.LENGTH
    e = _rejected(State.decode, _pack({**m, "q": m["q"][:44]}))  # 5.5 joints
    assert str(e) == "state.q: 44 bytes is not a whole float64 count" and e.reason is Reason.LENGTH
    e = _rejected(State.decode, _pack({**m, "v": 2}))
    assert str(e) == "state: schema version 2, this build speaks 1"
    assert e.reason is Reason.VERSION
    e = _rejected(State.decode, EXAMPLES[Command].encode())
    assert e.reason is Reason.TYPE_TAG and "command" in str(e)
    e = _rejected(State.decode, _pack({**m, "q": list(np.zeros(7).tolist())}))
    assert e.reason is Reason.WRONG_TYPE and str(e).startswith("state.q:")
    e = _rejected(State.decode, _pack({k: v for k, v in m.items() if k != "held"}))
    assert e.reason is Reason.MISSING_FIELD and "held" in str(e)
    e = _rejected(State.decode, _pack({**m, "extra": 1}))
    assert e.reason is Reason.UNKNOWN_FIELD and "'extra'" in str(e)
    e = _rejected(State.decode, _pack({**m, "tick": True}))
    assert e.reason is Reason.WRONG_TYPE and str(e) == "state.tick: expected int, got bool"
    e = _rejected(State.decode, _pack({**m, "tick": -3}))
    assert e.reason is Reason.OUT_OF_RANGE
    e = _rejected(State.decode, _pack({**m, "v": True}))
    assert e.reason is Reason.VERSION
    e = _rejected(State.decode, _pack({**m, "v": 1.0}))
    assert e.reason is Reason.VERSION


def test_decode_accepts_int_for_float() -> None:
    m = _wire_map(EXAMPLES[State])
    s = State.decode(_pack({**m, "t_sim": 7}))
    assert type(s.t_sim) is float and s.t_sim == 7.0
    s = State.decode(_pack({**m, "t_sim": 1 << 53}))  # the largest run of exact ints ends here
    assert s.t_sim == float(1 << 53)
    s = State.decode(_pack({**m, "t_sim": (1 << 64) - 2048}))  # big, but a float64 exactly
    assert int(s.t_sim) == (1 << 64) - 2048


@pytest.mark.parametrize("value", [(1 << 53) + 1, (1 << 64) - 1, np.uint64((1 << 64) - 1)])
def test_int_that_float64_would_round_is_rejected(value: Any) -> None:
    # Found by test_field_retyped: 2**53 + 1 was accepted into t_sim and became 2**53.
    text = f"integer {int(value)} is not exactly representable as a float64"
    m = _wire_map(EXAMPLES[State])
    e = _rejected(State.decode, _pack({**m, "t_sim": int(value)}))
    assert e.reason is Reason.OUT_OF_RANGE and str(e).startswith(f"state.t_sim: {text}")
    with pytest.raises(InvalidMessage, match=rf"^state\.t_wall: {text}") as info:
        _state(t_wall=value)
    assert info.value.reason is Reason.OUT_OF_RANGE
    for tau in ([0, value, 0, 0, 0, 0, 0], np.array([0, value, 0, 0, 0, 0, 0], dtype=np.uint64)):
        with pytest.raises(InvalidMessage, match=rf"^command\.tau: element 1: {text}"):
            Command(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=tau)


# A header announcing more data than the payload holds: msgpack checks the limit or the length.
_HOSTILE_LENGTH = (Reason.MALFORMED, Reason.TRUNCATED)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        ("a str", Reason.NOT_BYTES),
        (None, Reason.NOT_BYTES),
        (12, Reason.NOT_BYTES),
        (b"", Reason.TRUNCATED),
        (b"\x81\xa1", Reason.TRUNCATED),
        (b"\x80\x00", Reason.TRAILING),
        (b"\xc1", Reason.MALFORMED),
        (b"\x81\xa1v\xa2\xff\xfe", Reason.MALFORMED),  # invalid UTF-8
        (b"\x81\x91\x00\x00", Reason.MALFORMED),  # list as map key
        (b"\xd6\xff\x00\x00\x00\x00", Reason.MALFORMED),  # msgpack timestamp ext
        (b"\xdd\xff\xff\xff\xff", _HOSTILE_LENGTH),  # array of 4 G elements, no data
        (b"\xdf\xff\xff\xff\xff", _HOSTILE_LENGTH),  # map of 4 G pairs, no data
        (b"\xc6\xff\xff\xff\xff", _HOSTILE_LENGTH),  # bin of 4 GB, no data
        (b"\x91" * 100_000, Reason.MALFORMED),  # nesting deeper than msgpack's stack
        (bytes(messages.MAX_PAYLOAD_BYTES + 1), Reason.TOO_LARGE),
        (b"\x90", Reason.NOT_MAP),
        (b"\xa1x", Reason.NOT_MAP),
        (b"\x80", Reason.MISSING_FIELD),
    ],
)
@pytest.mark.parametrize("decoder", [*CLASSES, Message], ids=lambda c: c.TAG or "any")
def test_decode_rejects_bad_payloads(
    decoder: type[Message], data: Any, reason: Reason | tuple[Reason, ...]
) -> None:
    allowed = reason if isinstance(reason, tuple) else (reason,)
    assert _rejected(decoder.decode, data).reason in allowed


def test_decode_any_dispatch_and_unknown_type() -> None:
    for cls, msg in EXAMPLES.items():
        back = decode_any(msg.encode())
        assert type(back) is cls and back == msg
    e = _rejected(decode_any, _pack({"v": 1, "type": "no_such_type", "seq": 0}))
    assert e.reason is Reason.TYPE_TAG and "unknown type 'no_such_type'" in str(e)
    assert "state" in str(e)
    e = _rejected(decode_any, _pack({"v": 2, "type": "nope"}))
    assert e.reason is Reason.VERSION
    e = _rejected(decode_any, _pack({"v": 1}))
    assert e.reason is Reason.MISSING_FIELD
    e = _rejected(decode_any, _pack({"v": 1, "type": ["state"]}))
    assert e.reason is Reason.TYPE_TAG


# --------------------------------------------------------------------------- decode: property


@pytest.mark.parametrize("decoder", [*CLASSES, Message], ids=lambda c: c.TAG or "any")
@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=600))
def test_random_bytes(decoder: type[Message], data: bytes) -> None:
    _only_message_error(decoder.decode, data)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_every_truncation_is_rejected(cls: type[Message]) -> None:
    data = EXAMPLES[cls].encode()
    for n in range(len(data)):
        for decoder in (cls.decode, decode_any):
            e = _rejected(decoder, data[:n])
            assert e.reason in (Reason.TRUNCATED, Reason.MALFORMED), (n, e)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_trailing_garbage_is_rejected(cls: type[Message]) -> None:
    data = EXAMPLES[cls].encode()
    for tail in (b"\x00", b"\xc0", data):
        assert _rejected(cls.decode, data + tail).reason is Reason.TRAILING


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_each_field_removed_or_non_finite(cls: type[Message]) -> None:
    m = _wire_map(EXAMPLES[cls])
    for key in m:
        e = _rejected(cls.decode, _pack({k: v for k, v in m.items() if k != key}))
        assert e.reason is Reason.MISSING_FIELD and key in str(e)
    for name, spec in row_fields(cls):
        for bad in (math.nan, math.inf, -math.inf):
            if isinstance(spec, Float):
                wire: Any = bad
            elif isinstance(spec, Vec):
                a = np.zeros(spec.n)
                a[spec.n // 2] = bad
                wire = a.tobytes()
            else:
                continue
            e = _rejected(cls.decode, _pack({**m, name: wire}))
            assert e.reason is Reason.NON_FINITE, (name, e)
            assert str(e).startswith(f"{cls.TAG}.{name}: ")


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(data=st.data())
def test_field_retyped(cls: type[Message], data: st.DataObject) -> None:
    m = _wire_map(EXAMPLES[cls])
    key = data.draw(st.sampled_from(sorted(m)))
    value = data.draw(msgpack_values)
    payload = _pack({**m, key: value})
    try:
        back = cls.decode(payload)
    except MessageError as e:
        assert isinstance(e, InvalidMessage)
        if key not in ("v", "type"):
            assert str(e).startswith(f"{cls.TAG}.{key}: "), str(e)
        return
    # Accepted: the value was valid for the field, and the message holds what was sent.
    assert key not in ("v", "type") or value == m[key]
    got = getattr(back, key) if key not in ("v", "type") else value
    if isinstance(got, np.ndarray):
        assert got.tobytes() == value
    else:
        assert got == value and isinstance(got, bool) == isinstance(value, bool)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(version=msgpack_values.filter(lambda v: not (type(v) is int and v == SCHEMA_VERSION)))
def test_wrong_version(cls: type[Message], version: Any) -> None:
    m = _wire_map(EXAMPLES[cls])
    payload = _pack({**m, "v": version})
    assert _rejected(cls.decode, payload).reason is Reason.VERSION
    assert _rejected(decode_any, payload).reason is Reason.VERSION


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(tag=msgpack_values.filter(lambda t: not (type(t) is str and t in MESSAGE_TYPES)))
def test_wrong_type_tag(cls: type[Message], tag: Any) -> None:
    payload = _pack({**_wire_map(EXAMPLES[cls]), "type": tag})
    assert _rejected(cls.decode, payload).reason is Reason.TYPE_TAG
    assert _rejected(decode_any, payload).reason is Reason.TYPE_TAG
    for other in CLASSES:
        if other is not cls:
            assert _rejected(other.decode, EXAMPLES[cls].encode()).reason is Reason.TYPE_TAG


_KEYS = sorted({"v", "type", *(n for c in CLASSES for n in tuple(n for n, _ in row_fields(c)))})


@settings(max_examples=300, deadline=None)
@given(m=st.dictionaries(st.sampled_from(_KEYS) | st.text(max_size=6), msgpack_values, max_size=16))
def test_random_maps(m: dict[str, Any]) -> None:
    payload = _pack(m)
    for decoder in (*CLASSES, Message):
        _only_message_error(decoder.decode, payload)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(data=st.data())
def test_valid_maps_with_random_overrides(cls: type[Message], data: st.DataObject) -> None:
    m = _wire_map(EXAMPLES[cls])
    over = data.draw(st.dictionaries(st.sampled_from(sorted(m)), msgpack_values, max_size=4))
    drop = data.draw(st.sets(st.sampled_from(sorted(m)), max_size=2))
    mutated = {k: v for k, v in {**m, **over}.items() if k not in drop}
    for decoder in (cls.decode, decode_any):
        _only_message_error(decoder, _pack(mutated))


# --------------------------------------------------------------------------- stats, registry


def test_decode_stats() -> None:
    stats = DecodeStats()
    good = EXAMPLES[State].encode()
    assert stats.decode(State, good) == EXAMPLES[State]
    assert stats.decode(State, good[:-3]) is None
    assert stats.decode(State, EXAMPLES[Mode].encode()) is None
    assert stats.decode(State, good[:-3]) is None
    assert stats.ok == 1 and stats.total_rejected == 3
    assert stats.rejected == {Reason.TRUNCATED: 2, Reason.TYPE_TAG: 1}
    assert stats.last_error.startswith("state: truncated msgpack")
    assert stats.as_dict()["rejected"] == {"truncated": 2, "type_tag": 1}


@pytest.fixture
def scratch_registry():
    before = dict(messages._REGISTRY)
    yield
    messages._REGISTRY.clear()
    messages._REGISTRY.update(before)


def test_declaring_a_new_message(scratch_registry: None) -> None:
    @message("test_score")
    class Score(Message):
        tick: messages.Tick
        log_likelihood: float
        per_model: Annotated[np.ndarray, Vec(3)]
        model: Annotated[str, Str(max_len=20)] = "gru"

    assert MESSAGE_TYPES["test_score"] is Score
    msg = Score(seq=0, t_sim=0.0, t_wall=0.0, tick=1, log_likelihood=-2.5, per_model=[1, 2, 3])
    assert decode_any(msg.encode()) == msg
    with pytest.raises(InvalidMessage, match=r"test_score\.per_model: "):
        Score(seq=0, t_sim=0.0, t_wall=0.0, tick=1, log_likelihood=0.0, per_model=[1, 2])
    with pytest.raises(TypeError, match="already used"):

        @message("test_score")
        class Again(Message):
            x: int

    with pytest.raises(TypeError, match="no wire rule"):

        @message("test_bad")
        class Bad(Message):
            a: np.ndarray

    with pytest.raises(TypeError, match="reserved"):

        @message("test_reserved")
        class Reserved(Message):
            type: str

    with pytest.raises(TypeError, match="not a registered message"):
        Message(seq=0, t_sim=0.0, t_wall=0.0)


def test_protocol_doc_lists_every_message_and_field() -> None:
    doc = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    header = {"seq", "t_sim", "t_wall"}  # documented once, in the header table
    for cls in CLASSES:
        heading = f"### `{cls.__name__}` — type `{cls.TAG}`"
        assert heading in doc, heading
        # The class's own section, up to the next heading: a field named elsewhere does not count.
        section = doc.split(heading, 1)[1].split("\n#", 1)[0]
        for name in tuple(n for n, _ in row_fields(cls)):
            if name not in header:
                assert f"\n| `{name}` |" in section, (cls.TAG, name)
        assert f"| `{cls.__name__}` | yes |" in doc, f"{cls.TAG}: key table row not marked built"


def test_score_lengths_must_agree() -> None:
    good = EXAMPLES[messages.Score]
    m = _wire_map(good)
    m["per_model"] = np.zeros(3).tobytes()
    e = _rejected(messages.Score.decode, _pack(m))
    assert e.reason is Reason.LENGTH and "3 per-model" in str(e)


def test_var_vec_rejects_partial_float_and_too_many() -> None:
    m = _wire_map(EXAMPLES[messages.Score])
    m["weights"] = b"\x00" * 12
    assert _rejected(messages.Score.decode, _pack(m)).reason is Reason.LENGTH
    m["weights"] = np.zeros(17).tobytes()
    e = _rejected(messages.Score.decode, _pack(m))
    assert e.reason is Reason.LENGTH and "score.weights" in str(e)
    m["weights"] = np.array([0.5, np.nan]).tobytes()
    assert _rejected(messages.Score.decode, _pack(m)).reason is Reason.NON_FINITE


def test_str_list_rejects_non_strings() -> None:
    m = _wire_map(EXAMPLES[messages.Score])
    m["models"] = ["a@v1", 3]
    e = _rejected(messages.Score.decode, _pack(m))
    assert e.reason is Reason.WRONG_TYPE and "element 1" in str(e)
