"""services.controller.safety.TorqueGuard: the clamps and the non-finite guard."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.robot import N_JOINTS
from services.controller.safety import TorqueGuard

# --- TorqueGuard ------------------------------------------------------------------------------

TAU_MAX = np.array([87.0, 87, 87, 87, 12, 12, 12])
DTAU_MAX = np.full(N_JOINTS, 1000.0)
DT_S = 0.001
STEP = DTAU_MAX * DT_S  # 1 N·m per tick


def guard() -> TorqueGuard:
    return TorqueGuard(TAU_MAX, DTAU_MAX, DT_S)


def test_guard_clamps_to_the_torque_limits():
    g = guard()
    tau = np.array([200.0, -200, 10, -10, 50, -50, 1])
    out = g.apply(tau, fallback=np.zeros(N_JOINTS))
    np.testing.assert_array_equal(out, [87, -87, 10, -10, 12, -12, 1])
    assert g.clamped == 1 and g.nonfinite == 0


def test_guard_passes_a_command_within_all_limits_unchanged():
    g = guard()
    tau = np.linspace(-5.0, 5.0, N_JOINTS)
    np.testing.assert_array_equal(g.apply(tau, np.zeros(N_JOINTS)), tau)
    np.testing.assert_array_equal(g.apply(tau + 0.5, np.zeros(N_JOINTS)), tau + 0.5)
    assert g.clamped == 0


def test_guard_clamps_the_rate_to_dtau_max_times_dt():
    g = guard()
    g.apply(np.zeros(N_JOINTS), np.zeros(N_JOINTS))
    target = np.array([10.0, -10, 0.5, -0.5, 10, -10, 0])
    previous = np.zeros(N_JOINTS)
    for _ in range(12):
        out = g.apply(target, np.zeros(N_JOINTS))
        assert np.all(np.abs(out - previous) <= STEP + 1e-12)
        previous = out
    # 1 N·m per tick: after 12 ticks every joint has reached its (within-limits) target.
    np.testing.assert_allclose(previous, target)
    first = guard()
    first.apply(np.zeros(N_JOINTS), np.zeros(N_JOINTS))
    np.testing.assert_allclose(
        first.apply(target, np.zeros(N_JOINTS)), [1, -1, 0.5, -0.5, 1, -1, 0]
    )


def test_guard_replaces_nonfinite_by_the_previous_command():
    g = guard()
    fallback = np.full(N_JOINTS, 0.25)
    # Nothing sent yet: the fallback (the controller service passes g(q)).
    np.testing.assert_array_equal(g.apply(np.full(N_JOINTS, np.nan), fallback), fallback)
    tau = np.linspace(-1.0, 1.0, N_JOINTS)
    sent = g.apply(tau, fallback)
    for bad in (np.nan, np.inf, -np.inf):
        cmd = tau.copy()
        cmd[3] = bad
        np.testing.assert_array_equal(g.apply(cmd, fallback), sent)
    assert g.nonfinite == 4


def test_guard_never_sends_nonfinite_even_with_a_nonfinite_fallback():
    g = guard()
    out = g.apply(np.full(N_JOINTS, np.inf), fallback=np.full(N_JOINTS, np.nan))
    np.testing.assert_array_equal(out, 0.0)


def test_guard_computes_a_callable_fallback_only_when_it_needs_one():
    calls = []

    def gravity():
        calls.append(1)
        return np.full(N_JOINTS, 0.25)

    g = guard()
    np.testing.assert_array_equal(g.apply(np.full(N_JOINTS, np.nan), gravity), 0.25)
    assert calls == [1]
    g.apply(np.zeros(N_JOINTS), gravity)
    g.apply(np.full(N_JOINTS, np.nan), gravity)  # the previous command replaces it now
    assert calls == [1] and g.nonfinite == 2


def test_guard_rejects_a_torque_of_the_wrong_length():
    with pytest.raises(ValueError, match="6 values, expected 7"):
        guard().apply(np.zeros(6), np.zeros(N_JOINTS))


def test_guard_output_is_not_its_memory_of_the_previous_command():
    g = guard()
    out = g.apply(np.ones(N_JOINTS), np.zeros(N_JOINTS))
    out[:] = 50.0  # a caller scribbling on what it got must not move the rate limit
    np.testing.assert_array_equal(g.apply(np.ones(N_JOINTS), np.zeros(N_JOINTS)), 1.0)


@settings(max_examples=200, deadline=None)
@given(
    commands=st.lists(
        hnp.arrays(
            np.float64,
            N_JOINTS,
            elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
        ),
        min_size=1,
        max_size=8,
    ),
    fallback=hnp.arrays(np.float64, N_JOINTS, elements=st.floats(width=64)),
)
def test_guard_output_is_always_finite_and_within_limits(commands, fallback):
    g = guard()
    previous = None
    for cmd in commands:
        out = g.apply(cmd, fallback)
        assert out.shape == (N_JOINTS,)
        assert np.all(np.isfinite(out))
        assert np.all(np.abs(out) <= TAU_MAX)
        if previous is not None:
            assert np.all(np.abs(out - previous) <= STEP * (1 + 1e-9))
        previous = out
