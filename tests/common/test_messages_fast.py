"""The compiled paths of common/messages.py against the spec-by-spec ones they stand for.

- ``Message.encode_trusted(**fields)`` gives exactly the bytes of ``cls(**fields).encode()``
  for valid fields (the controller's command and telemetry, built from its own numbers);
- the fast decode accepts, builds and rejects exactly as the spec-by-spec decode: every
  payload below is decoded both ways and must give the same message to the bit, or the same
  rejection (reason and text). tests/common/test_messages.py's strict cases run through the fast
  path too, as it is the decode.
"""

from __future__ import annotations

import contextlib
import struct
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import messages
from common.messages import (
    MESSAGE_TYPES,
    Command,
    InvalidMessage,
    Message,
    Reason,
    Row,
    State,
    Telemetry,
    decode_any,
    decode_row,
    decode_values,
    row_fields,
    row_of,
)

CLASSES = sorted(MESSAGE_TYPES.values(), key=lambda c: c.TAG)
FAST = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _length(spec) -> int:
    return max(spec.lo, min(spec.hi, 3))


def field_values(spec: messages.Spec, raw: bool) -> st.SearchStrategy[Any]:
    """Valid values of one field; ``raw`` also draws the other types the constructor takes
    (ints for floats, numpy scalars, lists and tuples for arrays)."""
    finite = st.floats(allow_nan=False, allow_infinity=False)
    if isinstance(spec, messages.Int):
        ints = st.integers(spec.ge, spec.le)
        return ints | ints.map(np.int64) if raw else ints
    if isinstance(spec, messages.Float):
        floats = st.floats(spec.ge, spec.le, allow_nan=False, allow_infinity=False)
        if not raw:
            return floats
        small = st.integers(
            max(int(max(spec.ge, -1e6)), -(10**6)), min(int(min(spec.le, 1e6)), 10**6)
        )
        return floats | floats.map(np.float64) | small.filter(lambda i: spec.ge <= i <= spec.le)
    if isinstance(spec, messages.Bool):
        return st.booleans() | st.booleans().map(np.bool_) if raw else st.booleans()
    if isinstance(spec, messages.Str):
        if spec.choices is not None:
            return st.sampled_from(spec.choices)
        return st.text(max_size=min(spec.max_len, 30))
    if isinstance(spec, messages.Vec | messages.VarVec):
        n = spec.n if isinstance(spec, messages.Vec) else _length(spec)
        lists = st.lists(finite, min_size=n, max_size=n)
        if not raw:
            return lists.map(np.array)
        single = st.floats(width=32, allow_nan=False, allow_infinity=False)
        float32 = st.lists(single, min_size=n, max_size=n).map(lambda v: np.array(v, np.float32))
        return lists.map(np.array) | lists | lists.map(tuple) | float32
    if isinstance(spec, messages.StrList):
        n = _length(spec)
        return st.lists(st.text(max_size=10), min_size=n, max_size=n).map(tuple)
    raise AssertionError(f"no strategy for {spec!r}")


def fields_of(cls: type[Message], raw: bool) -> st.SearchStrategy[dict[str, Any]]:
    strategies = {name: field_values(spec, raw) for name, spec in row_fields(cls)}
    if cls is messages.Score:  # models, weights and per-model scores of one length
        strategies["references"] = st.just(())
    return st.fixed_dictionaries(strategies)


def consistent(cls: type[Message], fields: dict[str, Any]) -> dict[str, Any]:
    if cls is messages.Score:
        n = len(fields["models"])
        for name in ("weights", "per_model"):
            fields[name] = np.resize(np.asarray(fields[name], dtype=float), n)
    return fields


# --------------------------------------------------------------------------- trusted encode


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(data=st.data())
def test_trusted_encode_is_encode_to_the_byte(cls: type[Message], data: st.DataObject) -> None:
    fields = consistent(cls, data.draw(fields_of(cls, raw=True)))
    assert cls.encode_trusted(**fields) == cls(**fields).encode()


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_trusted_encode_takes_the_class_defaults(cls: type[Message]) -> None:
    import dataclasses

    required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
    with pytest.raises(TypeError):
        cls.encode_trusted()
    if not required:
        assert cls.encode_trusted() == cls().encode()


def test_trusted_encode_of_the_controller_s_command_and_telemetry() -> None:
    rng = np.random.default_rng(27)
    tau = rng.standard_normal(7)
    cmd = dict(seq=3, t_sim=0.003, t_wall=1.7e9, tick=3, tau=tau)
    assert Command.encode_trusted(**cmd) == Command(**cmd).encode()
    tel = dict(
        seq=3,
        t_sim=0.003,
        t_wall=1.7e9,
        tick=3,
        mode="recovery",
        phase=0.25,
        f_target_n=np.float64(10.0),  # as np.sin gave it
        f_measured_n=9.5,
        n_target_world=[0.0, 0.0, 1.0],
        v_tool=rng.standard_normal(6),
        wrench_tool=np.frombuffer(rng.standard_normal(6).tobytes()),  # a decoded, read-only one
        p_ref_world=rng.standard_normal(3),
        p_path_world=rng.standard_normal(3),
        pose_error=rng.standard_normal(6)[::1],
        stiffness_scale=1,
        k_trans_n_per_m=2000.0,
        kp_force=0.03,
        friction_mu=0.4,
        tau_computed=rng.standard_normal(14)[::2],  # not contiguous
        tau_applied=tau,
        compute_us=81.5,
        q=rng.standard_normal(7),
        dq=rng.standard_normal(7),
        tau_measured=tau,
    )
    assert Telemetry.encode_trusted(**tel) == Telemetry(**tel).encode()


def test_trusted_encode_checks_the_array_lengths_only() -> None:
    with pytest.raises(InvalidMessage, match=r"command.tau: expected 1..12 float64 values, got 13"):
        Command.encode_trusted(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=np.zeros(13))
    with pytest.raises(InvalidMessage) as info:
        Command.encode_trusted(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=[])
    assert info.value.reason is Reason.LENGTH
    six = Command.encode_trusted(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=np.zeros(6))
    assert Command.decode(six).tau.shape == (6,)  # an arm of six joints
    # No other validation: a non-finite torque goes out as given (the controller replaces it
    # before; a receiver's decode rejects it).
    bad = Command.encode_trusted(seq=0, t_sim=0.0, t_wall=0.0, tick=0, tau=np.full(7, np.nan))
    with pytest.raises(InvalidMessage) as info:
        Command.decode(bad)
    assert info.value.reason is Reason.NON_FINITE


def test_a_field_named_like_a_helper_does_not_hide_it() -> None:
    # EpisodeEvent has a field "index": the generated function's own names start with _t_.
    fields = dict(seq=1, t_sim=0.5, t_wall=2.0, event="start", tick=500, scenario="flat")
    for index in (-1, 0, 7, np.int32(3)):
        event = messages.EpisodeEvent(**fields, index=index)
        assert messages.EpisodeEvent.encode_trusted(**fields, index=index) == event.encode()


# --------------------------------------------------------------------------- fast decode


@contextlib.contextmanager
def spec_by_spec():
    """Every class decodes without its compiled fast path."""
    saved = {cls: cls._codec.fast_decode for cls in CLASSES}
    for cls in CLASSES:
        cls._codec.fast_decode = None
    try:
        yield
    finally:
        for cls, fast in saved.items():
            cls._codec.fast_decode = fast


def _bits(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes(), value.flags.writeable)
    if isinstance(value, float):
        return (float, struct.pack("<d", value))
    return (type(value), value)


def outcome(decoder, payload: Any) -> Any:
    """What decoding gives: the message's fields to the bit, or the rejection."""
    try:
        msg = decoder(payload)
    except InvalidMessage as e:
        return ("rejected", e.reason, str(e))
    return (type(msg), tuple(_bits(getattr(msg, n)) for n in tuple(n for n, _ in row_fields(msg))))


def row_outcome(decoder, payload: Any) -> Any:
    """What decoding into a row gives: the class and its values to the bit, or the rejection."""
    try:
        row = decoder(payload)
    except InvalidMessage as e:
        return ("rejected", e.reason, str(e))
    return (row.cls, tuple(_bits(v) for v in row.values))


ALL_TAGS = frozenset(MESSAGE_TYPES)


def assert_same_both_ways(payload: Any, classes=CLASSES) -> None:
    decoders = [cls.decode for cls in classes] + [decode_any]
    fast = [outcome(d, payload) for d in decoders]
    fast_row = row_outcome(lambda p: decode_row(p, ALL_TAGS), payload)
    # decode_values of each class: what its decode gives, as row values, or its rejection.
    fast_values = [
        row_outcome(lambda p, c=c: Row(c, decode_values(c, p)), payload) for c in classes
    ]
    with spec_by_spec():
        slow = [outcome(d, payload) for d in decoders]
        slow_row = row_outcome(lambda p: row_of(decode_any(p)), payload)
        slow_values = [row_outcome(lambda p, c=c: row_of(c.decode(p)), payload) for c in classes]
    assert fast == slow
    assert fast_row == slow_row  # decode_row: the same values, or the same rejection
    assert fast_values == slow_values


def example(cls: type[Message]) -> Message:
    """One valid message of moderate values (drawn examples may hold 1e308s, whose sum
    overflows: test_finite_values_whose_sum_overflows_are_accepted)."""
    rng = np.random.default_rng(len(cls.TAG))
    fields: dict[str, Any] = {}
    for name, spec in row_fields(cls):
        if isinstance(spec, messages.Int):
            fields[name] = min(max(5, spec.ge), spec.le)
        elif isinstance(spec, messages.Float):
            fields[name] = min(max(0.5, spec.ge), spec.le)
        elif isinstance(spec, messages.Bool):
            fields[name] = True
        elif isinstance(spec, messages.Str):
            fields[name] = "x" if spec.choices is None else spec.choices[-1]
        elif isinstance(spec, messages.Vec):
            fields[name] = rng.standard_normal(spec.n)
        elif isinstance(spec, messages.VarVec):
            fields[name] = rng.standard_normal(_length(spec))
        else:
            fields[name] = ("a", "b", "c")[: _length(spec)]
    return cls(**consistent(cls, fields))


EXAMPLES = {cls: example(cls) for cls in CLASSES}


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
def test_the_fast_path_decodes_the_common_case(cls: type[Message]) -> None:
    msg = EXAMPLES[cls]
    m = msgpack.unpackb(msg.encode(), raw=False)
    fast = cls._codec.fast_decode(m)
    assert fast is not None and fast == msg
    for name in tuple(n for n, _ in row_fields(cls)):
        value = getattr(fast, name)
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable and value.dtype == np.float64
    assert_same_both_ways(msg.encode())


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@FAST
@given(data=st.data())
def test_random_valid_messages_decode_alike(cls: type[Message], data: st.DataObject) -> None:
    msg = cls(**consistent(cls, data.draw(fields_of(cls, raw=False))))
    assert_same_both_ways(msg.encode(), (cls,))


_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(1 << 63), (1 << 64) - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=80)
    | st.sampled_from([b"\x00" * 24, b"\x00" * 56, struct.pack("<7d", *[np.nan] * 7)])
)
wire_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=8,
)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TAG)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_altered_payloads_are_rejected_or_accepted_alike(
    cls: type[Message], data: st.DataObject
) -> None:
    m = msgpack.unpackb(EXAMPLES[cls].encode(), raw=False)
    keys = sorted(m)
    over = data.draw(st.dictionaries(st.sampled_from(keys), wire_values, max_size=3))
    drop = data.draw(st.sets(st.sampled_from(keys), max_size=1))
    extra = data.draw(st.dictionaries(st.text(max_size=4), wire_values, max_size=1))
    mutated = {k: v for k, v in {**m, **over}.items() if k not in drop} | extra
    assert_same_both_ways(msgpack.packb(mutated, use_bin_type=True), (cls,))


@pytest.mark.parametrize(
    "name, value",
    [
        ("q", struct.pack("<7d", 0, 0, 0, np.nan, 0, 0, 0)),
        ("wrench_tool", struct.pack("<6d", 0, 0, np.inf, 0, 0, 0)),
        ("dq", struct.pack("<7d", np.inf, -np.inf, 0, 0, 0, 0, 0)),
        ("q", b"\x00" * 48),
        ("q", [0.0] * 7),
        ("t_sim", float("nan")),
        ("t_sim", float("inf")),
        ("t_sim", -0.001),
        ("t_wall", 3),  # an int for a float: accepted by the slow path
        ("t_wall", 1 << 60),  # an int float64 would round: rejected there
        ("tick", -1),
        ("tick", 1 << 63),
        ("tick", 2.0),
        ("tick", True),
        ("contact", 1),
        ("seq", None),
        ("v", 2),
        ("v", True),
        ("type", "command"),
    ],
)
def test_each_kind_of_bad_state_field_is_judged_alike(name: str, value: Any) -> None:
    m = msgpack.unpackb(EXAMPLES[State].encode(), raw=False)
    m[name] = value
    assert_same_both_ways(msgpack.packb(m, use_bin_type=True), (State,))


def test_finite_values_whose_sum_overflows_are_accepted() -> None:
    # The fast path checks the arrays' finiteness on their sum; 3 × 1e308 overflows it, so it
    # leaves the decision to the spec-by-spec path, which accepts.
    state = EXAMPLES[State]
    big = dataclasses_replace(state, p_world_tool=np.full(3, 1e308))
    m = msgpack.unpackb(big.encode(), raw=False)
    assert State._codec.fast_decode(m) is None
    assert State.decode(big.encode()) == big


def dataclasses_replace(msg: Message, **over: Any) -> Message:
    import dataclasses

    return dataclasses.replace(msg, **over)


def test_a_cross_field_check_runs_on_the_fast_path() -> None:
    score = EXAMPLES[messages.Score]
    m = msgpack.unpackb(score.encode(), raw=False)
    m["weights"] = struct.pack(f"<{len(score.models) + 1}d", *[0.1] * (len(score.models) + 1))
    payload = msgpack.packb(m, use_bin_type=True)
    with pytest.raises(InvalidMessage) as info:
        messages.Score.decode(payload)
    assert info.value.reason is Reason.LENGTH
    assert_same_both_ways(payload, (messages.Score,))


# --------------------------------------------------------------------------- rows


def test_a_row_holds_the_fields_in_order_with_vectors_as_their_bytes() -> None:
    state = EXAMPLES[State]
    row = decode_row(state.encode(), {"state"})
    assert row.cls is State
    for (name, spec), value in zip(row_fields(State), row.values, strict=True):
        if isinstance(spec, messages.Vec | messages.VarVec):  # the joint vectors too
            assert value == getattr(state, name).tobytes()
        else:
            assert value == getattr(state, name)
    assert [n for n, _ in row_fields(State)][:3] == ["seq", "t_sim", "t_wall"]


def test_a_type_not_asked_for_as_a_row_is_decoded_as_its_message() -> None:
    for cls, msg in EXAMPLES.items():
        assert decode_row(msg.encode(), {"state"}) == (row_of(msg) if cls is State else msg)
    with pytest.raises(InvalidMessage):
        decode_row(b"\x00junk", {"state"})


def test_a_score_row_goes_through_its_cross_field_check() -> None:
    score = EXAMPLES[messages.Score]
    m = msgpack.unpackb(score.encode(), raw=False)
    m["weights"] = struct.pack("<1d", 1.0)  # one weight for three models
    with pytest.raises(InvalidMessage) as e:
        decode_row(msgpack.packb(m, use_bin_type=True), {"score"})
    assert e.value.reason is Reason.LENGTH
