"""The Via-points Movement Primitive: fit, derivatives, via-points, translation, periodicity."""

import numpy as np
import pytest

from common.errors import ConfigError
from common.pattern import PATTERNS, pattern_uv
from services.controller.vmp import VMP

K = 40  # kernels, as the controller's default ``vmp_kernels``
X_FIT = np.linspace(0.0, 1.0, 8 * K, endpoint=False)  # the controller's demonstration phases
X_EVAL = np.linspace(0.0, 1.0, 4001)  # dense: between the fitted samples too
FD_H = 1e-6  # finite-difference step in phase


def pattern_vmp(pattern: str, size_m: float = 0.1) -> VMP:
    """A periodic VMP fitted to one loop of ``pattern``, as the controller builds it."""
    uv = pattern_uv(pattern, size_m, 2.0 * np.pi * X_FIT)  # (N, 2)
    return VMP(2, n_kernels=K, periodic=True).fit(X_FIT, uv)


def open_vmp() -> VMP:
    """A non-periodic VMP fitted to a smooth open demonstration from (0, 0) to (0.2, 0.1)."""
    x = np.linspace(0.0, 1.0, 200)
    y = np.stack([0.2 * x + 0.03 * np.sin(3.0 * np.pi * x), 0.1 * x**2], axis=-1)  # (N, 2)
    return VMP(2, n_kernels=20).fit(x, y)


def central_difference(vmp: VMP, x: np.ndarray) -> np.ndarray:
    """dy/dx by central differences, (N, dim)."""
    return (vmp.position(x + FD_H) - vmp.position(x - FD_H)) / (2.0 * FD_H)


# --- fit --------------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", [p for p in PATTERNS if p != "zigzag"])
@pytest.mark.parametrize("size_m", [0.01, 0.1, 0.3])
def test_vmp_reproduces_the_smooth_patterns(pattern, size_m):
    vmp = pattern_vmp(pattern, size_m)
    err = vmp.position(X_EVAL) - pattern_uv(pattern, size_m, 2.0 * np.pi * X_EVAL)  # (N, 2)
    assert np.linalg.norm(err, axis=1).max() < 1e-6


@pytest.mark.parametrize("size_m", [0.01, 0.1])
def test_vmp_smooths_the_zigzag_corners_by_less_than_5_mm(size_m):
    vmp = pattern_vmp("zigzag", size_m)
    err = vmp.position(X_EVAL) - pattern_uv("zigzag", size_m, 2.0 * np.pi * X_EVAL)
    assert np.linalg.norm(err, axis=1).max() < 5e-3


def test_open_vmp_reproduces_its_demonstration_and_pins_its_ends_by_via_points():
    vmp = open_vmp()
    x = np.linspace(0.0, 1.0, 200)
    y = np.stack([0.2 * x + 0.03 * np.sin(3.0 * np.pi * x), 0.1 * x**2], axis=-1)
    assert np.linalg.norm(vmp.position(x) - y, axis=1).max() < 5e-4
    # f is a least-squares fit, so y(0) and y(1) are the demonstration's ends only to the fit
    # accuracy; via-points at the ends make them exact.
    vmp.insert_via_point(0.0, y[0])
    vmp.insert_via_point(1.0, y[-1])
    np.testing.assert_allclose(vmp.position(np.array([0.0, 1.0])), y[[0, -1]], atol=1e-12)


def test_open_vmp_holds_its_ends_outside_the_phase_range():
    vmp = open_vmp()
    np.testing.assert_array_equal(vmp.position(-0.5), vmp.position(0.0))
    np.testing.assert_array_equal(vmp.position(1.5), vmp.position(1.0))


# --- velocity ---------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", PATTERNS)
def test_periodic_velocity_is_the_derivative_of_position(pattern):
    vmp = pattern_vmp(pattern)
    x = np.linspace(0.0, 1.0, 97)  # includes the wrap at 0 and 1
    dy_dx = central_difference(vmp, x)
    np.testing.assert_allclose(vmp.velocity(x, 1.0), dy_dx, atol=1e-6 * np.abs(dy_dx).max())


def test_open_velocity_is_the_derivative_of_position():
    vmp = open_vmp()
    x = np.linspace(0.01, 0.99, 97)
    dy_dx = central_difference(vmp, x)
    np.testing.assert_allclose(vmp.velocity(x, 1.0), dy_dx, atol=1e-6 * np.abs(dy_dx).max())


@pytest.mark.parametrize("pattern", PATTERNS)
def test_periodic_acceleration_is_the_derivative_of_velocity(pattern):
    vmp = pattern_vmp(pattern)
    x = np.linspace(0.0, 1.0, 97)  # includes the wrap at 0 and 1
    d2y = (vmp.velocity(x + FD_H, 1.0) - vmp.velocity(x - FD_H, 1.0)) / (2.0 * FD_H)
    np.testing.assert_allclose(vmp.acceleration(x, 1.0), d2y, atol=1e-5 * np.abs(d2y).max())


def test_open_acceleration_is_the_derivative_of_velocity_between_the_knots():
    vmp = open_vmp()
    x = np.linspace(0.01, 0.99, 97)  # h is linear between its only knots, 0 and 1
    d2y = (vmp.velocity(x + FD_H, 1.0) - vmp.velocity(x - FD_H, 1.0)) / (2.0 * FD_H)
    np.testing.assert_allclose(vmp.acceleration(x, 1.0), d2y, atol=1e-5 * np.abs(d2y).max())


def test_acceleration_scales_with_the_square_of_the_phase_rate():
    vmp = pattern_vmp("zigzag")
    x = np.linspace(0.0, 1.0, 50)
    np.testing.assert_allclose(
        vmp.acceleration(x, 0.25), vmp.acceleration(x, 1.0) / 16.0, rtol=1e-12
    )


def test_circle_acceleration_is_centripetal():
    # |d²y/dx²| = (2π)²·r for a circle of radius r once per unit phase, pointing at the centre.
    vmp = pattern_vmp("circle", 0.1)
    acc = vmp.acceleration(X_EVAL, 1.0)
    np.testing.assert_allclose(np.linalg.norm(acc, axis=1), (2 * np.pi) ** 2 * 0.05, rtol=1e-4)
    pos = vmp.position(X_EVAL)
    cos = np.sum(acc * -pos, axis=1) / (np.linalg.norm(acc, axis=1) * np.linalg.norm(pos, axis=1))
    assert cos.min() > 0.9999


def test_velocity_scales_with_the_phase_rate():
    vmp = pattern_vmp("figure8")
    x = np.linspace(0.0, 1.0, 50)
    period_s = 4.0
    np.testing.assert_allclose(
        vmp.velocity(x, 1.0 / period_s), vmp.velocity(x, 1.0) / period_s, rtol=1e-12
    )


def test_circle_speed_is_its_circumference_per_period():
    # A circle of diameter d traversed once per unit phase: |dy/dx| = π·d everywhere.
    vmp = pattern_vmp("circle", 0.1)
    speed = np.linalg.norm(vmp.velocity(X_EVAL, 1.0), axis=1)
    np.testing.assert_allclose(speed, np.pi * 0.1, rtol=1e-6)


# --- via-points -------------------------------------------------------------------------------


def test_via_point_is_passed_exactly():
    vmp = pattern_vmp("circle")
    x_v = 0.37
    y_v = vmp.position(x_v)[0] + np.array([0.004, -0.003])
    vmp.insert_via_point(x_v, y_v)
    np.testing.assert_allclose(vmp.position(x_v)[0], y_v, atol=1e-12)


def test_via_point_changes_the_trajectory_by_a_tent_at_most_its_offset():
    # h is piecewise linear through the knots: the change is δ at x_v, fading linearly to 0 at
    # the neighbouring knots (here the start and goal); the learned shape f is untouched.
    vmp = pattern_vmp("figure8")
    before = vmp.position(X_EVAL)
    x_v, delta = 0.37, np.array([0.004, -0.003])
    vmp.insert_via_point(x_v, vmp.position(x_v)[0] + delta)
    change = vmp.position(X_EVAL) - before  # (N, 2)
    tent = np.where(X_EVAL <= x_v, X_EVAL / x_v, (1.0 - X_EVAL) / (1.0 - x_v))  # (N,)
    np.testing.assert_allclose(change, tent[:, None] * delta, atol=1e-12)
    assert np.linalg.norm(change, axis=1).max() <= np.linalg.norm(delta) * (1 + 1e-9)


def test_via_point_only_changes_the_segment_between_its_neighbouring_knots():
    vmp = pattern_vmp("circle")
    for x_k in (0.3, 0.5):  # knots on the path: no change by themselves
        vmp.insert_via_point(x_k, vmp.position(x_k)[0])
    before = vmp.position(X_EVAL)
    np.testing.assert_allclose(before, pattern_vmp("circle").position(X_EVAL), atol=1e-12)
    vmp.insert_via_point(0.4, vmp.position(0.4)[0] + np.array([0.005, 0.005]))
    change = np.linalg.norm(vmp.position(X_EVAL) - before, axis=1)
    outside = (X_EVAL <= 0.3) | (X_EVAL >= 0.5)
    assert change[outside].max() < 1e-12
    assert change.max() == pytest.approx(np.sqrt(2) * 0.005, rel=1e-9)


def test_via_point_at_a_knot_replaces_it():
    vmp = pattern_vmp("line")
    vmp.insert_via_point(0.4, np.array([0.01, 0.01]))
    vmp.insert_via_point(0.4, np.array([0.02, -0.01]))
    assert len(vmp.h_x) == 3
    np.testing.assert_allclose(vmp.position(0.4)[0], [0.02, -0.01], atol=1e-12)


@pytest.mark.parametrize("x_v", [0.0, 1.0])
def test_periodic_via_point_at_an_end_moves_both_ends(x_v):
    vmp = pattern_vmp("figure8")
    y_v = np.array([0.01, 0.02])
    vmp.insert_via_point(x_v, y_v)
    np.testing.assert_allclose(vmp.position(0.0)[0], y_v, atol=1e-12)
    np.testing.assert_allclose(vmp.position(1.0 - 1e-12)[0], y_v, atol=1e-9)


def test_open_via_point_at_the_start_keeps_the_goal():
    vmp = open_vmp()
    goal = vmp.position(1.0)[0]
    vmp.insert_via_point(0.0, np.array([-0.05, 0.02]))
    np.testing.assert_allclose(vmp.position(0.0)[0], [-0.05, 0.02], atol=1e-12)
    np.testing.assert_allclose(vmp.position(1.0)[0], goal, atol=1e-12)


def test_open_velocity_is_the_derivative_of_position_after_a_via_point():
    vmp = open_vmp()
    vmp.insert_via_point(0.5, vmp.position(0.5)[0] + np.array([0.01, -0.02]))
    x = np.concatenate([np.linspace(0.01, 0.49, 40), np.linspace(0.51, 0.99, 40)])  # off the knot
    dy_dx = central_difference(vmp, x)
    np.testing.assert_allclose(vmp.velocity(x, 1.0), dy_dx, atol=1e-6 * np.abs(dy_dx).max())


# --- translation, periodicity -----------------------------------------------------------------


@pytest.mark.parametrize("make", [lambda: pattern_vmp("zigzag"), open_vmp], ids=["loop", "open"])
def test_translate_moves_every_point_by_the_offset(make):
    vmp = make()
    before, v_before = vmp.position(X_EVAL), vmp.velocity(X_EVAL, 1.0)
    offset = np.array([0.03, -0.07])
    vmp.translate(offset)
    np.testing.assert_allclose(vmp.position(X_EVAL), before + offset, atol=1e-15)
    np.testing.assert_allclose(vmp.velocity(X_EVAL, 1.0), v_before, atol=1e-15)


@pytest.mark.parametrize("pattern", PATTERNS)
def test_periodic_vmp_has_period_one(pattern):
    vmp = pattern_vmp(pattern)
    x = np.linspace(0.0, 1.0, 101)
    for k in (1, 2, -3):
        np.testing.assert_allclose(vmp.position(x + k), vmp.position(x), atol=1e-12)
        np.testing.assert_allclose(vmp.velocity(x + k, 1.0), vmp.velocity(x, 1.0), atol=1e-9)
    # Continuous across the wrap, not only equal at integer shifts.
    np.testing.assert_allclose(vmp.position(1.0 - 1e-9), vmp.position(0.0), atol=1e-9)


def test_periodic_vmp_stays_periodic_after_an_interior_via_point():
    vmp = pattern_vmp("circle")
    vmp.insert_via_point(0.6, vmp.position(0.6)[0] + np.array([0.01, 0.0]))
    x = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(vmp.position(x + 1.0), vmp.position(x), atol=1e-12)
    np.testing.assert_allclose(vmp.position(1.0 - 1e-9), vmp.position(0.0), atol=1e-9)


# --- configuration ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"dim": 0},
        {"dim": 2, "n_kernels": 1},
        {"dim": 2, "width": 0.0},
        {"dim": 2, "width": -1.0},
        {"dim": 2, "width": float("nan")},
        {"dim": 2, "ridge": -1e-3},
    ],
    ids=["dim", "n_kernels", "width0", "width_neg", "width_nan", "ridge"],
)
def test_bad_vmp_config_raises_config_error(kwargs):
    with pytest.raises(ConfigError):
        VMP(**kwargs)


@pytest.mark.parametrize("periodic", [True, False])
def test_the_one_phase_evaluation_equals_position_velocity_and_acceleration(periodic):
    x = np.linspace(0.0, 1.0, 200, endpoint=periodic)
    y = np.stack([np.sin(2 * np.pi * x), np.cos(4 * np.pi * x) * x], axis=1)
    vmp = VMP(2, n_kernels=25, periodic=periodic).fit(x, y)
    vmp.insert_via_point(0.37, np.array([0.2, -0.1]))
    for phase in (0.0, 0.1, 0.37, 0.5, 0.99, 1.3, -0.2):
        pos, vel = vmp.evaluate(phase, 0.25)
        np.testing.assert_allclose(pos, vmp.position(phase)[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(vel, vmp.velocity(phase, 0.25)[0], rtol=0, atol=1e-12)
        pos2, vel2, acc = vmp.evaluate_with_acceleration(phase, 0.25)
        np.testing.assert_array_equal(pos2, pos)
        np.testing.assert_array_equal(vel2, vel)
        np.testing.assert_allclose(acc, vmp.acceleration(phase, 0.25)[0], rtol=0, atol=1e-10)


@pytest.mark.parametrize("make", [lambda: pattern_vmp("circle"), open_vmp])
def test_the_packed_vmp_unpacks_to_its_kernel_arguments_and_follows_its_changes(make):
    from services.controller.vmp import vmp_unpack_k

    vmp = make()
    for change in (None, lambda v: v.insert_via_point(0.3, [0.01, -0.02])):
        if change is not None:
            change(vmp)
        unpacked = vmp_unpack_k(vmp.packed())
        for got, want in zip(unpacked, vmp.kernel_args(), strict=True):
            np.testing.assert_array_equal(got, want)
        assert vmp.packed() is vmp.packed()  # rebuilt only after a change
