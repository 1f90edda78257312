"""The paper's velocity sources, V_d = V_VMP + V_f + V_r + V_t (world frame, at the tool point).

- :class:`PatternSource`, V_VMP: the VMP pattern's velocity in the task's tangent plane, plus a
  proportional pull back onto the path (``k_track_per_s``) so that a displaced tool returns to
  the pattern;
- :class:`ForceSource`, V_f = −PID_f(F_d − f·n̂)·n̂: presses along the surface-normal estimate
  to track the target force profile;
- :class:`DirectionSource`, V_r = PID_r(z_tool × (−n̂) + yaw error): turns the tool's z onto −n̂
  so the force is applied perpendicular to the surface;
- :class:`MomentSource`, V_t = R·PID_t(m_xy − τ_d): yields to contact moments about the tool's
  x and y axes.

Each is scaled by the velocity-source factor of the adaptation law (``k_src``). Vectors are
Python lists of floats (the 1 kHz path: numpy's per-call cost exceeds the arithmetic of three
components); matrix products stay numpy, whose kernels round differently from a Python sum.
"""

from __future__ import annotations

import numpy as np

from common.spatial import cross3_list, dot3, norm3, unit3
from services.controller.config import ControllerConfig
from services.controller.pid import PID
from services.controller.vmp import VMP


def far_blend(height_m: float, near_m: float) -> float:
    """How far into free air ``height_m`` above the task plane is: 0 up to ``near_m``, 1 from
    twice that, linear between."""
    return min(max((height_m - near_m) / near_m, 0.0), 1.0)


def free_air_bound(slow_m_s: float, far: float, fast_m_s: float) -> float:
    """A speed bound that is ``slow_m_s`` near the surface and rises to ``fast_m_s`` (never
    below ``slow_m_s``) as ``far`` (:func:`far_blend`) goes from 0 to 1: the approach along
    the normal and the pull back onto the path."""
    fast = max(fast_m_s, slow_m_s)
    return slow_m_s + far * (fast - slow_m_s)


class PatternSource:
    """V_VMP: the pattern's velocity in the tangent plane, and the pull back onto its path.

    vmp: the pattern as a 2-D VMP over the task's tangent axes (x, y of ``R_world_task``);
    anchor_world (3,), R_world_task (3, 3): the task frame (its z the outward normal).
    """

    def __init__(
        self,
        vmp: VMP,
        anchor_world: np.ndarray,
        R_world_task: np.ndarray,
        config: ControllerConfig,
    ) -> None:
        self.vmp = vmp
        self._anchor = anchor_world
        self.axes = R_world_task[:, :2]  # the tangent plane's axes, (3, 2) world
        self._normal = R_world_task[:, 2].tolist()
        self._k_track = config.k_track_per_s
        self._track_limit = config.track_velocity_limit_m_s
        self._fast = config.far_approach_speed_m_s
        self.with_acceleration = config.feedforward_inertia > 0.0

    def track_limit(self, free_air: float) -> float:
        """Bound of the pull back [m/s]: ``track_velocity_limit_m_s`` in contact, blending up to
        the far approach speed with ``free_air`` ((1 − contact ramp) · :func:`far_blend`), so
        a tall surface is never wiped at the free-air speed."""
        return free_air_bound(self._track_limit, free_air, self._fast)

    def velocity(
        self, phase: float, rate: float, p: list[float], k_src: float, free_air: float
    ) -> tuple[list[float], list[float], np.ndarray, np.ndarray | None]:
        """``(V_VMP, the pattern's own velocity, the path point (3,), its acceleration)``.

        phase [loops], rate = d phase / dt [1/s], p the tool point (world), ``free_air`` as in
        :meth:`track_limit`. The pattern's velocity and acceleration (in the task's axes, (2,);
        None unless the inertia feed-forward is on) are returned for the feed-forward terms.
        """
        if self.with_acceleration:
            uv, duv, dduv = self.vmp.evaluate_with_acceleration(phase, rate)
        else:
            (uv, duv), dduv = self.vmp.evaluate(phase, rate), None
        axes = self.axes
        v_pattern = axes.dot(duv).tolist()
        p_path = self._anchor + axes.dot(uv)
        pp = p_path.tolist()
        z = self._normal
        e = [pp[0] - p[0], pp[1] - p[1], pp[2] - p[2]]
        en = dot3(e, z)  # the normal is the force task's
        k = self._k_track
        v_track = [k * (e[0] - z[0] * en), k * (e[1] - z[1] * en), k * (e[2] - z[2] * en)]
        limit = self.track_limit(free_air)
        n = norm3(v_track)
        if n > limit:
            f = limit / n
            v_track = [v_track[0] * f, v_track[1] * f, v_track[2] * f]
        v = [
            v_pattern[0] + k_src * v_track[0],
            v_pattern[1] + k_src * v_track[1],
            v_pattern[2] + k_src * v_track[2],
        ]
        return v, v_pattern, p_path, dduv


class ForceSource:
    """V_f = −clamp(PID_f(F_d − f·n̂), bound)·n̂: pressing harder means moving along −n̂.

    Before contact the force error only says "go down": the integral would wind up over the
    whole approach and kick at the landing, so it integrates in contact only (and, if the
    caller says so, not in recovery). The bound of V_f rises from the approach speed to
    ``force_velocity_limit_m_s`` over ``contact_ramp_s`` once in contact (and falls back the
    same way without it), so it never steps; far above the task plane the approach is faster.
    """

    def __init__(self, config: ControllerConfig) -> None:
        c = config
        self.pid = PID(
            c.kp_force,
            c.ki_force,
            c.kd_force,
            dim=1,
            derivative_tau_s=c.pid_derivative_filter_s,
            integral_limit=c.force_integral_limit_ns,
            output_limit=c.force_velocity_limit_m_s,
        )
        self._contact_n = c.contact_force_n
        self._ramp_s = c.contact_ramp_s
        self._limit = c.force_velocity_limit_m_s
        self._approach = c.approach_speed_m_s
        self._fast = c.far_approach_speed_m_s
        self.contact_ramp = 0.0  # 0 approaching … 1 in contact: blends the bound of V_f

    def velocity(
        self,
        f_target: float,
        f_measured: float,
        n: list[float],
        dt: float,
        k_src: float,
        far: float,
        may_integrate: bool,
    ) -> list[float]:
        """V_f (3,) for target and measured force along ``n`` (unit, world) [N]; ``far`` from
        :func:`far_blend`; ``may_integrate`` False holds the integral even in contact."""
        in_contact = f_measured >= self._contact_n
        step = dt / self._ramp_s
        ramp = min(max(self.contact_ramp + (step if in_contact else -step), 0.0), 1.0)
        self.contact_ramp = ramp
        v = self.pid.update1(f_target - f_measured, dt, k_src, in_contact and may_integrate)
        approach = free_air_bound(self._approach, far, self._fast)
        bound = approach + ramp * (self._limit - approach)
        c = -min(max(v, -bound), bound)
        return [c * n[0], c * n[1], c * n[2]]


class DirectionSource:
    """V_r: turns the tool's z onto −n̂ (rotation vector z × z_d, |·| the sine of the angle) and
    keeps its x on the task's x about z.

    Without the yaw term, tilting back and forth while circling on a curved surface turns the
    tool about z a little every loop (the holonomy of the tilts) until the wrist runs out of
    range.
    """

    def __init__(self, R_world_task: np.ndarray, config: ControllerConfig) -> None:
        c = config
        self.pid = PID(
            c.kp_dir,
            c.ki_dir,
            c.kd_dir,
            dim=3,
            derivative_tau_s=c.pid_derivative_filter_s,
            integral_limit=c.dir_integral_limit_rad_s,
            output_limit=c.dir_velocity_limit_rad_s,
        )
        self._x_task = R_world_task[:, 0].tolist()

    def error(self, R: list[list[float]], n: list[float]) -> list[float]:
        """The direction error (3,) [rad] of the tool rotation ``R`` (rows) to the normal n̂."""
        z = [R[0][2], R[1][2], R[2][2]]
        x = [R[0][0], R[1][0], R[2][0]]
        xt = self._x_task
        d = dot3(xt, z)
        x_des = unit3([xt[0] - z[0] * d, xt[1] - z[1] * d, xt[2] - z[2] * d])
        tilt = cross3_list(z, [-n[0], -n[1], -n[2]])
        yaw = dot3(cross3_list(x, x_des), z)
        return [tilt[0] + yaw * z[0], tilt[1] + yaw * z[1], tilt[2] + yaw * z[2]]

    def velocity(self, R: list[list[float]], n: list[float], dt: float, k_src: float) -> list:
        """V_r (3,) world [rad/s]."""
        return self.pid.update_list(self.error(R, n), dt, k_src)


class MomentSource:
    """V_t = R_xy·PID_t(m_xy − τ_d): yield to the contact moments about the tool's x and y."""

    def __init__(self, config: ControllerConfig) -> None:
        c = config
        self.pid = PID(
            c.kp_torque,
            c.ki_torque,
            c.kd_torque,
            dim=2,
            derivative_tau_s=c.pid_derivative_filter_s,
            integral_limit=c.torque_integral_limit_nms,
            output_limit=c.torque_velocity_limit_rad_s,
        )
        self._target = list(config.moment_target_nm)

    def velocity(
        self, R_xy: np.ndarray, wrench: list[float], dt: float, k_src: float
    ) -> list[float]:
        """V_t (3,) world [rad/s]: ``R_xy`` the tool's x and y axes (3, 2) world, ``wrench`` the
        F/T reading (6,) tool frame."""
        e = [wrench[3] - self._target[0], wrench[4] - self._target[1]]
        return R_xy.dot(np.array(self.pid.update_list(e, dt, k_src))).tolist()
