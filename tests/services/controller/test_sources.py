"""The velocity sources (services/controller/sources.py): V_VMP with the pull back onto the path,
V_f, V_r and V_t, each on its own against what it should do."""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from common.pattern import pattern_uv
from services.controller.config import ControllerConfig
from services.controller.sources import (
    DirectionSource,
    ForceSource,
    MomentSource,
    PatternSource,
    far_blend,
    free_air_bound,
)
from services.controller.vmp import VMP

CFG = ControllerConfig()
DT_S = 0.001
# A task frame tilted 20° about world x: the tangent plane's axes and its outward normal.
R_TASK = pin.exp3(np.array([np.radians(20.0), 0.0, 0.0]))
ANCHOR = np.array([0.5, 0.1, 0.2])


def circle(size_m: float = 0.1) -> VMP:
    x = np.linspace(0.0, 1.0, 320, endpoint=False)
    return VMP(2, n_kernels=40, periodic=True).fit(x, pattern_uv("circle", size_m, 2 * np.pi * x))


def test_free_air_bounds_are_fast_far_above_the_task_plane_and_slow_near_it():
    # One blend for the approach along the normal and the pull back onto the path.
    speeds = [
        free_air_bound(0.05, far_blend(h, 0.05), 0.2) for h in (-0.01, 0, 0.05, 0.075, 0.1, 1)
    ]
    assert speeds == pytest.approx([0.05, 0.05, 0.05, 0.125, 0.2, 0.2])
    # A far speed below the near one never speeds the landing up.
    assert free_air_bound(0.3, 1.0, 0.2) == 0.3


# --- V_VMP ------------------------------------------------------------------------------------


def test_on_the_path_the_pattern_source_is_the_vmp_velocity_in_the_tangent_plane():
    vmp = circle()
    source = PatternSource(vmp, ANCHOR, R_TASK, CFG)
    phase, rate = 0.3, 0.25
    y, dy = vmp.evaluate(phase, rate)
    on_path = (ANCHOR + R_TASK[:, :2] @ y).tolist()
    v, v_pattern, p_path, dduv = source.velocity(phase, rate, on_path, 1.0, 0.0)
    np.testing.assert_allclose(p_path, on_path, atol=1e-15)
    np.testing.assert_allclose(v_pattern, R_TASK[:, :2] @ dy, atol=1e-15)
    np.testing.assert_allclose(v, v_pattern, atol=1e-12)  # no pull back
    assert abs(np.dot(v, R_TASK[:, 2])) < 1e-15  # in the tangent plane
    assert dduv is None  # no acceleration without the inertia feed-forward
    # The pattern's speed: a 10-cm circle in 4 s.
    assert np.linalg.norm(v) == pytest.approx(np.pi * 0.1 * rate, rel=0.02)


def test_the_pull_back_is_proportional_in_the_plane_bounded_and_blind_along_the_normal():
    vmp = circle()
    source = PatternSource(vmp, ANCHOR, R_TASK, CFG)
    y, _ = vmp.evaluate(0.0, 0.0)  # phase rate 0: the pattern stands still
    path = ANCHOR + R_TASK[:, :2] @ y
    x_t, z_t = R_TASK[:, 0], R_TASK[:, 2]
    # 5 mm off the path along the task's x, 2 cm above the plane: pulled back along −x only.
    v, *_ = source.velocity(0.0, 0.0, (path + 0.005 * x_t + 0.02 * z_t).tolist(), 1.0, 0.0)
    np.testing.assert_allclose(v, -CFG.k_track_per_s * 0.005 * x_t, atol=1e-15)
    # Scaled with the source factor.
    half, *_ = source.velocity(0.0, 0.0, (path + 0.005 * x_t).tolist(), 0.5, 0.0)
    np.testing.assert_allclose(half, -0.5 * CFG.k_track_per_s * 0.005 * x_t, atol=1e-15)
    # 10 cm off: bounded to the in-contact limit, and in free air to the far approach speed.
    far_off = (path + 0.1 * x_t).tolist()
    v, *_ = source.velocity(0.0, 0.0, far_off, 1.0, 0.0)
    assert np.linalg.norm(v) == pytest.approx(CFG.track_velocity_limit_m_s)
    v, *_ = source.velocity(0.0, 0.0, far_off, 1.0, 1.0)
    assert np.linalg.norm(v) == pytest.approx(CFG.far_approach_speed_m_s)


def test_the_pattern_source_gives_the_acceleration_with_the_inertia_feed_forward():
    vmp = circle()
    source = PatternSource(vmp, ANCHOR, R_TASK, dataclasses.replace(CFG, feedforward_inertia=1.0))
    *_, dduv = source.velocity(0.3, 0.25, ANCHOR.tolist(), 1.0, 0.0)
    # The compiled single-phase kernel sums over the kernels in order, numpy's vectorised
    # acceleration pairwise and in BLAS: the same value up to the rounding of 40 terms.
    np.testing.assert_allclose(dduv, vmp.acceleration(0.3, 0.25)[0], rtol=1e-12, atol=1e-15)


# --- V_f --------------------------------------------------------------------------------------

N = [0.0, 0.0, 1.0]


def test_the_force_source_presses_along_minus_n_and_its_bound_ramps_up_in_contact():
    source = ForceSource(CFG)
    # No contact: a 10-N error at kp 0.03 asks 0.3 m/s; bounded by the approach speed.
    v = source.velocity(10.0, 0.0, N, DT_S, 1.0, 0.0, True)
    assert v == [-0.0, -0.0, -CFG.approach_speed_m_s]
    assert source.contact_ramp == 0.0
    assert source.pid.integral.tolist() == [0.0]  # no integral before contact
    # In contact the bound blends up to the in-contact limit over contact_ramp_s.
    ticks = round(CFG.contact_ramp_s / DT_S)
    speeds = [-source.velocity(10.0, 2.0, N, DT_S, 1.0, 0.0, True)[2] for _ in range(ticks + 50)]
    assert speeds[0] == pytest.approx(
        CFG.approach_speed_m_s + DT_S / CFG.contact_ramp_s * (0.15 - CFG.approach_speed_m_s)
    )
    assert np.all(np.diff(speeds) > 0) or max(speeds) >= 0.15
    assert max(speeds) == pytest.approx(CFG.force_velocity_limit_m_s)
    assert source.contact_ramp == 1.0
    assert source.pid.integral[0] > 0.0
    # A force past the target pulls back along +n; may_integrate=False holds the integral.
    held = source.pid.integral.copy()
    v = source.velocity(10.0, 20.0, N, DT_S, 1.0, 0.0, False)
    assert v[2] > 0.0
    np.testing.assert_array_equal(source.pid.integral, held)


def test_far_above_the_task_plane_the_approach_is_faster():
    near, far = ForceSource(CFG), ForceSource(CFG)
    assert -near.velocity(10.0, 0.0, N, DT_S, 1.0, 0.0, True)[2] == CFG.approach_speed_m_s
    # The PID's own output bound is the in-contact limit (0.15 m/s), below the far approach
    # speed (0.2): V_f never goes faster than that (as before the tick was split up).
    fast = min(CFG.far_approach_speed_m_s, CFG.force_velocity_limit_m_s)
    assert -far.velocity(10.0, 0.0, N, DT_S, 1.0, 1.0, True)[2] == fast
    assert fast > CFG.approach_speed_m_s


# --- V_r --------------------------------------------------------------------------------------


def test_the_direction_source_turns_the_tool_z_onto_minus_n_and_holds_its_yaw():
    source = DirectionSource(np.eye(3), CFG)
    n = [0.0, 0.0, 1.0]  # outward; the tool's z points into the surface
    aligned = np.diag([1.0, -1.0, -1.0])  # z = −n, x = the task's x
    np.testing.assert_allclose(source.error(aligned.tolist(), n), 0.0, atol=1e-15)
    # Tilted 0.1 rad about x: the error turns it back, |e| = sin 0.1.
    tilted = pin.exp3(np.array([0.1, 0.0, 0.0])) @ aligned
    e = source.error(tilted.tolist(), n)
    np.testing.assert_allclose(e, [-np.sin(0.1), 0.0, 0.0], atol=1e-12)
    # Yawed 0.1 rad about its own z: the error turns it back about z.
    yawed = pin.exp3(np.array([0.0, 0.0, 0.1])) @ aligned
    e = source.error(yawed.tolist(), n)
    np.testing.assert_allclose(e, [0.0, 0.0, -np.sin(0.1)], atol=1e-12)
    # The velocity: kp times the error, scaled.
    w = source.velocity(tilted.tolist(), n, DT_S, 0.5)
    np.testing.assert_allclose(w, [-0.5 * CFG.kp_dir * np.sin(0.1), 0.0, 0.0], atol=1e-12)


# --- V_t --------------------------------------------------------------------------------------


def test_the_moment_source_yields_about_the_tools_axes_to_its_target():
    R = pin.exp3(np.array([0.2, -0.1, 0.3]))
    source = MomentSource(CFG)
    w = source.velocity(R[:, :2], [0.0, 0.0, -10.0, 0.4, -0.2, 0.7], DT_S, 1.0)
    np.testing.assert_allclose(w, CFG.kp_torque * (0.4 * R[:, 0] - 0.2 * R[:, 1]), atol=1e-15)
    # Bounded; and a target moment shifts the zero.
    big = MomentSource(CFG).velocity(R[:, :2], [0.0] * 3 + [10.0, 0.0, 0.0], DT_S, 1.0)
    assert np.linalg.norm(big) == pytest.approx(CFG.torque_velocity_limit_rad_s)
    target = MomentSource(dataclasses.replace(CFG, moment_target_nm=(0.4, -0.2)))
    zero = target.velocity(R[:, :2], [0.0, 0.0, -10.0, 0.4, -0.2, 0.7], DT_S, 1.0)
    np.testing.assert_allclose(zero, 0.0, atol=1e-15)
