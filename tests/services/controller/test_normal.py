"""The surface-normal estimate (services/controller/normal.py): the centre of pressure, the
contact's sliding velocity, n̂ following the friction-corrected force within its tilt limit,
learning μ, and what it does without contact or far above the task plane."""

import dataclasses
import math

import numpy as np
import pytest

from services.controller.config import ControllerConfig
from services.controller.normal import SurfaceNormal

CFG = ControllerConfig()
DT_S = 0.001
Z = [0.0, 0.0, 1.0]
HALF = (0.045, 0.035)


def estimate(config: ControllerConfig = CFG) -> SurfaceNormal:
    return SurfaceNormal(Z, HALF, config)


def test_the_centre_of_pressure_is_the_moment_over_the_force_within_the_footprint():
    est = estimate()
    # f = (0, 0, −10) at r = (0.02, −0.01, 0): m = r × f = (0.1, 0.2, 0).
    assert est.centre_of_pressure([0.0, 0.0, -10.0, 0.1, 0.2, 0.0]) == pytest.approx(
        [0.02, -0.01, 0.0]
    )
    assert est.centre_of_pressure([0.0, 0.0, -10.0, 5.0, -5.0, 0.0]) == [-0.045, -0.035, 0.0]
    assert est.centre_of_pressure([0.0, 0.0, -1.9, 0.1, 0.2, 0.0]) == [0.0, 0.0, 0.0]  # noise


def test_the_sliding_velocity_adds_the_spin_about_the_centre_of_pressure():
    est = estimate(dataclasses.replace(CFG, cop_filter_s=0.0))  # no filter: r at once
    wrench = [0.0, 0.0, -10.0, 0.1, 0.2, 0.0]  # r = (0.02, −0.01, 0) in the tool frame
    v = [0.01, 0.0, 0.0, 0.0, 0.0, 2.0]  # 1 cm/s along x, spinning 2 rad/s about z
    R = np.eye(3)
    np.testing.assert_allclose(
        est.sliding_velocity(DT_S, wrench, v, R), [0.01 + 0.02, 0.04, 0.0], atol=1e-15
    )
    # The filter: one step of dt / (τ + dt) towards the new centre of pressure.
    filtered = estimate()
    filtered.sliding_velocity(DT_S, wrench, v, R)
    a = DT_S / (CFG.cop_filter_s + DT_S)
    assert filtered.cop == pytest.approx([a * 0.02, a * -0.01, 0.0])


def press(est: SurfaceNormal, f_world, v_slide=(0.0, 0.0, 0.0), ticks=1, phase=1.0, far=0.0):
    for _ in range(ticks):
        f_n, mu = est.update(DT_S, list(f_world), list(v_slide), far, phase)
    return f_n, mu


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, float(np.dot(a, b)))))


def test_the_normal_follows_a_tilted_force_with_its_time_constant_up_to_the_tilt_limit():
    est = estimate()
    tilt = math.radians(10.0)
    f = [10.0 * math.sin(tilt), 0.0, 10.0 * math.cos(tilt)]
    f_n, _ = press(est, f)
    assert f_n == pytest.approx(10.0 * math.cos(tilt))  # along n̂ before the update
    press(est, f, ticks=round(CFG.n_filter_s / DT_S) - 1)
    assert angle_deg(est.n, f / np.linalg.norm(f)) == pytest.approx(10.0 * math.exp(-1), rel=0.02)
    press(est, f, ticks=2000)
    assert angle_deg(est.n, Z) == pytest.approx(10.0, abs=1e-6)
    # A force 60° off (an edge): n̂ stops at max_tilt_deg.
    steep = [10.0 * math.sin(math.radians(60.0)), 0.0, 10.0 * math.cos(math.radians(60.0))]
    press(est, steep, ticks=3000)
    assert angle_deg(est.n, Z) == pytest.approx(CFG.max_tilt_deg, abs=1e-6)
    assert np.linalg.norm(est.n) == pytest.approx(1.0)


def test_far_above_the_task_plane_a_force_teaches_nothing():
    est = estimate()
    before, mu0 = list(est.n), est.friction.mu
    _, mu = press(est, [8.0, 0.0, 6.0], v_slide=(0.05, 0.0, 0.0), ticks=500, far=1.0)
    assert est.n == before and mu == mu0


@pytest.mark.parametrize("relax_s", [0.5, 0.0])
def test_without_contact_the_normal_relaxes_to_the_tasks(relax_s):
    est = estimate(dataclasses.replace(CFG, n_relax_s=relax_s))
    est.n = [math.sin(0.3), 0.0, math.cos(0.3)]
    press(est, [0.0, 0.0, 0.5], ticks=500)  # 0.5 N: below contact_force_n
    if relax_s:
        chord = np.linalg.norm(np.subtract(est.n, Z)) / (2 * math.sin(0.15))
        assert chord == pytest.approx(math.exp(-0.5 / relax_s), rel=0.02)
    else:
        assert est.n == [math.sin(0.3), 0.0, math.cos(0.3)]


def test_sliding_with_friction_learns_mu_and_the_corrected_normal_stays_true():
    # 10 N pressing, friction μN = 4 N against a 5 cm/s slide along x: the measured force leans
    # 22° back from the surface normal. Once μ̂ ≈ 0.4 the correction puts n̂ back on the normal.
    est = estimate()
    mu_true, n_press, v = 0.4, 10.0, [0.05, 0.0, 0.0]
    f = [-mu_true * n_press, 0.0, n_press]
    _, mu = press(est, f, v_slide=v, ticks=5000)
    assert mu == pytest.approx(mu_true, abs=1e-3)
    assert angle_deg(est.n, Z) < 0.2
    # Before the pattern runs (phase 0) μ is not learned.
    fresh = estimate()
    _, mu = press(fresh, f, v_slide=v, ticks=100, phase=0.0)
    assert mu == CFG.friction_mu_init


def test_a_motion_along_the_normal_is_no_sliding():
    # Approaching at 5 cm/s along the normal with a lateral force: no friction sample, and n̂
    # follows the raw force (no correction along a sliding direction that is not one).
    est = estimate()
    _, mu = press(est, [3.0, 0.0, 10.0], v_slide=(0.0, 0.0, -0.05), ticks=300)
    assert mu == CFG.friction_mu_init
    assert np.dot(est.n, [1.0, 0.0, 0.0]) > 0.0
