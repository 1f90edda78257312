"""The impedance law (services/controller/impedance.py): the law against closed forms, its gain
schedule, the limits on the pressing, the workspace bound and the reference pose; the list paths
of the 1 kHz tick against the array expressions they stand for, to the bit."""

import numpy as np
import pinocchio as pin
import pytest

from services.controller.adaptive import scaled
from services.controller.config import ControllerConfig
from services.controller.impedance import (
    ImpedanceGains,
    ReferencePose,
    VelocityErrorRate,
    hold_pressing_on_ramp,
    impedance_wrench,
    limit_pressing,
    workspace_pull,
    wrench,
)

CFG = ControllerConfig()
DT_S = 0.001
RNG = np.random.default_rng(27)


def test_impedance_step_response_is_the_critically_damped_closed_form():
    # A unit point mass per axis pulled to a unit step of the reference: m ẍ = K(1 − x) + D(0 − ẋ).
    # With K = ω², D = 2ω: x(t) = 1 − (1 + ωt)·e^(−ωt).
    omega = np.array([2.0, 5.0, 10.0, 3.0, 7.0, 20.0])  # (6,) [rad/s], one per axis
    K, D, M = omega**2, 2.0 * omega, np.zeros(6)
    zero = np.zeros(6)

    def accel(x, v):
        return impedance_wrench(1.0 - x, zero - v, zero, K, D, M)  # / m = 1 kg

    dt, n = 1e-3, 2000
    x, v = np.zeros(6), np.zeros(6)
    worst = 0.0
    for i in range(1, n + 1):  # RK4
        k1x, k1v = v, accel(x, v)
        k2x, k2v = v + 0.5 * dt * k1v, accel(x + 0.5 * dt * k1x, v + 0.5 * dt * k1v)
        k3x, k3v = v + 0.5 * dt * k2v, accel(x + 0.5 * dt * k2x, v + 0.5 * dt * k2v)
        k4x, k4v = v + dt * k3v, accel(x + dt * k3x, v + dt * k3v)
        x = x + dt / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t = i * dt
        worst = max(worst, np.abs(x - (1.0 - (1.0 + omega * t) * np.exp(-omega * t))).max())
    assert worst < 1e-6
    assert np.all(x < 1.0)  # critically damped: no overshoot


def test_impedance_signs_and_units():
    K = np.array([2000.0] * 3 + [60.0] * 3)  # [N/m], [N·m/rad]
    D = np.array([90.0] * 3 + [3.0] * 3)  # [N·s/m], [N·m·s/rad]
    M = np.array([2.0] * 3 + [0.1] * 3)  # [kg], [kg·m²]
    zero = np.zeros(6)
    e = np.array([0.01, -0.002, 0.0, 0.1, 0.0, -0.05])  # [m, rad]
    # Reference ahead of the tool → force towards it: 1 cm at 2000 N/m is 20 N.
    np.testing.assert_allclose(
        impedance_wrench(e, zero, zero, K, D, M), [20.0, -4.0, 0.0, 6.0, 0.0, -3.0]
    )
    np.testing.assert_allclose(impedance_wrench(zero, e, zero, K, D, M), D * e)
    np.testing.assert_allclose(impedance_wrench(zero, zero, e, K, D, M), M * e)
    np.testing.assert_array_equal(impedance_wrench(zero, zero, zero, K, D, M), zero)


def rodrigues(w: np.ndarray) -> np.ndarray:
    """exp of the rotation vector ``w`` (3,), by Rodrigues' formula (independent of pinocchio)."""
    theta = float(np.linalg.norm(w))
    k = w / theta
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * Kx @ Kx


def test_reference_pose_integrates_a_constant_twist_exactly():
    p0 = np.array([0.5, 0.1, 0.3])
    R0 = rodrigues(np.array([0.1, 2.0, -0.3]))
    twist = np.array([0.02, -0.01, 0.03, 0.3, -0.2, 0.5])  # (6,) [m/s, rad/s], world
    ref = ReferencePose(max_error_m=np.inf, max_error_rad=np.inf)
    ref.reset(p0, R0)
    n, dt = 1000, DT_S
    for _ in range(n):
        e = ref.integrate(twist, dt, p0, R0)  # the tool stays at the start
    T = n * dt
    np.testing.assert_allclose(ref.p, p0 + twist[:3] * T, atol=1e-12)
    np.testing.assert_allclose(ref.R, rodrigues(twist[3:] * T) @ R0, atol=1e-12)
    np.testing.assert_allclose(ref.R, pin.exp3(twist[3:] * T) @ R0, atol=1e-12)
    np.testing.assert_allclose(e, twist * T, atol=1e-12)


def test_reference_pose_reset_gives_no_error():
    ref = ReferencePose()
    p, R = np.array([0.4, 0.0, 0.2]), rodrigues(np.array([3.0, 0.1, 0.0]))
    ref.reset(p, R)
    np.testing.assert_allclose(ref.integrate(np.zeros(6), DT_S, p, R), np.zeros(6), atol=1e-12)


def test_reference_pose_error_is_clamped_without_wind_up():
    p, R = np.array([0.4, 0.0, 0.2]), np.eye(3)
    ref = ReferencePose(max_error_m=0.01, max_error_rad=0.1)
    ref.reset(p, R)
    twist = np.array([0.03, 0.04, 0.0, 0.0, 0.0, 0.2])
    for _ in range(1000):  # blocked tool: 5 cm and 0.2 rad of reference motion
        e = ref.integrate(twist, DT_S, p, R)
    np.testing.assert_allclose(e[:3], [0.006, 0.008, 0.0], atol=1e-12)  # along the twist, 1 cm
    np.testing.assert_allclose(e[3:], [0.0, 0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(ref.p, p + e[:3], atol=1e-15)  # the reference waits for the tool
    # Reversing, the error shrinks at once instead of unwinding the excess first.
    e = ref.integrate(-twist, DT_S, p, R)
    np.testing.assert_allclose(e[:3], [0.006 - 0.03e-3, 0.008 - 0.04e-3, 0.0], atol=1e-12)
    np.testing.assert_allclose(e[3:], [0.0, 0.0, 0.1 - 0.2e-3], atol=1e-12)


def test_reference_pose_list_path_is_the_array_path_to_the_bit():
    a, b = ReferencePose(max_error_m=0.01, max_error_rad=0.1), ReferencePose(0.01, 0.1)
    R = pin.exp3(np.array([0.3, -0.2, 0.1]))
    p = np.array([0.4, 0.1, 0.3])
    a.reset(p, R)
    b.reset(p, R)
    for _ in range(300):  # drifting away: both bounds act after a while
        twist = RNG.standard_normal(6) * np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5]) + 0.2
        e_a = a.integrate(twist, DT_S, p, R)
        e_b = b.integrate_list(twist.tolist(), DT_S, p.tolist(), R)
        assert e_a.tolist() == e_b
        assert a.p.tolist() == b.p.tolist() and np.array_equal(a.R, b.R)
    # both bounds were reached (the drift of 0.2 outgrows the noise's reversals)
    assert 0.0099 < np.linalg.norm(e_b[:3]) <= 0.01 + 1e-15
    assert 0.099 < np.linalg.norm(e_b[3:]) <= 0.1 + 1e-15


# --- gain schedule ----------------------------------------------------------------------------


@pytest.mark.parametrize("s", [1.0, 0.37, 0.0])
def test_the_gains_follow_the_adaptation_factor_with_a_damping_floor(s):
    cfg = ControllerConfig(m_trans_kg=2.0, m_rot_kgm2=0.1)
    k_t, k_r, d_t, d_r, m_t, m_r = ImpedanceGains(cfg).at(s)
    assert (k_t, k_r, m_t, m_r) == (
        scaled(cfg.k_trans_n_per_m, s),
        scaled(cfg.k_rot_nm_per_rad, s),
        scaled(2.0, s),
        scaled(0.1, s),
    )
    floor = cfg.d_floor_fraction
    assert d_t == scaled(cfg.d_trans_ns_per_m, s, floor * cfg.d_trans_ns_per_m)
    assert d_r == scaled(cfg.d_rot_nms_per_rad, s, floor * cfg.d_rot_nms_per_rad)
    if s == 0.0:
        assert (k_t, d_t) == (0.0, floor * cfg.d_trans_ns_per_m)  # released, still damped


def test_the_gains_are_rebuilt_only_when_the_factor_changes():
    gains = ImpedanceGains(CFG)
    full = gains.at(1.0)
    assert gains.at(1.0) is full
    half = gains.at(0.5)
    assert half is not full and half[0] == 0.5 * CFG.k_trans_n_per_m
    assert gains.at(0.5) is half


@pytest.mark.parametrize("inertia", [False, True])
def test_the_list_wrench_is_the_diagonal_law_to_the_bit(inertia):
    cfg = ControllerConfig(m_trans_kg=2.0, m_rot_kgm2=0.1) if inertia else CFG
    gains = ImpedanceGains(cfg)
    assert gains.has_inertia is inertia
    for s in (1.0, 0.3):
        K, D, M = gains.diagonals(s)
        for _ in range(200):
            e_x, e_v, de_v = RNG.standard_normal((3, 6))
            expected = impedance_wrench(e_x, e_v, de_v if inertia else 0.0 * de_v, K, D, M)
            got = wrench(
                gains.at(s), e_x.tolist(), e_v.tolist(), de_v.tolist() if inertia else None
            )
            np.testing.assert_array_equal(got, expected)


def test_the_velocity_error_rate_of_a_ramp_converges_to_its_slope():
    rate = VelocityErrorRate(CFG)  # 5 ms filter
    slope = np.arange(1.0, 7.0)
    for n in range(1, 200):
        out = rate.update((slope * n * DT_S).tolist(), DT_S)
    np.testing.assert_allclose(out, slope, rtol=1e-9)


# --- limits on the pressing -------------------------------------------------------------------

N = [0.0, 0.6, 0.8]  # a unit normal


def test_a_rising_stiffness_takes_the_normal_pose_error_back_so_k_e_n_holds():
    e = [0.001, -0.002, -0.004, 0.01, 0.0, 0.0]
    before = list(e)
    e_n = np.dot(e[:3], N)
    assert hold_pressing_on_ramp(e, N, 1010.0, 1000.0, 1.0)
    assert 1010.0 * np.dot(e[:3], N) == pytest.approx(1000.0 * e_n, rel=1e-12)
    tangential = np.array(e[:3]) - np.dot(e[:3], N) * np.array(N)
    np.testing.assert_allclose(tangential, np.array(before[:3]) - e_n * np.array(N), atol=1e-15)
    assert e[3:] == before[3:]
    # A falling, constant or first stiffness, or share 0: untouched.
    for k, k_prev, share in (
        (990.0, 1000.0, 1.0),
        (1000.0, 1000.0, 1.0),
        (10.0, 0.0, 1.0),
        (1010.0, 1000.0, 0.0),
    ):
        e = list(before)
        assert not hold_pressing_on_ramp(e, N, k, k_prev, share)
        assert e == before
    # Array form of the docstring, to the bit.
    e = list(before)
    hold_pressing_on_ramp(e, N, 1500.0, 1000.0, 0.5)
    x = np.array(before[:3])
    x -= (0.5 * (1.0 - 1000.0 / 1500.0) * float(x @ np.array(N))) * np.array(N)
    assert e[:3] == x.tolist()


def test_the_pressing_pose_error_is_capped_at_the_target_force_plus_margin():
    k = 500.0
    e = [0.0, -0.03, -0.04, 0.0, 0.0, 0.0]  # 5 cm into the surface along −N
    assert limit_pressing(e, N, 10.0, 5.0, k)
    assert -np.dot(e[:3], N) == pytest.approx(15.0 / k)
    assert np.dot(e[:3], [0.0, 0.8, -0.6]) == pytest.approx(0.0, abs=1e-15)  # tangential kept
    shallow = [0.0, -0.003, -0.004, 0.0, 0.0, 0.0]  # 5 mm: 2.5 N at 500 N/m
    assert not limit_pressing(shallow, N, 10.0, 5.0, k)
    assert shallow == [0.0, -0.003, -0.004, 0.0, 0.0, 0.0]
    released = [0.0, -0.003, -0.004, 0.0, 0.0, 0.0]
    assert not limit_pressing(released, N, 10.0, 5.0, 0.0)  # K = 0: the cap is unbounded


def test_the_workspace_bound_pulls_back_only_beyond_its_radius():
    radius = 0.2
    u = [0.6, 0.0, 0.8]
    v = [0.06, 0.0, 0.08, 0.0, 0.0, 0.0]  # moving outwards at 0.1 m/s
    inside = [float(i) for i in range(6)]
    workspace_pull(inside, [0.99 * radius * x for x in u], v, radius, 1000.0, 100.0)
    assert inside == [float(i) for i in range(6)]
    beyond = [0.0] * 6
    workspace_pull(beyond, [(radius + 0.1) * x for x in u], v, radius, 1000.0, 100.0)
    pull = 1000.0 * 0.1 + 100.0 * 0.1
    np.testing.assert_allclose(beyond[:3], [-pull * x for x in u], rtol=1e-12)
    assert beyond[3:] == [0.0, 0.0, 0.0]
