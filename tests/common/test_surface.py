"""common.surface: the surfaces' geometry (heights, normals, the task frame)."""

from __future__ import annotations

import numpy as np
import pytest

from common.surface import SHAPES, SurfaceGeometry

CENTER = (0.5, 0.0, 0.2)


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
