"""Periodic wiping patterns in the surface's tangent plane.

A pattern maps the phase φ = 2π·t / period_s to an offset (u, v) [m] from the anchor, in the
tangent plane of the surface at the anchor (u along the surface's local x, v along its local y).
Every pattern is centred on the anchor — the wiping area's centre — so it covers the area evenly
(the circle crosses a step at the centre twice per loop), and repeats with period 2π. An episode
starts at the pattern's point at φ = 0. The controller fits its VMP to these points, the sim
places obstacles on the path with them, and the evaluation measures path error against them.
"""

from __future__ import annotations

import numpy as np

PATTERNS = ("circle", "line", "figure8", "zigzag")


def _triangle(x: np.ndarray) -> np.ndarray:
    """Triangle wave with period 2π, range [-1, 1], value 0 and slope +2/π at x = 0."""
    return (2.0 / np.pi) * np.arcsin(np.sin(x))


def pattern_uv(pattern: str, size_m: float, phase_rad: np.ndarray | float) -> np.ndarray:
    """Offsets (u, v) [m] of ``pattern`` at ``phase_rad``; shape (..., 2).

    size_m: circle diameter, line length, figure-8 width, zig-zag width.
    """
    phi = np.asarray(phase_rad, dtype=float)
    half = 0.5 * size_m
    if pattern == "circle":
        u, v = half * np.cos(phi), half * np.sin(phi)
    elif pattern == "line":
        u, v = half * np.sin(phi), np.zeros_like(phi)
    elif pattern == "figure8":
        u, v = half * np.sin(phi), 0.5 * half * np.sin(2.0 * phi)
    elif pattern == "zigzag":
        # Sweep v back and forth once per period while zig-zagging in u four times.
        u, v = half * _triangle(4.0 * phi) * 0.5, half * _triangle(phi)
    else:
        raise ValueError(f"unknown pattern {pattern!r}; allowed: {', '.join(PATTERNS)}")
    return np.stack([u, v], axis=-1)
