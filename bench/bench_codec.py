"""Codec bench: how float arrays travel in a State message, and what the real codec costs.

Run: ``.venv/bin/python -m bench.bench_codec [--quick] [--iterations N]``.

Part 1 compares two wire encodings of the State arrays (7+7+7+3+4+6+6 = 40 float64) with the
same header and scalars, both with the length and finiteness checks a decoder needs:
  packed  each array a msgpack bin of 8*n bytes little-endian float64, np.frombuffer on decode
  list    each array a msgpack array of floats, np.array(list) on decode
Part 2 times the codec as built in ``common/messages.py``: construction (validation and copy
of the arrays), ``State.encode``, ``State.decode`` and ``decode_any``.

Measured on this 2-core machine (Python 3.11.7, msgpack 1.2.4, numpy 2.4.6, 50000 iterations
per row, one call timed at a time, GC off; p50 / p99 [µs]; three runs agreed on p50 within
0.2 µs except one outlier, p99 varies with the load of the machine):

    part 1: the State arrays    encode        decode        payload
    packed <f8 bin              2.6 / 2.9     7.0 / 9.2     486 bytes
    list of floats              3.0 / 4.3     11.1 / 13.4   519 bytes

    part 2: common.messages.State (validation included)
    construct                   12.7 / 14.0
    State.encode                 2.8 / 3.0
    State.decode                10.9 / 12.9
    decode_any                  10.9 / 12.9
    encode + decode             14.2 / 17.1   payload 486 bytes

Packed bytes win: decoding is 1.6x faster (no per-element type check, one frombuffer per
array), encoding slightly faster, the payload 6 % smaller and the length check is one len() of
the bin. So arrays travel as bin.
"""

from __future__ import annotations

import argparse
import gc
import math
import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from bench.stats import OtherLoad, load_average
from common.messages import SCHEMA_VERSION, State, decode_any

ARRAYS = {
    "q": 7,
    "dq": 7,
    "tau_measured": 7,
    "p_world_tool": 3,
    "quat_world_tool": 4,
    "v_world_tool": 6,
    "wrench_tool": 6,
}


def _percentiles(fn: Callable[[], Any], iterations: int) -> tuple[float, float]:
    """p50 and p99 of one call of ``fn`` [µs], timed one call at a time."""
    for _ in range(min(1000, iterations)):  # warm up caches and allocators
        fn()
    times = [0] * iterations
    clock = time.perf_counter_ns
    gc_was_enabled = gc.isenabled()
    gc.disable()  # a 1 kHz service may see GC pauses too, but they are not the codec's cost
    try:
        for i in range(iterations):
            t0 = clock()
            fn()
            times[i] = clock() - t0
    finally:
        if gc_was_enabled:
            gc.enable()
    times.sort()
    return times[iterations // 2] / 1e3, times[min(iterations - 1, int(iterations * 0.99))] / 1e3


def _sample_arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {name: rng.standard_normal(n) for name, n in ARRAYS.items()}


def _header_and_scalars() -> dict[str, Any]:
    return {
        "v": SCHEMA_VERSION,
        "type": "state",
        "seq": 123456,
        "t_sim": 123.456,
        "t_wall": time.time(),
        "tick": 123456,
        "contact": True,
        "held": False,
    }


def _finite(a: np.ndarray) -> bool:
    return all(map(math.isfinite, a.tolist()))


# Part 1: the two candidate encodings, written out flat so only the array handling differs.


def encode_packed(scalars: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    d = dict(scalars)
    for name, a in arrays.items():
        d[name] = a.astype("<f8", copy=False).tobytes()
    return msgpack.packb(d, use_bin_type=True)


def decode_packed(data: bytes) -> dict[str, Any]:
    d = msgpack.unpackb(data, raw=False, strict_map_key=True)
    for name, n in ARRAYS.items():
        b = d[name]
        if type(b) is not bytes or len(b) != 8 * n:
            raise ValueError(name)
        a = np.frombuffer(b, dtype="<f8")
        if not _finite(a):
            raise ValueError(name)
        d[name] = a
    return d


def encode_list(scalars: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    d = dict(scalars)
    for name, a in arrays.items():
        d[name] = a.tolist()
    return msgpack.packb(d, use_bin_type=True)


def decode_list(data: bytes) -> dict[str, Any]:
    d = msgpack.unpackb(data, raw=False, strict_map_key=True)
    for name, n in ARRAYS.items():
        xs = d[name]
        if type(xs) is not list or len(xs) != n:
            raise ValueError(name)
        for x in xs:  # bool is an int, so check the exact type
            if type(x) is not float and type(x) is not int:
                raise ValueError(name)
        a = np.array(xs, dtype="<f8")
        if not _finite(a):
            raise ValueError(name)
        a.flags.writeable = False
        d[name] = a
    return d


def sample_state(rng: np.random.Generator, tick: int = 123456) -> State:
    """A State with random array contents, as the sim would publish it."""
    return State(
        seq=tick,
        t_sim=tick * 1e-3,
        t_wall=time.time(),
        tick=tick,
        contact=True,
        held=False,
        **_sample_arrays(rng),
    )


def run(iterations: int = 50000) -> dict[str, dict[str, float]]:
    """Time every row; returns ``{row: {"p50_us", "p99_us", ...}}``."""
    rng = np.random.default_rng(0)
    scalars = _header_and_scalars()
    arrays = _sample_arrays(rng)
    rows: dict[str, dict[str, float]] = {}

    for name, enc, dec in (
        ("packed", encode_packed, decode_packed),
        ("list", encode_list, decode_list),
    ):
        payload = enc(scalars, arrays)
        back = dec(payload)
        for key, a in arrays.items():  # both must round-trip bit-identically
            if np.asarray(back[key]).tobytes() != a.tobytes():
                raise AssertionError(f"{name}: {key} did not round-trip")
        e50, e99 = _percentiles(lambda enc=enc: enc(scalars, arrays), iterations)
        d50, d99 = _percentiles(lambda dec=dec, p=payload: dec(p), iterations)
        rows[f"{name} encode"] = {"p50_us": e50, "p99_us": e99, "bytes": len(payload)}
        rows[f"{name} decode"] = {"p50_us": d50, "p99_us": d99, "bytes": len(payload)}

    state = sample_state(rng)
    payload = state.encode()
    if State.decode(payload) != state:
        raise AssertionError("State did not round-trip")
    kwargs = {f: getattr(state, f) for f in State._codec.names}
    for row, fn in (
        ("State construct", lambda: State(**kwargs)),
        ("State.encode", state.encode),
        ("State.decode", lambda: State.decode(payload)),
        ("decode_any", lambda: decode_any(payload)),
        ("State encode+decode", lambda: State.decode(state.encode())),
    ):
        p50, p99 = _percentiles(fn, iterations)
        rows[row] = {"p50_us": p50, "p99_us": p99, "bytes": len(payload)}
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (5000 iterations)")
    parser.add_argument("--iterations", type=int, default=None, help="calls timed per row")
    args = parser.parse_args(argv)
    iterations = args.iterations or (5000 if args.quick else 50000)
    print(f"bench_codec: {iterations} iterations per row, load average {load_average()}")
    load = OtherLoad().start()
    rows = run(iterations)
    print(f"{'row':<22} {'p50 [us]':>9} {'p99 [us]':>9} {'payload [B]':>12}")
    for row, r in rows.items():
        print(f"{row:<22} {r['p50_us']:>9.1f} {r['p99_us']:>9.1f} {int(r['bytes']):>12}")
    print(load.text())


if __name__ == "__main__":
    main()
