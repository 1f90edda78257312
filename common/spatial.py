"""Small 3-D vector helpers for the 1 kHz loops (numpy's generic versions cost ~15 µs a call)."""

from __future__ import annotations

import math

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b for two 3-vectors."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def unit(v: np.ndarray) -> np.ndarray:
    """v / |v|, or v itself when |v| < 1e-12."""
    n = float(np.sqrt(v @ v))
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
    s = float(np.sqrt(axis @ axis))
    if s < 1e-12:
        return a
    k = axis / s  # unit axis ⟂ a
    return a * cos_max + cross3(k, a) * sin_max
