"""common.pattern: the wiping patterns in the task plane."""

from __future__ import annotations

import numpy as np
import pytest

from common.pattern import PATTERNS, pattern_uv

PHASES = np.linspace(0.0, 2.0 * np.pi, 2001)


# --- pattern_uv -------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", PATTERNS)
def test_pattern_is_centred_on_the_anchor(pattern):
    uv = pattern_uv(pattern, 0.1, np.linspace(0.0, 2.0 * np.pi, 4000, endpoint=False))
    np.testing.assert_allclose(uv.mean(axis=0), [0.0, 0.0], atol=1e-12)


def test_pattern_start_points():
    np.testing.assert_allclose(pattern_uv("circle", 0.1, 0.0), [0.05, 0.0], atol=1e-15)
    for pattern in ("line", "figure8", "zigzag"):
        np.testing.assert_allclose(pattern_uv(pattern, 0.1, 0.0), [0.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("pattern", PATTERNS)
def test_pattern_is_2pi_periodic(pattern):
    uv = pattern_uv(pattern, 0.1, PHASES)
    for k in (1, 2, -3):
        np.testing.assert_allclose(pattern_uv(pattern, 0.1, PHASES + 2 * np.pi * k), uv, atol=1e-12)


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("size_m", [0.01, 0.1, 0.3])
def test_pattern_stays_within_its_size(pattern, size_m):
    uv = pattern_uv(pattern, size_m, PHASES)  # (K, 2)
    assert uv.shape == (len(PHASES), 2)
    extent = np.ptp(uv, axis=0)  # (2,) [m]
    assert np.all(extent <= size_m * (1 + 1e-12))
    # size_m is the pattern's defining width (diameter, length, width): some axis spans it.
    assert extent.max() == pytest.approx(size_m, rel=1e-5)


def test_pattern_keeps_the_phase_shape():
    phase = np.zeros((3, 4))
    assert pattern_uv("figure8", 0.1, phase).shape == (3, 4, 2)
    assert pattern_uv("line", 0.1, 0.5).shape == (2,)


def test_unknown_pattern_names_the_allowed_ones():
    with pytest.raises(ValueError, match=r"'spiral'.*allowed: circle, line, figure8, zigzag"):
        pattern_uv("spiral", 0.1, 0.0)
