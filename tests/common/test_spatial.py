"""common.spatial: the 1 kHz loop's vector helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.spatial import all_finite

_unit3 = hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 0.1
)


_vec3 = hnp.arrays(np.float64, 3, elements=st.floats(-1e6, 1e6, width=64))


@given(_vec3, _vec3)
def test_the_loop_s_vector_helpers_equal_numpy_to_the_bit(a, b):
    # The 1 kHz helpers compute in Python floats; the controller's results must not move.
    from common.spatial import cross3, norm3

    np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))
    assert norm3(a) == float(np.sqrt(a @ a))


@settings(max_examples=200, deadline=None)
@given(_unit3, _unit3, st.floats(1e-4, 3.0))
def test_turn_towards_turns_by_at_most_the_limit_in_the_plane_of_a_and_b(a, b, limit):
    from common.spatial import turn_towards

    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    angle_ab = float(np.arccos(np.clip(a @ b, -1, 1)))
    r = turn_towards(a, b, limit)
    assert np.linalg.norm(r) == pytest.approx(1.0, abs=1e-12)
    turned = float(np.arccos(np.clip(r @ a, -1, 1)))
    if angle_ab <= limit:
        np.testing.assert_array_equal(r, b)
    elif angle_ab < np.pi - 1e-6:
        assert turned == pytest.approx(limit, abs=1e-7)
        # r lies between a and b on their great circle: angle(a, r) + angle(r, b) = angle(a, b)
        rest = float(np.arccos(np.clip(r @ b, -1, 1)))
        assert turned + rest == pytest.approx(angle_ab, abs=1e-7)


@pytest.mark.parametrize("n", [3, 7, 32, 33, 200])  # both sides of the Python / numpy switch
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_all_finite_finds_one_bad_value_anywhere(n, bad):
    a = np.linspace(-1.0, 1.0, n)
    assert all_finite(a)
    for i in (0, n // 2, n - 1):
        b = a.copy()
        b[i] = bad
        assert not all_finite(b)
        assert not all_finite(b.reshape(1, n))
