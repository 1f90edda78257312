"""The sim's State payload, built from its own numbers without a message object; the commands
it takes, decoded without one in their plain form.

:class:`StateEncoder` gives the bytes ``State(...).encode()`` (and ``State.encode_trusted``)
give for the same fields — a msgpack map in the codec's field order, the smallest integer
encoding, float64 floats, ``bin`` arrays of ``<f8`` — from one float64 array of the robot's
report (:meth:`services.sim.bridge.SimRobot.read_state`): the keys are packed once, each tick
joins them with the integers, the two times and slices of the array's bytes
(``tests/test_sim_bridge.py`` compares the bytes with the codec's).

The sim vouches for the values with one check of what can go wrong in a simulation: a
non-finite number (an unstable step), refused with the codec's :class:`InvalidMessage` as the
State constructor refused it. Everything else (tick and times ≥ 0, array lengths) holds by
construction. The receivers validate what they decode.

:func:`decode_command` reads a Command in the form the codec writes it and returns None for
anything else; the bridge then decodes with ``Command.decode``, whose reasons it counts.
"""

from __future__ import annotations

import functools
import math
import struct
from typing import NamedTuple

import numpy as np

from common.messages import SCHEMA_VERSION, Command, InvalidMessage, Reason, State, VarVec, Vec
from common.robot import N_JOINTS
from services.sim.bridge import state_size, state_slices

_F8_BE = struct.Struct(">Bd").pack  # msgpack's float 64: 0xcb, big-endian


def _str(s: str) -> bytes:
    b = s.encode()
    if len(b) >= 32:
        raise ValueError(f"key {s!r}: longer than a fixstr")
    return bytes([0xA0 | len(b)]) + b


def _int(v: int) -> bytes:
    """msgpack's smallest encoding of a non-negative int (as ``msgpack.Packer``)."""
    if v < 0x80:
        return bytes((v,))
    if v < 0x100:
        return bytes((0xCC, v))
    if v < 0x10000:
        return b"\xcd" + v.to_bytes(2, "big")
    if v < 0x100000000:
        return b"\xce" + v.to_bytes(4, "big")
    return b"\xcf" + v.to_bytes(8, "big")


_TRUE, _FALSE = b"\xc3", b"\xc2"


class StateEncoder:
    """``encode(values, seq, t_sim, t_wall, tick, contact, held)``: the State payload.

    values: float64 (:func:`~services.sim.bridge.state_size` of ``n``,), the arrays q, dq,
        tau_measured, p_world_tool, quat_world_tool, v_world_tool, wrench_tool one after the
        other (:func:`~services.sim.bridge.state_slices`), for an arm of ``n`` joints.
    """

    def __init__(self, n: int = N_JOINTS) -> None:
        slices = self._slices = state_slices(n)
        self._size = state_size(n)
        codec = State._codec
        names = codec.names
        specs = dict(codec.fields)
        expected = (
            "seq",
            "t_sim",
            "t_wall",
            "tick",
            "q",
            "dq",
            "tau_measured",
            "p_world_tool",
            "quat_world_tool",
            "v_world_tool",
            "wrench_tool",
            "contact",
            "held",
        )
        if names != expected:
            raise ValueError(f"State's fields changed: {names}; update services/sim/wire.py")
        vec_names = names[4:11]
        for name, sl in zip(vec_names, slices, strict=True):
            spec, m = specs[name], sl.stop - sl.start
            fits = spec.n == m if type(spec) is Vec else spec.lo <= m <= spec.hi
            if type(spec) not in (Vec, VarVec) or not fits:
                raise ValueError(f"State.{name}: not an array of {m}")
        n = len(names) + 2
        self._head = bytes([0x80 | n]) + _str("v") + bytes((SCHEMA_VERSION,))
        self._head += _str("type") + _str(codec.tag) + _str("seq")
        self._k_t_sim, self._k_t_wall, self._k_tick = _str("t_sim"), _str("t_wall"), _str("tick")
        # Each array's key and bin header, then the byte range of its values.
        self._vec = tuple(
            (_str(name) + bytes((0xC4, 8 * (sl.stop - sl.start))), 8 * sl.start, 8 * sl.stop)
            for name, sl in zip(vec_names, slices, strict=True)
        )
        self._k_contact, self._k_held = _str("contact"), _str("held")

    def encode(
        self,
        values: np.ndarray,
        seq: int,
        t_sim: float,
        t_wall: float,
        tick: int,
        contact: bool,
        held: bool,
    ) -> bytes:
        """The payload (module docstring); :class:`InvalidMessage` if a value is not finite."""
        if values.shape != (self._size,) or values.dtype != np.float64:
            raise ValueError(f"values: expected float64 ({self._size},)")
        if not math.isfinite(sum(values.tolist())) and not np.isfinite(values).all():
            bad = [
                name
                for name, sl in zip(State._codec.names[4:11], self._slices, strict=True)
                if not np.isfinite(values[sl]).all()
            ]
            raise InvalidMessage(
                Reason.NON_FINITE, f"state.{bad[0]}: non-finite value(s) in the sim's state"
            )
        if not (0.0 <= t_sim < math.inf and 0.0 <= t_wall < math.inf) or seq < 0 or tick < 0:
            raise InvalidMessage(Reason.OUT_OF_RANGE, "state: seq, tick, t_sim, t_wall")
        b = values.tobytes()
        parts = [
            self._head,
            _int(seq),
            self._k_t_sim,
            _F8_BE(0xCB, t_sim),
            self._k_t_wall,
            _F8_BE(0xCB, t_wall),
            self._k_tick,
            _int(tick),
        ]
        for key, lo, hi in self._vec:
            parts.append(key)
            parts.append(b[lo:hi])
        parts += [self._k_contact, _TRUE if contact else _FALSE]
        parts += [self._k_held, _TRUE if held else _FALSE]
        return b"".join(parts)


class Taken(NamedTuple):
    """What the bridge uses of a command: its tick, its ``t_wall`` and its torques (a
    read-only float64 (n,) view of the payload's bytes, as ``Command.decode`` gives)."""

    tick: int
    t_wall: float
    tau: np.ndarray


_F8 = np.dtype("<f8")
_BE_F8 = struct.Struct(">d").unpack_from
_UINT = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}


@functools.cache
def _command_layout(n: int) -> tuple[bytes, bytes, bytes, bytes, bytes, int]:
    """The fixed pieces of a Command of ``n`` torques in its plain form."""
    codec = Command._codec
    if codec.names != ("seq", "t_sim", "t_wall", "tick", "tau"):
        raise ValueError(f"Command's fields changed: {codec.names}; update services/sim/wire.py")
    head = bytes([0x80 | (len(codec.names) + 2)]) + _str("v") + bytes((SCHEMA_VERSION,))
    head += _str("type") + _str(codec.tag) + _str("seq")
    t_sim = _str("t_sim") + b"\xcb"
    t_wall = _str("t_wall") + b"\xcb"
    tau = _str("tau") + bytes((0xC4, 8 * n))
    return head, t_sim, t_wall, _str("tick"), tau, n


_C_HEAD, _C_T_SIM, _C_T_WALL, _C_TICK = _command_layout(N_JOINTS)[:4]


def _uint(b: bytes, i: int) -> tuple[int, int]:
    """The msgpack non-negative int at ``b[i]`` below 2**63 and the index after it;
    (-1, 0) for anything else."""
    h = b[i]
    if h < 0x80:
        return h, i + 1
    w = _UINT.get(h)
    if w is None or i + 1 + w > len(b):
        return -1, 0
    v = int.from_bytes(b[i + 1 : i + 1 + w], "big")
    return (v, i + 1 + w) if v < 1 << 63 else (-1, 0)


def decode_command(payload: bytes, n: int = N_JOINTS) -> Taken | None:
    """The command of ``payload`` in its plain form — the map ``Command.encode`` writes: its
    keys in the codec's order, the smallest integer encodings, float64 times that are finite
    and ≥ 0, ``n`` finite torques (the arm's joints), nothing after — or None for anything
    else, which the caller decodes with ``Command.decode`` (that accepts or rejects it with its
    own reason). Accepts a
    subset of what ``Command.decode`` accepts, with the same values
    (``tests/test_sim_bridge.py``)."""
    if type(payload) is not bytes or not payload.startswith(_C_HEAD):
        return None
    try:
        seq, i = _uint(payload, len(_C_HEAD))
        if seq < 0 or payload[i : i + 7] != _C_T_SIM:
            return None
        (t_sim,) = _BE_F8(payload, i + 7)
        i += 15
        if payload[i : i + 8] != _C_T_WALL:
            return None
        (t_wall,) = _BE_F8(payload, i + 8)
        i += 16
        if payload[i : i + 5] != _C_TICK:
            return None
        tick, i = _uint(payload, i + 5)
    except (IndexError, struct.error):  # truncated
        return None
    c_tau = _command_layout(n)[4]
    tail = len(c_tau) + 8 * n
    if tick < 0 or len(payload) - i != tail or payload[i : i + len(c_tau)] != c_tau:
        return None
    if not (0.0 <= t_sim < math.inf and 0.0 <= t_wall < math.inf):
        return None
    tau = np.frombuffer(payload, _F8, n, i + len(c_tau))
    if not math.isfinite(sum(tau.tolist())):
        return None  # a non-finite torque (or finite ones whose sum overflows): the codec says
    return Taken(tick, t_wall, tau)
