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

Each is scaled by the velocity-source factor of the adaptation law (``k_src``). The per-tick
arithmetic is compiled (the ``*_k`` kernels, :mod:`jit`) over each source's state ``st`` and
parameters ``prm``; the classes call them on their own arrays, the controller's tick on views of
its buffers (:meth:`bind`).
"""

from __future__ import annotations

import numpy as np

from services.controller.config import ControllerConfig
from services.controller.jit import cross3, dot3, kernel, unit3
from services.controller.pid import PID, PID_PARAMS, pid_state_size, pid_update
from services.controller.vmp import VMP, vmp_eval_k

PATTERN_PARAMS = 15
"""prm of :class:`PatternSource`: anchor (3), the tangent axes (3, 2) row by row, the task's
normal (3), k_track_per_s, track_velocity_limit_m_s, far_approach_speed_m_s."""
FORCE_STATE = 1 + pid_state_size(1)  # the contact ramp, the force PID
FORCE_PARAMS = 5 + PID_PARAMS
"""prm of :class:`ForceSource`: contact_force_n, contact_ramp_s, force_velocity_limit_m_s,
approach_speed_m_s, far_approach_speed_m_s, then the PID's gains."""
DIRECTION_STATE = pid_state_size(3)
DIRECTION_PARAMS = 3 + PID_PARAMS  # the task's x axis, then the PID's gains
MOMENT_STATE = pid_state_size(2)
MOMENT_PARAMS = 2 + PID_PARAMS  # the target moments about x and y, then the PID's gains


def _bind(obj, st: np.ndarray, prm: np.ndarray, pid_at: tuple[int, int] | None) -> None:
    st[:] = obj.st
    prm[:] = obj.prm
    obj.st, obj.prm = st, prm
    if pid_at is not None:
        obj.pid.st, obj.pid.prm = st[pid_at[0] :], prm[pid_at[1] :]


@kernel
def far_blend(height_m: float, near_m: float) -> float:
    """How far into free air ``height_m`` above the task plane is: 0 up to ``near_m``, 1 from
    twice that, linear between."""
    return min(max((height_m - near_m) / near_m, 0.0), 1.0)


@kernel
def free_air_bound(slow_m_s: float, far: float, fast_m_s: float) -> float:
    """A speed bound that is ``slow_m_s`` near the surface and rises to ``fast_m_s`` (never
    below ``slow_m_s``) as ``far`` (:func:`far_blend`) goes from 0 to 1: the approach along
    the normal and the pull back onto the path."""
    fast = max(fast_m_s, slow_m_s)
    return slow_m_s + far * (fast - slow_m_s)


@kernel
def pattern_velocity_k(prm, y, p, k_src: float, free_air: float, out) -> None:
    """From the VMP's ``y`` (3, 2) (position, velocity, acceleration in the tangent axes):
    ``out`` (4, 3) = V_VMP, the pattern's own velocity, the path point and its acceleration,
    world (:meth:`PatternSource.velocity`)."""
    for r in range(3):
        a0, a1 = prm[3 + 2 * r], prm[4 + 2 * r]
        out[1, r] = a0 * y[1, 0] + a1 * y[1, 1]
        out[2, r] = prm[r] + (a0 * y[0, 0] + a1 * y[0, 1])
        out[3, r] = a0 * y[2, 0] + a1 * y[2, 1]
    z = prm[9:12]
    e0, e1, e2 = out[2, 0] - p[0], out[2, 1] - p[1], out[2, 2] - p[2]
    en = e0 * z[0] + e1 * z[1] + e2 * z[2]  # the normal is the force task's
    k = prm[12]
    t0, t1, t2 = k * (e0 - z[0] * en), k * (e1 - z[1] * en), k * (e2 - z[2] * en)
    limit = free_air_bound(prm[13], free_air, prm[14])
    n = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if n > limit:
        f = limit / n
        t0, t1, t2 = t0 * f, t1 * f, t2 * f
    out[0, 0] = out[1, 0] + k_src * t0
    out[0, 1] = out[1, 1] + k_src * t1
    out[0, 2] = out[1, 2] + k_src * t2


@kernel
def force_velocity_k(st, prm, f_target, f_measured, n, dt, k_src, far, may_integrate, out):
    """out (3,) = V_f (:meth:`ForceSource.velocity`); updates the contact ramp and the PID."""
    in_contact = f_measured >= prm[0]
    step = dt / prm[1]
    ramp = min(max(st[0] + (step if in_contact else -step), 0.0), 1.0)
    st[0] = ramp
    e = np.empty(1)
    e[0] = f_target - f_measured
    v = np.empty(1)
    pid_update(st[1:], prm[5:], e, v, dt, k_src, in_contact and may_integrate)
    approach = free_air_bound(prm[3], far, prm[4])
    bound = approach + ramp * (prm[2] - approach)
    c = -min(max(v[0], -bound), bound)
    out[0], out[1], out[2] = c * n[0], c * n[1], c * n[2]


@kernel
def direction_error_k(prm, R, n, out) -> None:
    """out (3,) = the direction error [rad] of the tool rotation ``R`` to the normal ``n``
    (:meth:`DirectionSource.error`)."""
    z = np.empty(3)
    x = np.empty(3)
    for r in range(3):
        z[r] = R[r, 2]
        x[r] = R[r, 0]
    xt = prm[0:3]
    d = dot3(xt, z)
    x_des = np.empty(3)
    x_des[0], x_des[1], x_des[2] = xt[0] - z[0] * d, xt[1] - z[1] * d, xt[2] - z[2] * d
    unit3(x_des)
    m = np.empty(3)
    m[0], m[1], m[2] = -n[0], -n[1], -n[2]
    tilt = np.empty(3)
    cross3(z, m, tilt)
    cross3(x, x_des, m)
    yaw = dot3(m, z)
    out[0] = tilt[0] + yaw * z[0]
    out[1] = tilt[1] + yaw * z[1]
    out[2] = tilt[2] + yaw * z[2]


@kernel
def direction_velocity_k(st, prm, R, n, dt: float, k_src: float, out) -> None:
    """out (3,) = V_r, world [rad/s] (:meth:`DirectionSource.velocity`)."""
    e = np.empty(3)
    direction_error_k(prm, R, n, e)
    pid_update(st, prm[3:], e, out, dt, k_src, True)


@kernel
def moment_velocity_k(st, prm, R, w, dt: float, k_src: float, out) -> None:
    """out (3,) = V_t, world [rad/s] (:meth:`MomentSource.velocity`)."""
    e = np.empty(2)
    e[0], e[1] = w[3] - prm[0], w[4] - prm[1]
    o = np.empty(2)
    pid_update(st, prm[2:], e, o, dt, k_src, True)
    for r in range(3):
        out[r] = R[r, 0] * o[0] + R[r, 1] * o[1]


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
        self.axes = np.array(R_world_task[:, :2], dtype=float)  # the tangent axes, (3, 2) world
        self.st = np.zeros(0)
        self.prm = np.array(
            [
                *np.asarray(anchor_world, dtype=float),
                *self.axes.ravel(),
                *np.asarray(R_world_task, dtype=float)[:, 2],
                config.k_track_per_s,
                config.track_velocity_limit_m_s,
                config.far_approach_speed_m_s,
            ]
        )
        self._track_limit = config.track_velocity_limit_m_s
        self._fast = config.far_approach_speed_m_s
        self.with_acceleration = config.feedforward_inertia > 0.0

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the parameters in ``prm`` (a view of the controller's buffer) from now on."""
        _bind(self, st, prm, None)

    def velocity(
        self, phase: float, rate: float, p: list[float], k_src: float, free_air: float
    ) -> tuple[list[float], list[float], np.ndarray, np.ndarray | None]:
        """``(V_VMP, the pattern's own velocity, the path point (3,), its acceleration)``.

        phase [loops], rate = d phase / dt [1/s], p the tool point (world), ``free_air`` the
        share of free air ((1 − contact ramp) · :func:`far_blend`) with which the pull back's
        bound blends up to the far approach speed. The pattern's velocity and acceleration (in
        the task's axes, (2,); None unless the inertia feed-forward is on) are returned for the
        feed-forward terms.
        """
        y = np.zeros((3, 2))
        vmp_eval_k(float(phase), float(rate), *self.vmp.kernel_args(), y, self.with_acceleration)
        out = np.empty((4, 3))
        pattern_velocity_k(self.prm, y, np.asarray(p, float), float(k_src), float(free_air), out)
        dduv = y[2].copy() if self.with_acceleration else None
        return out[0].tolist(), out[1].tolist(), out[2].copy(), dduv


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
        self.st = np.zeros(FORCE_STATE)
        self.prm = np.array(
            [
                c.contact_force_n,
                c.contact_ramp_s,
                c.force_velocity_limit_m_s,
                c.approach_speed_m_s,
                c.far_approach_speed_m_s,
                *self.pid.prm,
            ]
        )
        self.pid.st, self.pid.prm = self.st[1:], self.prm[5:]

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and parameters in ``st``, ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones (the PID's too)."""
        _bind(self, st, prm, (1, 5))

    @property
    def contact_ramp(self) -> float:
        """0 approaching … 1 in contact: blends the bound of V_f."""
        return float(self.st[0])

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
        out = np.empty(3)
        args = (float(f_target), float(f_measured), np.asarray(n, float), float(dt))
        force_velocity_k(self.st, self.prm, *args, float(k_src), float(far), may_integrate, out)
        return out.tolist()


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
        self.st = self.pid.st
        self.prm = np.array([*np.asarray(R_world_task, float)[:, 0], *self.pid.prm])
        self.pid.prm = self.prm[3:]

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and parameters in ``st``, ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones."""
        _bind(self, st, prm, (0, 3))

    def error(self, R, n: list[float]) -> list[float]:
        """The direction error (3,) [rad] of the tool rotation ``R`` (3, 3) to the normal n̂."""
        out = np.empty(3)
        direction_error_k(self.prm, np.asarray(R, float), np.asarray(n, float), out)
        return out.tolist()

    def velocity(self, R, n: list[float], dt: float, k_src: float) -> list:
        """V_r (3,) world [rad/s]."""
        out = np.empty(3)
        args = (np.asarray(R, float), np.asarray(n, float), float(dt), float(k_src))
        direction_velocity_k(self.st, self.prm, *args, out)
        return out.tolist()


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
        self.st = self.pid.st
        self.prm = np.array([*config.moment_target_nm, *self.pid.prm], dtype=float)
        self.pid.prm = self.prm[2:]

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and parameters in ``st``, ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones."""
        _bind(self, st, prm, (0, 2))

    def velocity(self, R, wrench: list[float], dt: float, k_src: float) -> list[float]:
        """V_t (3,) world [rad/s]: ``R`` the tool's rotation (3, 3) world (its x and y axes
        act), ``wrench`` the F/T reading (6,) tool frame."""
        out = np.empty(3)
        args = (np.asarray(R, float), np.asarray(wrench, float), float(dt), float(k_src))
        moment_velocity_k(self.st, self.prm, *args, out)
        return out.tolist()
