"""The controller's 1 kHz messages, compiled: the State it decodes, the Command and Telemetry it
encodes.

``common.messages`` is the codec; these kernels are a fast path beside it for the three messages
of every tick, and never the last word on an input:

- :func:`decode_state_k` walks the msgpack bytes of a State and accepts only the plain case —
  a map of exactly the State's keys, each once, ``v`` the schema version, ``type`` "state",
  integers in range, float64 floats that are finite and in range, ``bin`` arrays of the right
  length whose values are all finite, booleans — writing the values into preallocated arrays.
  Anything else (another encoding of a valid value, a malformed or invalid payload) returns
  non-zero and the caller decodes with ``State.decode``, which accepts or rejects with its own
  reason and text. The fast path accepts a subset of what ``State.decode`` accepts, with the
  same values (``tests/test_wire.py``).
- :func:`encode_command_k` and :func:`encode_telemetry_k` write the bytes that
  ``Command.encode_trusted`` / ``Telemetry.encode_trusted`` give for the same fields (msgpack:
  a map in the codec's field order, the smallest integer encoding, float64 floats, ``bin``
  arrays of ``<f8``), from the controller's own numbers (the tick's output row and the torque
  guard's command).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.messages import MODES, SCHEMA_VERSION, Command, State, Telemetry
from services.controller.force_impedance import O_EX, O_N, O_PATH, O_PREF, O_SCALARS, O_TAU, O_V
from services.controller.jit import kernel
from services.controller.safety import NEEDS_FALLBACK, guard_k, limit_bits


class StateLayout(NamedTuple):
    """Where :func:`decode_state_k` writes a State's floats for an arm of ``n`` joints: the
    offsets of q, dq, wrench_tool (contiguous: the tick's input), tau_measured, p_world_tool,
    quat_world_tool, v_world_tool, t_sim, t_wall, contact, held in the float row, and its size.
    """

    n: int
    Q: int
    DQ: int
    WRENCH: int
    TAU: int
    P: int
    QUAT: int
    V: int
    T_SIM: int
    T_WALL: int
    CONTACT: int
    HELD: int
    SIZE: int


def state_layout(n: int) -> StateLayout:
    """The :class:`StateLayout` of an arm of ``n`` joints."""
    return StateLayout(n, 0, n, 2 * n, 2 * n + 6, 3 * n + 6, 3 * n + 9, 3 * n + 13, 3 * n + 19,
                       3 * n + 20, 3 * n + 21, 3 * n + 22, 3 * n + 23)  # fmt: skip


PANDA_LAYOUT = state_layout(7)
# The default arm's offsets (the Panda's 7 joints), for tests and tools.
SV_Q, SV_DQ, SV_WRENCH = PANDA_LAYOUT.Q, PANDA_LAYOUT.DQ, PANDA_LAYOUT.WRENCH
SV_TAU, SV_P, SV_QUAT, SV_V = PANDA_LAYOUT.TAU, PANDA_LAYOUT.P, PANDA_LAYOUT.QUAT, PANDA_LAYOUT.V
SV_T_SIM, SV_T_WALL = PANDA_LAYOUT.T_SIM, PANDA_LAYOUT.T_WALL
SV_CONTACT, SV_HELD, SV_SIZE = PANDA_LAYOUT.CONTACT, PANDA_LAYOUT.HELD, PANDA_LAYOUT.SIZE
SI_SEQ, SI_TICK = 0, 1
K_VERSION, K_TYPE, K_INT, K_FLOAT, K_VEC, K_BOOL = 0, 1, 2, 3, 4, 5
JOINT_FIELDS = ("q", "dq", "tau_measured")


def _msgpack_str(s: str) -> bytes:
    b = s.encode()
    if len(b) < 32:
        return bytes([0xA0 | len(b)]) + b
    return bytes([0xD9, len(b)]) + b


class StateTables(NamedTuple):
    """The key table of State for :func:`decode_state_k` for an arm of ``layout.n`` joints:
    rows (key offset, key length, kind, slot, n), bounds (ge, le) per row, the key bytes
    (then the type tag) as uint8, and the layout."""

    rows: np.ndarray
    bounds: np.ndarray
    keys: np.ndarray
    layout: StateLayout


def state_tables(n: int) -> StateTables:
    """The :class:`StateTables` of an arm of ``n`` joints."""
    layout = state_layout(n)
    slots = {
        "seq": SI_SEQ,
        "tick": SI_TICK,
        "t_sim": layout.T_SIM,
        "t_wall": layout.T_WALL,
        "q": layout.Q,
        "dq": layout.DQ,
        "tau_measured": layout.TAU,
        "p_world_tool": layout.P,
        "quat_world_tool": layout.QUAT,
        "v_world_tool": layout.V,
        "wrench_tool": layout.WRENCH,
        "contact": layout.CONTACT,
        "held": layout.HELD,
    }
    codec = State._codec
    names = ["v", "type", *codec.names]
    specs = dict(codec.fields)
    key_bytes = b""
    rows, bounds = [], []
    for name in names:
        raw = name.encode()
        off = len(key_bytes)
        key_bytes += raw
        spec = specs.get(name)
        kind = {"v": K_VERSION, "type": K_TYPE}.get(name)
        if kind is None:
            kind = {"Int": K_INT, "Float": K_FLOAT, "Vec": K_VEC, "VarVec": K_VEC, "Bool": K_BOOL}[
                type(spec).__name__
            ]
        lo, hi = -np.inf, np.inf
        if kind in (K_INT, K_FLOAT):
            lo, hi = float(spec.ge), float(spec.le)
        length = (n if name in JOINT_FIELDS else spec.n) if kind == K_VEC else 0
        rows.append([off, len(raw), kind, slots.get(name, 0), length])
        bounds.append([lo, hi])
    tag = codec.tag.encode()
    rows.append([len(key_bytes), len(tag), 0, 0, 0])  # the expected type tag
    key_bytes += tag
    return StateTables(
        np.array(rows, dtype=np.int64),
        np.array(bounds, dtype=np.float64),
        np.frombuffer(key_bytes, dtype=np.uint8).copy(),
        layout,
    )


PANDA_TABLES = state_tables(7)
_INT64_MAX = (1 << 63) - 1


@kernel
def _f8_be(b, i: int, scratch) -> float:
    """The big-endian float64 at b[i:i+8] (msgpack's float 64)."""
    u = scratch[0:8]
    for k in range(8):
        u[k] = b[i + 7 - k]
    return u.view(np.float64)[0]


@kernel
def _uint(b, i: int, n: int) -> int:
    """The big-endian unsigned integer of n bytes at b[i:i+n] (n ≤ 7, or 8 below 2**63)."""
    v = 0
    for k in range(n):
        v = (v << 8) | b[i + k]
    return v


@kernel
def decode_state_k(b, si, sv, scratch, rows, bounds, keys) -> int:
    """Decode the State payload ``b`` (bytes) into ``si`` (seq, tick) and ``sv`` (the floats,
    at the slots of the tables' :class:`StateLayout`) if it is the plain case (module
    docstring) for the arm's joint count; 0 if so, else a non-zero code and the caller decodes
    with ``State.decode``. ``scratch``: uint8, at least 8 × the longest array. ``rows``,
    ``bounds``, ``keys``: the arm's :class:`StateTables`."""
    n_b = len(b)
    n_keys = rows.shape[0] - 1
    if n_b < 1:
        return 1
    h = b[0]
    if 0x80 <= h <= 0x8F:
        count, i = h & 0x0F, 1
    elif h == 0xDE and n_b >= 3:
        count, i = (b[1] << 8) | b[2], 3
    else:
        return 2
    if count != n_keys:
        return 3
    seen = np.zeros(n_keys, np.bool_)
    f8 = scratch.view(np.float64)
    for entry in range(count):
        if i >= n_b:
            return 4
        h = b[i]
        if 0xA0 <= h <= 0xBF:
            klen, i = h & 0x1F, i + 1
        elif h == 0xD9 and i + 1 < n_b:
            klen, i = b[i + 1], i + 2
        else:
            return 5
        if i + klen > n_b:
            return 4
        row = -1
        for rr in range(n_keys):
            r = (rr + entry) % n_keys  # the codec's order first: entry k is usually row k
            if rows[r, 1] != klen:
                continue
            off = rows[r, 0]
            same = True
            for k in range(klen):
                if keys[off + k] != b[i + k]:
                    same = False
                    break
            if same:
                row = r
                break
        if row < 0 or seen[row]:
            return 6
        seen[row] = True
        i += klen
        if i >= n_b:
            return 4
        kind, slot, n = rows[row, 2], rows[row, 3], rows[row, 4]
        h = b[i]
        if kind == K_VERSION or kind == K_INT:
            if h <= 0x7F:
                v, i = h, i + 1
            elif 0xCC <= h <= 0xCF:
                w = 1 << (h - 0xCC)  # 1, 2, 4, 8 bytes
                if i + 1 + w > n_b:
                    return 4
                if h == 0xCF and b[i + 1] >= 0x80:
                    return 7  # beyond int64: the codec decides
                v, i = _uint(b, i + 1, w), i + 1 + w
            else:
                return 7  # negative or not an int: the codec decides
            if kind == K_VERSION:
                if v != SCHEMA_VERSION:
                    return 8
            else:
                if v < bounds[row, 0] or v > bounds[row, 1]:
                    return 9
                si[slot] = v
        elif kind == K_TYPE:
            t = rows[n_keys]
            if h != (0xA0 | t[1]) or i + 1 + t[1] > n_b:
                return 10
            for k in range(t[1]):
                if b[i + 1 + k] != keys[t[0] + k]:
                    return 10
            i += 1 + t[1]
        elif kind == K_FLOAT:
            if h != 0xCB or i + 9 > n_b:
                return 11
            x = _f8_be(b, i + 1, scratch)
            if not np.isfinite(x) or x < bounds[row, 0] or x > bounds[row, 1]:
                return 12
            sv[slot] = x
            i += 9
        elif kind == K_VEC:
            m = 8 * n
            if m < 256:
                if h != 0xC4 or i + 2 > n_b or b[i + 1] != m:
                    return 13
                i += 2
            else:
                if h != 0xC5 or i + 3 > n_b or _uint(b, i + 1, 2) != m:
                    return 13
                i += 3
            if i + m > n_b:
                return 4
            for k in range(m):
                scratch[k] = b[i + k]
            for k in range(n):
                x = f8[k]
                if not np.isfinite(x):
                    return 14
                sv[slot + k] = x
            i += m
        else:  # K_BOOL
            if h == 0xC2:
                sv[slot] = 0.0
            elif h == 0xC3:
                sv[slot] = 1.0
            else:
                return 15
            i += 1
    if i != n_b:
        return 16  # trailing bytes
    return 0


def state_rows(
    state: State, si: np.ndarray, sv: np.ndarray, layout: StateLayout = PANDA_LAYOUT
) -> None:
    """Fill ``si``, ``sv`` from a decoded State of ``layout.n`` joints (after the codec's own
    decode)."""
    L, n = layout, layout.n
    si[SI_SEQ], si[SI_TICK] = state.seq, state.tick
    sv[L.T_SIM], sv[L.T_WALL] = state.t_sim, state.t_wall
    sv[L.Q : L.Q + n] = state.q
    sv[L.DQ : L.DQ + n] = state.dq
    sv[L.TAU : L.TAU + n] = state.tau_measured
    sv[L.P : L.P + 3] = state.p_world_tool
    sv[L.QUAT : L.QUAT + 4] = state.quat_world_tool
    sv[L.V : L.V + 6] = state.v_world_tool
    sv[L.WRENCH : L.WRENCH + 6] = state.wrench_tool
    sv[L.CONTACT], sv[L.HELD] = float(state.contact), float(state.held)


# -- encoding ---------------------------------------------------------------------------------


def _key_table(cls) -> tuple[np.ndarray, bytes]:
    """Offsets (n + 1,) into the packed keys of ``cls``'s map: the map header, then
    ``v``, ``type`` and the fields' keys in the codec's order, each with the value of ``type``
    after its key."""
    codec = cls._codec
    names = ["v", "type", *codec.names]
    n = len(names)
    head = bytes([0x80 | n]) if n <= 15 else bytes([0xDE, n >> 8, n & 0xFF])
    parts = [head + _msgpack_str("v"), _msgpack_str("type") + _msgpack_str(codec.tag)]
    parts += [_msgpack_str(name) for name in codec.names]
    offsets = np.cumsum([0, *map(len, parts)]).astype(np.int64)
    return offsets, b"".join(parts)


COMMAND_OFFSETS, _COMMAND_KEY_BYTES = _key_table(Command)
TELEMETRY_OFFSETS, _TELEMETRY_KEY_BYTES = _key_table(Telemetry)
COMMAND_KEYS = np.frombuffer(_COMMAND_KEY_BYTES, dtype=np.uint8).copy()
TELEMETRY_KEYS = np.frombuffer(_TELEMETRY_KEY_BYTES, dtype=np.uint8).copy()


def _mode_table() -> tuple[dict[str, int], np.ndarray, bytes]:
    packed = [_msgpack_str(m) for m in MODES]
    offsets = np.cumsum([0, *map(len, packed)]).astype(np.int64)
    return {m: i for i, m in enumerate(MODES)}, offsets, b"".join(packed)


MODE_INDEX, MODE_OFFSETS, _MODE_BYTES = _mode_table()
MODE_BYTES = np.frombuffer(_MODE_BYTES, dtype=np.uint8).copy()


@kernel
def _key(out, i: int, keys, offsets, k: int) -> int:
    """Copy packed piece ``k`` of ``keys`` (a key and what comes with it, or a mode's string)
    to out[i:]; the index after it."""
    for j in range(offsets[k], offsets[k + 1]):
        out[i] = keys[j]
        i += 1
    return i


@kernel
def _int(out, i: int, v: int) -> int:
    """msgpack's smallest encoding of 0 ≤ v < 2**63 (as msgpack.Packer)."""
    if v < 0x80:
        out[i] = v
        return i + 1
    if v < 0x100:
        out[i], out[i + 1] = 0xCC, v
        return i + 2
    w, h = 8, 0xCF
    if v < 0x10000:
        w, h = 2, 0xCD
    elif v < 0x100000000:
        w, h = 4, 0xCE
    out[i] = h
    for k in range(w):
        out[i + w - k] = (v >> (8 * k)) & 0xFF
    return i + 1 + w


@kernel
def _float(out, i: int, x: float, scratch) -> int:
    f = scratch[0:8].view(np.float64)
    f[0] = x
    out[i] = 0xCB
    for k in range(8):
        out[i + 1 + k] = scratch[7 - k]
    return i + 9


@kernel
def _vec(out, i: int, a, scratch) -> int:
    """A ``bin`` of the ``<f8`` bytes of ``a`` (fewer than 32 values)."""
    n = a.shape[0]
    out[i], out[i + 1] = 0xC4, 8 * n
    i += 2
    f = out[i : i + 8 * n].view(np.float64)  # x86-64 and arm64 load and store unaligned
    for k in range(n):
        f[k] = a[k]
    return i + 8 * n


@kernel
def encode_command_k(out, keys, offsets, seq, t_sim, t_wall, tick, tau, scratch) -> int:
    """The bytes of ``Command.encode_trusted(seq, t_sim, t_wall, tick, tau)`` into ``out``;
    returns their length."""
    i = _key(out, 0, keys, offsets, 0)
    out[i] = SCHEMA_VERSION
    i = _key(out, i + 1, keys, offsets, 1)
    i = _int(out, _key(out, i, keys, offsets, 2), seq)
    i = _float(out, _key(out, i, keys, offsets, 3), t_sim, scratch)
    i = _float(out, _key(out, i, keys, offsets, 4), t_wall, scratch)
    i = _int(out, _key(out, i, keys, offsets, 5), tick)
    return _vec(out, _key(out, i, keys, offsets, 6), tau, scratch)


@kernel
def encode_telemetry_k(
    out, keys, offsets, modes, mode_offsets, mode, seq, t_sim, t_wall, tick, row, wrench,
    tau_computed, tau_applied, stiffness_scale, kp_force, compute_us, q, dq, taum, limits, scratch
) -> int:  # fmt: skip
    """The bytes of ``Telemetry.encode_trusted`` of one tick into ``out``: ``row`` the tick's
    output row (``force_impedance.O_*``), ``mode`` an index into
    :data:`MODE_INDEX`, ``q``, ``dq``, ``taum`` the state's joint vectors, ``limits`` the
    ``LIMIT_*`` bits; returns their length."""
    i = _key(out, 0, keys, offsets, 0)
    out[i] = SCHEMA_VERSION
    i = _key(out, i + 1, keys, offsets, 1)
    i = _int(out, _key(out, i, keys, offsets, 2), seq)
    i = _float(out, _key(out, i, keys, offsets, 3), t_sim, scratch)
    i = _float(out, _key(out, i, keys, offsets, 4), t_wall, scratch)
    i = _int(out, _key(out, i, keys, offsets, 5), tick)
    i = _key(out, _key(out, i, keys, offsets, 6), modes, mode_offsets, mode)
    i = _float(out, _key(out, i, keys, offsets, 7), row[O_SCALARS], scratch)  # phase
    i = _float(out, _key(out, i, keys, offsets, 8), row[O_SCALARS + 1], scratch)  # f_target_n
    i = _float(out, _key(out, i, keys, offsets, 9), row[O_SCALARS + 2], scratch)  # f_measured_n
    i = _vec(out, _key(out, i, keys, offsets, 10), row[O_N : O_N + 3], scratch)
    i = _vec(out, _key(out, i, keys, offsets, 11), row[O_V : O_V + 6], scratch)
    i = _vec(out, _key(out, i, keys, offsets, 12), wrench, scratch)
    i = _vec(out, _key(out, i, keys, offsets, 13), row[O_PREF : O_PREF + 3], scratch)
    i = _vec(out, _key(out, i, keys, offsets, 14), row[O_PATH : O_PATH + 3], scratch)
    i = _vec(out, _key(out, i, keys, offsets, 15), row[O_EX : O_EX + 6], scratch)
    i = _float(out, _key(out, i, keys, offsets, 16), stiffness_scale, scratch)
    i = _float(out, _key(out, i, keys, offsets, 17), row[O_SCALARS + 3], scratch)  # k_trans_n_per_m
    i = _float(out, _key(out, i, keys, offsets, 18), kp_force, scratch)
    i = _float(out, _key(out, i, keys, offsets, 19), row[O_SCALARS + 4], scratch)  # friction_mu
    i = _vec(out, _key(out, i, keys, offsets, 20), tau_computed, scratch)
    i = _vec(out, _key(out, i, keys, offsets, 21), tau_applied, scratch)
    i = _float(out, _key(out, i, keys, offsets, 22), compute_us, scratch)
    i = _vec(out, _key(out, i, keys, offsets, 23), q, scratch)
    i = _vec(out, _key(out, i, keys, offsets, 24), dq, scratch)
    i = _vec(out, _key(out, i, keys, offsets, 25), taum, scratch)
    return _int(out, _key(out, i, keys, offsets, 26), limits)


@kernel
def answer_k(
    row, limited, bits, tau_max, step, prev, has_prev, applied, offset, sent, buf, scratch, mode,
    seq, t_sim, t_wall, tick, wrench, stiffness_scale, kp_force, compute_us, q, dq, taum,
    with_telemetry
):  # fmt: skip
    """The service's answer to one tick in one call: the torque guard
    (:func:`~services.controller.safety.guard_k`) on ``limited``, the tick's torque
    ``row[O_TAU:O_TAU + 7]`` after the joint limits (``bits`` what they did, ``LIMIT_*``), into
    ``applied`` (n,), then the Command's bytes at ``buf[0:n_c]`` (its torque ``sent`` = ``applied``
    − ``offset``: g(q) for an arm that adds gravity itself, else zeros) and
    (``with_telemetry``) the Telemetry's after them (the key tables are this module's
    constants, compiled in). Returns
    ``(guard code, LIMIT_* bits with the guard's, n_c, n_t)``; with the guard's
    ``NEEDS_FALLBACK`` nothing is encoded (the caller guards with its fallback torque)."""
    tau = row[O_TAU : O_TAU + applied.shape[0]]
    code = guard_k(limited, tau_max, step, prev, has_prev, applied)
    if code == NEEDS_FALLBACK:
        return code, bits, 0, 0
    bits |= limit_bits(code)
    for i in range(applied.shape[0]):
        sent[i] = applied[i] - offset[i]
    n_c = encode_command_k(buf, COMMAND_KEYS, COMMAND_OFFSETS, seq, t_sim, t_wall, tick,
                           sent, scratch)  # fmt: skip
    if not with_telemetry:
        return code, bits, n_c, 0
    computed = tau if code & 2 == 0 else applied  # a non-finite torque is logged as applied
    n_t = encode_telemetry_k(
        buf[n_c:], TELEMETRY_KEYS, TELEMETRY_OFFSETS, MODE_BYTES, MODE_OFFSETS, mode, seq, t_sim,
        t_wall, tick, row, wrench, computed, applied, stiffness_scale, kp_force, compute_us,
        q, dq, taum, bits, scratch,
    )  # fmt: skip
    return code, bits, n_c, n_t
