"""Small 3-D vector helpers, and a finiteness check, for the 1 kHz loops (numpy's generic
versions cost ~15 µs a call).

They compute in Python floats from ``tolist()``: for three components that is a fraction of
numpy's per-call cost, with the same IEEE operations in the same order (dot products summed
left to right, as numpy's are for such short vectors), so the same results to the bit.
"""

from __future__ import annotations

import math

import numpy as np

_SMALL_ARRAY = 32  # up to this length a Python finiteness check beats a numpy ufunc call


def all_finite(a: np.ndarray) -> bool:
    """True if no element of ``a`` is NaN or ±inf (Python floats for short arrays)."""
    if a.size <= _SMALL_ARRAY:
        return all(map(math.isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b for two 3-vectors."""
    a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else a
    b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def norm3(v: np.ndarray) -> float:
    """|v| of a 3-vector."""
    v0, v1, v2 = v.tolist() if isinstance(v, np.ndarray) else v
    return math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)


def unit(v: np.ndarray) -> np.ndarray:
    """v / |v|, or v itself when |v| < 1e-12."""
    n = norm3(v)
    return v / n if n > 1e-12 else v


def turn_towards(a: np.ndarray, b: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """Unit vector a turned towards unit vector b by at most ``max_angle_rad`` [rad].

    Returns b itself when the angle between them is within the limit, and a when they are
    exactly opposite (no unique plane to turn in).
    """
    cos_max, sin_max = math.cos(max_angle_rad), math.sin(max_angle_rad)
    if float(a @ b) >= cos_max:
        return b
    axis = cross3(a, b)
    s = norm3(axis)
    if s < 1e-12:
        return a
    k = axis / s  # unit axis ⟂ a
    return a * cos_max + cross3(k, a) * sin_max


# -- the same on Python lists of three floats (the controller's 1 kHz glue) --------------------
# Each is the array version's operations in the same order (so the same result to the bit),
# without numpy's per-call cost; they take and return ``list[float]``.


def dot3(a: list[float], b: list[float]) -> float:
    """a · b of two 3-lists, summed left to right (as numpy's dot of two 3-vectors)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross3_list(a: list[float], b: list[float]) -> list[float]:
    """a × b of two 3-lists."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]


def unit3(v: list[float]) -> list[float]:
    """v / |v| of a 3-list, or v itself when |v| < 1e-12 (:func:`unit`)."""
    v0, v1, v2 = v
    n = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    return [v0 / n, v1 / n, v2 / n] if n > 1e-12 else v


def turn_towards3(a: list[float], b: list[float], max_angle_rad: float) -> list[float]:
    """:func:`turn_towards` on 3-lists: unit a turned towards unit b by at most the angle."""
    cos_max, sin_max = math.cos(max_angle_rad), math.sin(max_angle_rad)
    if dot3(a, b) >= cos_max:
        return b
    axis = cross3_list(a, b)
    s = norm3(axis)
    if s < 1e-12:
        return a
    k = [axis[0] / s, axis[1] / s, axis[2] / s]  # unit axis ⟂ a
    ka = cross3_list(k, a)
    return [
        a[0] * cos_max + ka[0] * sin_max,
        a[1] * cos_max + ka[1] * sin_max,
        a[2] * cos_max + ka[2] * sin_max,
    ]
