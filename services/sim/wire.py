"""The sim's State payload, built from its own numbers without a message object.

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
"""

from __future__ import annotations

import math
import struct

import numpy as np

from common.messages import SCHEMA_VERSION, InvalidMessage, Reason, State, Vec
from services.sim.bridge import N_STATE_VALUES, STATE_SLICES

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

    values: float64 (:data:`~services.sim.bridge.N_STATE_VALUES`,), the arrays q, dq,
        tau_measured, p_world_tool, quat_world_tool, v_world_tool, wrench_tool one after the
        other (:data:`~services.sim.bridge.STATE_SLICES`).
    """

    def __init__(self) -> None:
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
        for name, sl in zip(vec_names, STATE_SLICES, strict=True):
            spec = specs[name]
            if type(spec) is not Vec or spec.n != sl.stop - sl.start:
                raise ValueError(f"State.{name}: not a Vec of {sl.stop - sl.start}")
        n = len(names) + 2
        self._head = bytes([0x80 | n]) + _str("v") + bytes((SCHEMA_VERSION,))
        self._head += _str("type") + _str(codec.tag) + _str("seq")
        self._k_t_sim, self._k_t_wall, self._k_tick = _str("t_sim"), _str("t_wall"), _str("tick")
        # Each array's key and bin header, then the byte range of its values.
        self._vec = tuple(
            (_str(name) + bytes((0xC4, 8 * (sl.stop - sl.start))), 8 * sl.start, 8 * sl.stop)
            for name, sl in zip(vec_names, STATE_SLICES, strict=True)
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
        if values.shape != (N_STATE_VALUES,) or values.dtype != np.float64:
            raise ValueError(f"values: expected float64 ({N_STATE_VALUES},)")
        if not math.isfinite(sum(values.tolist())) and not np.isfinite(values).all():
            bad = [
                name
                for name, sl in zip(State._codec.names[4:11], STATE_SLICES, strict=True)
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
