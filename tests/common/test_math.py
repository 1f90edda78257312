"""Plain math: wiping patterns, surface geometry, the torque guard, the hold controller's law."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.pattern import PATTERNS, pattern_uv
from common.robot import N_JOINTS, Q_READY, RobotModel
from common.spatial import all_finite
from common.surface import SHAPES, SurfaceGeometry
from services.controller.hold import HoldConfig, HoldController
from services.controller.safety import TorqueGuard

PHASES = np.linspace(0.0, 2.0 * np.pi, 2001)
CENTER = (0.5, 0.0, 0.2)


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


# --- SurfaceGeometry --------------------------------------------------------------------------


def geometry(shape: str, **kw) -> SurfaceGeometry:
    return SurfaceGeometry(shape=shape, center_world=CENTER, **kw)


GEOMETRIES = {
    "flat": geometry("flat"),
    "slope": geometry("slope", angle_rad=np.deg2rad(15.0)),
    "slope_negative": geometry("slope", angle_rad=np.deg2rad(-20.0)),
    "step": geometry("step", step_height_m=0.02, step_run_m=0.0),
    "step_rounded": geometry("step", step_height_m=0.02, step_run_m=0.04),
    "half_circle": geometry("half_circle", radius_m=0.25),
    "wave": geometry("wave", amplitude_m=0.02, wavelength_m=0.2),
}


def test_every_shape_is_covered():
    assert {g.shape for g in GEOMETRIES.values()} == set(SHAPES)


def test_unknown_shape_names_the_allowed_ones():
    with pytest.raises(ValueError, match=r"'cube'.*allowed: flat, slope, step, half_circle, wave"):
        geometry("cube")


@pytest.mark.parametrize("name", GEOMETRIES)
def test_normals_are_unit_outward_and_perpendicular_to_the_surface(name):
    geo = GEOMETRIES[name]
    # Away from the step's edge, where the surface has no tangent, and from the rounded riser's
    # ends, where the curvature jumps (a central difference there is only first-order exact).
    u = np.concatenate([np.linspace(-0.2, -0.005, 40), np.linspace(0.005, 0.2, 40)])
    u = u[np.abs(np.abs(u) - 0.02) > 1e-3]
    uv = np.stack([u, np.full_like(u, 0.03)], axis=-1)  # (K, 2)
    n = geo.normal_world(uv)  # (K, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    assert np.all(n[:, 2] > 0.5)  # outward: up, away from the material
    h = 1e-6
    du = np.array([h, 0.0])
    dv = np.array([0.0, h])
    t_u = (geo.point_world(uv + du) - geo.point_world(uv - du)) / (2 * h)  # (K, 3)
    t_v = (geo.point_world(uv + dv) - geo.point_world(uv - dv)) / (2 * h)
    t_u /= np.linalg.norm(t_u, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.sum(n * t_u, axis=-1), 0.0, atol=1e-8)
    np.testing.assert_allclose(np.sum(n * t_v, axis=-1) / h, 0.0, atol=1e-8)


def test_the_center_is_on_the_surface():
    for geo in GEOMETRIES.values():
        p = geo.point_world(np.array([0.0, 0.0]))
        if geo.shape == "step" and geo.step_run_m == 0.0:  # x = 0 belongs to the upper side
            np.testing.assert_allclose(p, np.add(CENTER, [0, 0, geo.step_height_m]))
        elif geo.shape == "step":  # halfway up the rounded riser
            np.testing.assert_allclose(p, np.add(CENTER, [0, 0, geo.step_height_m / 2]))
        else:
            np.testing.assert_allclose(p, CENTER, atol=1e-15)


def test_step_height():
    geo = GEOMETRIES["step"]
    x = np.array([-0.2, -0.05, -1e-9, 0.0, 1e-9, 0.05, 0.2])
    np.testing.assert_array_equal(geo.height(x), [0, 0, 0, 0.02, 0.02, 0.02, 0.02])
    np.testing.assert_array_equal(geo.slope(x), 0.0)
    # +x is the higher side, uniform along y.
    p = geo.point_world(np.array([[0.1, -0.2], [0.1, 0.2], [-0.1, 0.0]]))
    np.testing.assert_allclose(p[:, 2], [0.22, 0.22, 0.2])


def test_a_rounded_riser_rises_smoothly_from_tread_to_tread():
    geo = GEOMETRIES["step_rounded"]  # 2 cm over a 4 cm run
    x = np.linspace(-0.1, 0.1, 2001)
    h, s = geo.height(x), geo.slope(x)
    treads = np.abs(x) >= 0.02
    np.testing.assert_array_equal(h[treads], np.where(x[treads] > 0, 0.02, 0.0))
    np.testing.assert_array_equal(s[treads], 0.0)
    assert np.all(np.diff(h) >= 0.0)
    # The slope is the height's derivative, continuous at the treads (no kink to catch on), and
    # steepest halfway: π h / (2 run).
    np.testing.assert_allclose(s[1:-1], np.gradient(h, x)[1:-1], atol=2e-3)
    assert s.max() == pytest.approx(np.pi * 0.02 / (2 * 0.04), rel=1e-6)
    assert geo.slope(np.array([-0.02 + 1e-6, 0.02 - 1e-6])) == pytest.approx([0.0, 0.0], abs=1e-3)


def test_profile_samples_cut_a_rounded_riser_into_16_chords():
    xs = np.linspace(-0.3, 0.3, 61)  # 1 cm apart
    out = GEOMETRIES["step_rounded"].profile_x(xs)  # riser on [-2, 2] cm
    inside = out[np.abs(out) <= 0.02]
    np.testing.assert_allclose(inside, np.linspace(-0.02, 0.02, 17))
    np.testing.assert_array_equal(out[np.abs(out) > 0.02], xs[np.abs(xs) > 0.02 + 1e-9])
    assert GEOMETRIES["wave"].profile_x(xs) is xs  # no riser: the samples as given
    step = GEOMETRIES["step"]
    vertical = step.profile_x(xs)  # its edge: two points at x = 0, one on each tread
    edge = vertical[np.abs(vertical) < 0.005]
    np.testing.assert_array_equal(edge, [-1e-9, 0.0])
    assert step.height(edge).tolist() == [0.0, step.step_height_m]
    assert vertical.size == xs.size + 1 and np.all(np.diff(vertical) > 0)


@pytest.mark.parametrize("name", ["step", "step_rounded"])
def test_the_steps_task_frame_lies_in_its_treads(name):
    geo = GEOMETRIES[name]
    anchor, R = geo.task_frame(np.zeros(2))
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)  # not tilted by the riser's slope
    np.testing.assert_allclose(anchor, geo.point_world(np.zeros(2)))


def test_half_circle_is_a_circle_of_its_radius():
    geo = GEOMETRIES["half_circle"]
    r = geo.radius_m
    x = np.linspace(-0.24, 0.24, 97)
    z = geo.height(x)
    # The trough: a circle of radius r whose lowest point is the centre, axis along y at (0, r).
    np.testing.assert_allclose(x**2 + (z - r) ** 2, r**2, rtol=1e-12)
    assert np.all(z >= 0) and np.all(z <= r)
    np.testing.assert_allclose(geo.height(0.15), r - np.sqrt(r**2 - 0.15**2), rtol=1e-12)
    # The slope is dz/dx of that circle.
    np.testing.assert_allclose(geo.slope(x), x / np.sqrt(r**2 - x**2), rtol=1e-12)
    assert geo.half_extent_x_m < r  # the patch ends before the wall turns vertical


def test_wave_height_and_slope():
    geo = GEOMETRIES["wave"]
    a, lam = geo.amplitude_m, geo.wavelength_m
    x = np.linspace(-0.3, 0.3, 121)
    np.testing.assert_allclose(geo.height(x), a * np.sin(2 * np.pi * x / lam), atol=1e-15)
    k = 2 * np.pi / lam
    np.testing.assert_allclose(geo.slope(x), a * k * np.cos(k * x), atol=1e-15)
    np.testing.assert_allclose(geo.height([lam / 4, -lam / 4, lam / 2]), [a, -a, 0], atol=1e-15)


def test_flat_and_slope_heights_are_zero_in_the_surface_frame():
    for name in ("flat", "slope"):
        np.testing.assert_array_equal(GEOMETRIES[name].height(np.linspace(-0.3, 0.3, 7)), 0.0)


def test_positive_slope_raises_the_surface_towards_plus_x():
    """Documented convention: angle > 0 tilts about world y so that +x is higher.

    The point at u along the surface is at world height center + u·sin(angle) and world x
    center + u·cos(angle); the normal leans towards -x.
    """
    angle = np.deg2rad(15.0)
    geo = GEOMETRIES["slope"]
    p = geo.point_world(np.array([[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1]]))
    np.testing.assert_allclose(p[0], np.add(CENTER, [0.1 * np.cos(angle), 0, 0.1 * np.sin(angle)]))
    np.testing.assert_allclose(
        p[1], np.subtract(CENTER, [0.1 * np.cos(angle), 0, 0.1 * np.sin(angle)])
    )
    np.testing.assert_allclose(p[2], np.add(CENTER, [0, 0.1, 0]), atol=1e-15)  # y stays level
    n = geo.normal_world(np.array([0.0, 0.0]))
    np.testing.assert_allclose(n, [-np.sin(angle), 0.0, np.cos(angle)], atol=1e-15)
    # A negative angle lowers +x.
    assert GEOMETRIES["slope_negative"].point_world(np.array([0.1, 0.0]))[2] < CENTER[2]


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


# --- HoldController ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.mark.parametrize("push_n", [0.0, 10.0, 15.0])
def test_hold_torque_at_the_hold_pose_is_gravity_plus_the_push(robot, push_n):
    """At the hold pose at rest the impedance, damping and posture terms vanish:
    τ = g(q) + Jᵀ [push·n; 0] with n the tool z axis."""
    rng = np.random.default_rng(3)
    for q in (Q_READY, Q_READY + rng.uniform(-0.4, 0.4, N_JOINTS)):
        ctl = HoldController(robot, HoldConfig(push_n=push_n))
        dq = np.zeros(N_JOINTS)
        first = ctl.torque(q, dq)  # latches the hold pose
        tau = ctl.torque(q, dq)
        _, R = robot.tool_pose(q)
        J = robot.tool_jacobian(q)
        expected = robot.gravity(q) + J.T @ np.r_[push_n * R[:, 2], np.zeros(3)]
        np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(first, expected, rtol=0, atol=1e-9)


def test_hold_torque_pulls_back_a_tangential_displacement(robot):
    """Off the hold pose, the tangential impedance pushes the tool back (and not along n)."""
    ctl = HoldController(robot, HoldConfig(push_n=0.0, null_stiffness_nm_per_rad=0.0))
    q0 = Q_READY
    ctl.torque(q0, np.zeros(N_JOINTS))
    J = robot.tool_jacobian(q0)
    # A small joint step that moves the tool along world +x (tangent: n is about -z here).
    dq_x = np.linalg.pinv(J) @ np.array([1e-3, 0, 0, 0, 0, 0])
    q = q0 + dq_x
    tau = ctl.torque(q, np.zeros(N_JOINTS)) - robot.gravity(q)
    wrench = np.linalg.pinv(robot.tool_jacobian(q).T) @ tau  # (6,) the commanded wrench
    assert wrench[0] == pytest.approx(-ctl.config.stiffness_n_per_m * 1e-3, rel=0.02)
    assert abs(wrench[2]) < 0.05 * abs(wrench[0])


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
