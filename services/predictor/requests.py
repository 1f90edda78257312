"""Wire format of the models queryable (``Keys.models``, ``comply/<robot>/predictor/models``).

A request is the payload of a Zenoh ``get`` on the key; the predictor answers with one reply.
Both are msgpack maps (documented in ``docs/protocol.md``, "Models queryable")::

    request  {"v": 1, "op": "list" | "load" | "unload" | "weights",
              "ref": "name" | "name@vN",          # load, unload
              "weights": [w, ...]}                # weights (required), load (optional)
    reply    {"v": 1, "ok": bool, "error": str, "warning": str,
              "models": [{"ref", "weight", "window", "sample_period_s", "loaded_tick"}, ...],
              "available": {name: [version, ...]},
              "effective_tick": int | None}

Requests are validated strictly: an unknown op or key, a missing or extra field, a wrong type
is refused with ``ok = false`` and an error naming the allowed values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack

from common.errors import ConfigError, MessageError
from services.predictor.config import MAX_MODELS, check_ref

VERSION = 1
OPS = ("list", "load", "unload", "weights")
REQUEST_KEYS = ("v", "op", "ref", "weights")
REPLY_KEYS = ("v", "ok", "error", "warning", "models", "available", "effective_tick")
MODEL_KEYS = ("ref", "weight", "window", "sample_period_s", "loaded_tick")
MAX_REQUEST_BYTES = 64 * 1024
MAX_REPLY_BYTES = 1024 * 1024

# Which keys each op takes besides v and op: required, optional.
_OP_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "list": ((), ()),
    "load": (("ref",), ("weights",)),
    "unload": (("ref",), ()),
    "weights": (("weights",), ()),
}


@dataclass(frozen=True)
class ModelsRequest:
    """One request to the models queryable.

    op: "list", "load", "unload" or "weights".
    ref: the model, ``name`` or ``name@vN`` (load, unload); None otherwise.
    weights: sum-rule weights of the resulting set, in its order (weights; optional for load).
    """

    op: str
    ref: str | None = None
    weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.op not in OPS:
            raise MessageError(f"op {self.op!r} is not one of {', '.join(OPS)}")
        required, optional = _OP_KEYS[self.op]
        given = {k for k in ("ref", "weights") if getattr(self, k) is not None}
        missing = sorted(set(required) - given)
        extra = sorted(given - set(required) - set(optional))
        if missing:
            raise MessageError(f"op {self.op!r} needs {', '.join(missing)}")
        if extra:
            allowed = ", ".join((*required, *optional)) or "nothing besides v and op"
            raise MessageError(f"op {self.op!r} takes no {', '.join(extra)} (allowed: {allowed})")
        if self.ref is not None:
            try:
                check_ref(self.ref)
            except ConfigError as exc:
                raise MessageError(str(exc)) from None
        if self.weights is not None:
            w = self.weights
            if not isinstance(w, tuple | list) or not 1 <= len(w) <= MAX_MODELS:
                raise MessageError(f"weights: expected a list of 1..{MAX_MODELS} numbers")
            for x in w:
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                    raise MessageError(f"weights: {x!r} is not a finite number")
                if x < 0:
                    raise MessageError(f"weights: {x!r} is negative; weights are ≥ 0")
            if sum(w) <= 0:
                raise MessageError("weights: all 0; at least one must be > 0")
            object.__setattr__(self, "weights", tuple(float(x) for x in w))

    def encode(self) -> bytes:
        """The request payload."""
        m: dict[str, Any] = {"v": VERSION, "op": self.op}
        if self.ref is not None:
            m["ref"] = self.ref
        if self.weights is not None:
            m["weights"] = list(self.weights)
        return msgpack.packb(m, use_bin_type=True)


def _unpack_map(payload: bytes, limit: int, what: str) -> dict:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError(f"{what}: expected bytes, got {type(payload).__name__}")
    if len(payload) > limit:
        raise MessageError(f"{what}: {len(payload)} bytes, limit {limit}")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_str_len=limit,
            max_bin_len=0,
            max_array_len=4096,
            max_map_len=4096,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises ValueError subclasses, UnicodeDecodeError, ...
        raise MessageError(f"{what}: invalid msgpack ({exc or type(exc).__name__})") from None
    if type(obj) is not dict:
        raise MessageError(f"{what}: expected a msgpack map, got {type(obj).__name__}")
    if obj.get("v") != VERSION or type(obj.get("v")) is not int:
        raise MessageError(f"{what}: schema version v = {obj.get('v')!r}, this build speaks 1")
    return obj


def parse_request(payload: bytes | None) -> ModelsRequest:
    """The request in a query payload; MessageError naming the problem and the allowed values."""
    if payload is None:
        raise MessageError(
            "request: no payload; send a msgpack map {v: 1, op: " + " | ".join(OPS) + ", ...}"
        )
    m = _unpack_map(payload, MAX_REQUEST_BYTES, "request")
    unknown = sorted(repr(k) for k in m if k not in REQUEST_KEYS)
    if unknown:
        raise MessageError(
            f"request: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(REQUEST_KEYS)}"
        )
    try:  # ModelsRequest checks op, ref and weights
        return ModelsRequest(m.get("op"), m.get("ref"), m.get("weights"))
    except MessageError as exc:
        raise MessageError(f"request: {exc}") from None


def encode_reply(
    ok: bool,
    models: list[dict[str, Any]],
    available: dict[str, list[str]],
    error: str = "",
    warning: str = "",
    effective_tick: int | None = None,
) -> bytes:
    """The reply payload."""
    return msgpack.packb(
        {
            "v": VERSION,
            "ok": ok,
            "error": error,
            "warning": warning,
            "models": models,
            "available": available,
            "effective_tick": effective_tick,
        },
        use_bin_type=True,
    )


def parse_reply(payload: bytes) -> dict[str, Any]:
    """A reply as a plain dict, checked; MessageError if it is not a valid reply."""
    m = _unpack_map(payload, MAX_REPLY_BYTES, "reply")
    if set(m) != set(REPLY_KEYS):
        raise MessageError(f"reply: keys {sorted(m)}, expected {', '.join(REPLY_KEYS)}")
    if type(m["ok"]) is not bool or not isinstance(m["error"], str):
        raise MessageError("reply: ok must be a bool and error a str")
    if not isinstance(m["warning"], str):
        raise MessageError("reply: warning must be a str")
    tick = m["effective_tick"]
    if tick is not None and type(tick) is not int:
        raise MessageError(f"reply: effective_tick must be an int or nil, got {tick!r}")
    if not isinstance(m["models"], list) or not all(
        isinstance(e, dict) and set(e) == set(MODEL_KEYS) for e in m["models"]
    ):
        raise MessageError(f"reply: models must be a list of maps with {', '.join(MODEL_KEYS)}")
    if not isinstance(m["available"], dict) or not all(
        isinstance(v, list) for v in m["available"].values()
    ):
        raise MessageError("reply: available must map names to lists of versions")
    return m
