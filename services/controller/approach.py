"""The planned approach: from the pose the arm starts in to above the pattern's first point.

When the first state of a task finds the tool away from the start of the wiping (farther than
``approach_skip_m`` from the point ``approach_hover_m`` above the pattern's first point on the
task plane, or turned more than ``approach_skip_rad`` from the wiping orientation), the
controller plans a motion there before the force-impedance law starts (:func:`plan_approach`):

- the tool's position follows a VMP (:class:`~services.controller.vmp.VMP`, its elementary
  trajectory, no shape term) per segment, on a minimum-jerk phase (at rest at both ends); a
  tool below the hover height first rises along the task's normal (a via-point), so it does
  not sweep through the surface;
- its orientation turns along the geodesic to the wiping orientation (tool z into the surface,
  x along the task's x) on the whole approach's minimum-jerk phase;
- each segment's duration is the shortest that keeps the tool under ``approach_speed_max_m_s``
  and ``approach_rate_max_rad_s`` and every joint under ``approach_joint_speed_share`` of its
  velocity limit, the joint speeds estimated along the path by differential inverse kinematics
  from the start posture (at least ``approach_min_s``).

While approaching, the arm tracks the plan with the impedance law's gains (scaled by the
adaptation, as the wiping: a compliant mode makes it compliant) and the null space is damped
(:meth:`Approach.torque`); once the plan is done and the tool within ``approach_done_m`` of its
end (or ``approach_timeout_s`` after the plan ended), the force-impedance law starts from there:
the slow landing, the settling and the wiping follow as from any start above the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.pattern import pattern_uv
from common.robot import RobotModel
from common.task_spec import TaskSpec
from services.controller.config import ControllerConfig
from services.controller.dynamics import pinv_T_k, posture_k
from services.controller.vmp import VMP

_IK_SAMPLES = 40  # points of a segment the joint speeds are estimated at
_PEAK_RATE = 1.875  # peak of the minimum-jerk phase's rate, in units of 1 / duration


def min_jerk(tau: float) -> tuple[float, float]:
    """The minimum-jerk phase s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and ds/dτ at τ ∈ [0, 1] (clamped)."""
    t = min(max(tau, 0.0), 1.0)
    return t**3 * (10.0 + t * (-15.0 + 6.0 * t)), 30.0 * t * t * (1.0 - t) ** 2


def wiping_start(task: TaskSpec, hover_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(p (3,), R (3, 3))``: the tool pose ``hover_m`` above the pattern's first point on the
    task plane, z into the surface, x along the task's x."""
    R_t = task.R_world_task
    u, v = (float(c) for c in pattern_uv(task.pattern, task.size_m, 0.0))
    p = task.anchor_world + u * R_t[:, 0] + v * R_t[:, 1] + hover_m * R_t[:, 2]
    return p, R_t * np.array([1.0, -1.0, -1.0])


@dataclass
class Segment:
    """One straight stretch of the approach: a VMP from ``start`` to ``goal`` (3,) [m] over
    ``duration_s``, starting ``t0_s`` after the approach's start."""

    vmp: VMP
    start: np.ndarray
    goal: np.ndarray
    t0_s: float
    duration_s: float


@dataclass
class Approach:
    """A planned approach (:func:`plan_approach`); times relative to its start."""

    segments: list[Segment]
    R_start: np.ndarray  # (3, 3)
    axis_angle: np.ndarray  # (3,) world: R_goal = exp(axis_angle) R_start
    duration_s: float
    config: ControllerConfig
    via: bool  # the tool rises first

    @property
    def goal(self) -> np.ndarray:
        """Where the tool ends (3,) [m]."""
        return self.segments[-1].goal

    @property
    def distance_m(self) -> float:
        """The path's length [m]."""
        return float(sum(np.linalg.norm(s.goal - s.start) for s in self.segments))

    def reference(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(p (3,), v (3,), R (3, 3), ω (3,))``, world, at ``t_s`` after the start."""
        seg = self.segments[-1]
        for s in self.segments:
            if t_s < s.t0_s + s.duration_s:
                seg = s
                break
        x, rate = min_jerk((t_s - seg.t0_s) / seg.duration_s)
        y, dy = seg.vmp.evaluate(x, rate / seg.duration_s)
        a, a_rate = min_jerk(t_s / self.duration_s)
        R = pin.exp3(a * self.axis_angle) @ self.R_start
        return y, dy, R, self.axis_angle * (a_rate / self.duration_s)

    def torque(
        self,
        t_s: float,
        q: np.ndarray,
        dq: np.ndarray,
        J: np.ndarray,
        H: np.ndarray,
        nle: np.ndarray,
        scale: float,
        out: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The approach's torque at ``t_s`` into ``out`` (n,): the impedance on the plan's
        pose and twist, K and D the law's at adaptation factor ``scale`` (D with its floor,
        ``d_floor_fraction``), the pose error bounded as the law's, the null space damped.
        Returns ``(p_ref (3,), pose error (6,), the tool's twist (6,) world)``."""
        c = self.config
        p_d, v_d, R_d, w_d = self.reference(t_s)
        p, R = H[0:3, 3], H[0:3, 0:3]
        e = np.concatenate((p_d - p, pin.log3(R_d @ R.T)))
        for sl, bound in ((slice(0, 3), c.max_pose_error_m), (slice(3, 6), c.max_pose_error_rad)):
            n = float(np.linalg.norm(e[sl]))
            if n > bound:
                e[sl] *= bound / n
        v = J @ dq
        d = c.d_floor_fraction + (1.0 - c.d_floor_fraction) * scale
        k = np.repeat([c.k_trans_n_per_m * scale, c.k_rot_nm_per_rad * scale], 3)
        damp = np.repeat([c.d_trans_ns_per_m * d, c.d_rot_nms_per_rad * d], 3)
        F = k * e + damp * (np.concatenate((v_d, w_d)) - v)
        J_pinv_T = np.empty_like(J)
        pinv_T_k(J, c.pinv_damping, J_pinv_T)
        posture = np.empty(len(q))
        posture_k(q, dq, q, J, J_pinv_T, 0.0, c.null_damping_nms_per_rad, posture)
        out[:] = J.T @ F + nle + posture
        return p_d, e, v

    def done(self, t_s: float, p: np.ndarray) -> bool:
        """Whether the law takes over at ``t_s``: the plan is over and the tool within
        ``approach_done_m`` of its end, or ``approach_timeout_s`` has passed since."""
        if t_s < self.duration_s:
            return False
        near = float(np.linalg.norm(p - self.goal)) <= self.config.approach_done_m
        return near or t_s >= self.duration_s + self.config.approach_timeout_s

    def describe(self) -> str:
        """One line for the log."""
        via = ", rising first" if self.via else ""
        return (
            f"approach planned: {self.distance_m:.3f} m and "
            f"{np.linalg.norm(self.axis_angle):.2f} rad in {self.duration_s:.2f} s{via}"
        )


def _segment_joint_speed(
    model: RobotModel,
    q: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    R_a: np.ndarray,
    R_b: np.ndarray,
    limits: np.ndarray,
) -> tuple[float, np.ndarray]:
    """The largest |dq_i/ds| / limit_i along the straight path a → b (orientation R_a → R_b)
    by damped least squares from ``q``, and the posture at b."""
    rot = pin.log3(R_b @ R_a.T)
    worst, q = 0.0, np.array(q, float)
    lim = model.limits
    for k in range(1, _IK_SAMPLES + 1):
        s = k / _IK_SAMPLES
        p_t = a + s * (b - a)
        R_t = pin.exp3(s * rot) @ R_a
        q_prev = q.copy()
        for _ in range(3):  # a few Newton steps per sample: the path moves little between them
            p, R = model.tool_pose(q)
            J = model.tool_jacobian(q)
            err = np.concatenate((p_t - p, pin.log3(R_t @ R.T)))
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
            q = np.clip(q, lim.q_min, lim.q_max)
        worst = max(worst, float(np.max(np.abs(q - q_prev) * _IK_SAMPLES / limits)))
    return worst, q


def plan_approach(
    model: RobotModel, q: np.ndarray, task: TaskSpec, config: ControllerConfig
) -> Approach | None:
    """The approach from joints ``q`` to above the task's first point, or None if the tool is
    already there (module docstring)."""
    c = config
    p0, R0 = model.tool_pose(q)
    p_goal, R_goal = wiping_start(task, c.approach_hover_m)
    n = task.R_world_task[:, 2]
    height = float((p0 - task.anchor_world) @ n)
    hover = float((p_goal - task.anchor_world) @ n)
    lateral = p0 - p_goal - ((p0 - p_goal) @ n) * n
    angle = float(np.linalg.norm(pin.log3(R_goal @ R0.T)))
    if (
        np.linalg.norm(lateral) <= c.approach_skip_m
        and -c.approach_skip_m <= height <= hover + c.approach_skip_m
        and angle <= c.approach_skip_rad
    ):
        return None
    points = [p0]
    if height < hover:  # rise to the hover height first, along the task's normal
        points.append(p0 + (hover - height) * n)
    points.append(p_goal)
    axis_angle = pin.log3(R_goal @ R0.T)
    dq_max = c.approach_joint_speed_share * model.limits.dq_max
    segments, t0, q_k = [], 0.0, np.asarray(q, float)
    n_seg = len(points) - 1
    for i in range(n_seg):
        a, b = points[i], points[i + 1]
        # The orientation turns over the whole approach; per segment, its share of the angle.
        R_a = pin.exp3(axis_angle * (i / n_seg)) @ R0
        R_b = pin.exp3(axis_angle * ((i + 1) / n_seg)) @ R0
        joint, q_k = _segment_joint_speed(model, q_k, a, b, R_a, R_b, dq_max)
        dist = float(np.linalg.norm(b - a))
        duration = max(
            c.approach_min_s,
            _PEAK_RATE * dist / c.approach_speed_max_m_s,
            _PEAK_RATE * angle / n_seg / c.approach_rate_max_rad_s,
            _PEAK_RATE * joint,
        )
        vmp = VMP(3, n_kernels=2)
        vmp.insert_via_point(0.0, a)
        vmp.insert_via_point(1.0, b)
        segments.append(Segment(vmp, a, b, t0, duration))
        t0 += duration
    # The orientation's phase spans the whole approach: at least as slow as its segments allow.
    total = max(t0, _PEAK_RATE * angle / c.approach_rate_max_rad_s)
    if total > t0:
        scale = total / t0
        for s in segments:
            s.t0_s *= scale
            s.duration_s *= scale
    return Approach(segments, R0, axis_angle, total, c, via=n_seg > 1)


__all__ = ["Approach", "min_jerk", "plan_approach", "wiping_start"]
