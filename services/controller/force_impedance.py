"""The adaptive force-impedance controller (paper, "Adaptive Force Impedance Control").

One tick (:meth:`ForceImpedanceController.step`) composes the paper's rules, each in a module of
its own:

- :mod:`dynamics`: the tool's pose and Jacobian (Pinocchio), the null-space posture and the
  inverse dynamics τ = Jᵀ F_m + C q̇ + g + N τ_null;
- :mod:`normal`: the surface-normal estimate n̂ from the measured force corrected for friction,
  with the online friction regression of :mod:`friction`;
- :mod:`sources`: the velocity sources V_VMP (the pattern, :mod:`vmp`, with the pull back onto
  its path), V_f (force PID along n̂), V_r (direction PID), V_t (moment PID);
- :mod:`impedance`: the impedance law F_m = K_c e_x + D_c e_v + M_c ė_v on the reference pose
  integrated from V_d = V_VMP + V_f + V_r + V_t, its gain schedule, the press limit, the ramp
  hold and the workspace bound;
- :mod:`adaptive`: the adaptation laws that scale every adaptable parameter (K_c, D_c, M_c, the
  PID gains and the pattern speed), switched by the supervisor's modes.

Every gain is a field of :class:`~services.controller.config.ControllerConfig`.

Two feed-forward terms of the pattern can be switched on (``feedforward_inertia``,
``feedforward_friction``; off by default, the shipped models describe the controller without
them): its acceleration through the arm's mass matrix, τ += M(q) J⁺ a_VMP, and the estimated
sliding friction along its velocity, F_m += μ̂ N v̂_VMP. Without them the impedance needs a pose
error to turn the arm at a stroke's end and to drag the sponge against friction; both errors
flip at every reversal of a zigzag, and the arm's coupled inertia turns them into a dip or a
lift of the sponge (about 1 N of force error at each corner, ``docs/controller.md``).

The tick works on Python floats where vectors have three or six components and keeps numpy
(``ndarray.dot``, the kernels of ``@``) for the matrix products: the same operations in the
same order as the array code it replaced, so the same torques to the bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.errors import ConfigError
from common.pattern import pattern_uv
from common.robot import RobotModel
from common.spatial import dot3
from services.controller.adaptive import AdaptationLaw, adaptation_scales
from services.controller.config import ControllerConfig
from services.controller.dynamics import ArmDynamics
from services.controller.friction import FrictionEstimator, sliding_force
from services.controller.impedance import (
    ImpedanceGains,
    ReferencePose,
    VelocityErrorRate,
    hold_pressing_on_ramp,
    limit_pressing,
    workspace_pull,
    wrench,
)
from services.controller.normal import SurfaceNormal
from services.controller.sources import (
    DirectionSource,
    ForceSource,
    MomentSource,
    PatternSource,
    far_blend,
)
from services.controller.vmp import VMP

CONTROLLERS = ("adaptive", "fixed_stiff", "fixed_compliant")

DEFAULT_CONFIG = ControllerConfig()

MAX_ELAPSED_TICKS = DEFAULT_CONFIG.max_elapsed_ticks
"""The default of ``ControllerConfig.max_elapsed_ticks``: the longest time one ``step``
integrates over, in control periods."""

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class TaskSpec:
    """The wiping task as the controller uses it (from a ``Task`` message).

    anchor_world: (3,) pattern centre on the surface [m]; R_world_task: (3, 3) tangent plane
    axes x, y and outward normal z.
    """

    pattern: str
    size_m: float
    period_s: float
    force_n: float
    force_amplitude_n: float
    settle_s: float
    anchor_world: np.ndarray
    R_world_task: np.ndarray

    def target_force_n(self, phase: float) -> float:
        """F_d at pattern phase ``phase`` [loops]: force_n − amplitude·sin(2π·phase)."""
        return self.force_n - self.force_amplitude_n * math.sin(_TWO_PI * phase)


@dataclass(slots=True)
class Output:
    """What one tick computed: the torque and the telemetry fields."""

    tau: np.ndarray  # (7,) [N·m]
    phase: float
    f_target_n: float
    f_measured_n: float
    n_target_world: np.ndarray  # (3,)
    v_tool: np.ndarray  # (6,) tool frame
    p_ref_world: np.ndarray  # (3,)
    p_path_world: np.ndarray  # (3,)
    pose_error: np.ndarray  # (6,)
    stiffness_scale: float
    k_trans_n_per_m: float
    kp_force: float
    friction_mu: float


def fit_pattern(task: TaskSpec, config: ControllerConfig) -> VMP:
    """The task's pattern as a periodic 2-D VMP over the tangent axes (the paper's V_VMP)."""
    c = config
    x = np.linspace(0.0, 1.0, c.vmp_fit_samples_per_kernel * c.vmp_kernels, endpoint=False)
    vmp = VMP(2, n_kernels=c.vmp_kernels, periodic=True, width=c.vmp_width, ridge=c.vmp_ridge)
    return vmp.fit(x, pattern_uv(task.pattern, task.size_m, _TWO_PI * x))


class ForceImpedanceController:
    """One instance per episode; ``step`` once per control tick."""

    def __init__(
        self,
        model: RobotModel,
        task: TaskSpec,
        config: ControllerConfig = DEFAULT_CONFIG,
        kind: str = "adaptive",
        dt_s: float = 0.001,
    ) -> None:
        if kind not in CONTROLLERS:
            raise ConfigError(
                f"controller {kind!r} is not allowed; allowed: {', '.join(CONTROLLERS)}"
            )
        self.model, self.task, self.config, self.kind, self.dt_s = model, task, config, kind, dt_s
        c = config
        self.law = AdaptationLaw(drop_s=c.drop_s, recover_s=c.recover_s)
        self.phase = 0.0
        R_t = task.R_world_task
        self.dynamics = ArmDynamics(model, c)
        sponge = model.tool.sponge_size_m
        self.normal = SurfaceNormal(R_t[:, 2].tolist(), (0.5 * sponge[0], 0.5 * sponge[1]), c)
        self.pattern = PatternSource(fit_pattern(task, c), task.anchor_world, R_t, c)
        self.force = ForceSource(c)
        self.direction = DirectionSource(R_t, c)
        self.moment = MomentSource(c)
        self.ref = ReferencePose(max_error_m=c.max_pose_error_m, max_error_rad=c.max_pose_error_rad)
        self.gains = ImpedanceGains(c)
        self.error_rate = VelocityErrorRate(c)
        self._anchor = task.anchor_world.tolist()
        self._task_z = R_t[:, 2].tolist()
        self._workspace_radius_m = task.size_m + c.workspace_margin_m
        self._max_elapsed_s = c.max_elapsed_ticks
        self._t_start: float | None = None
        self._t_last: float | None = None  # sim time of the previous step [s]
        self._q0: list[float] | None = None
        self._wrench = np.zeros(6)  # the last finite F/T sample, (6,) tool frame
        self._w = [0.0] * 6  # the same as floats
        self._k_t_prev = 0.0  # the previous step's translational stiffness [N/m]
        self._p: list[float] = [0.0, 0.0, 0.0]  # the tool point of the last step, world [m]
        self._R = np.eye(3)  # and its rotation

    # -- views for tests and tools --------------------------------------------------------------

    @property
    def vmp(self) -> VMP:
        """The pattern's VMP."""
        return self.pattern.vmp

    @property
    def friction(self) -> FrictionEstimator:
        """The online friction regression of the surface-normal estimate."""
        return self.normal.friction

    @property
    def n_world(self) -> np.ndarray:
        """The surface-normal estimate n̂ (3,) world, a copy."""
        return np.array(self.normal.n)

    @n_world.setter
    def n_world(self, value) -> None:
        self.normal.n = np.asarray(value, dtype=float).tolist()

    @property
    def p_tool(self) -> np.ndarray:
        """The tool point (3,) world of the last step [m], a copy."""
        return np.array(self._p)

    @property
    def R_tool(self) -> np.ndarray:
        """The tool's rotation (3, 3) world of the last step."""
        return self._R

    # -- modes ---------------------------------------------------------------------------------

    def set_mode(self, mode: str, t_s: float) -> None:
        """Apply a supervisor mode at time ``t_s`` [s]; baselines ignore modes.

        ``normal`` while the parameters are below max is taken as ``recovery``: the loop owner
        never jumps the stiffness, whatever it is asked.
        """
        if self.kind != "adaptive":
            return
        if mode == "normal" and self.law.update(t_s) < 1.0:
            mode = "recovery"
        if mode == self.law.mode:
            return
        if mode == "recovery" and self._q0 is not None and self.law.update(t_s) <= 0.0:
            # Restart from where the released arm is: no pose error, no stale integrals. Not
            # mid-ramp: the arm still holds K·e_x there, and dropping it would step the torque.
            self.ref.reset(self._p, self._R)
            self.force.pid.reset()
            self.direction.pid.reset()
            self.moment.pid.reset()
        self.law.set_mode(mode, t_s)

    @property
    def mode(self) -> str:
        """The mode in force."""
        return self.law.mode

    # -- one tick ------------------------------------------------------------------------------

    def _elapsed_s(self, t_s: float) -> float:
        """The time this step integrates over [s]: ``dt_s`` times the control periods since the
        previous step, at least one and at most ``max_elapsed_ticks``.

        A realtime loop that fell behind answers the newest state only (the service drops the
        older ones), so a step may come two or more periods after the last one; integrating
        one period then ran the pattern, the reference pose, the filters and the PID integrals
        slower than the clock (the pattern fell behind the plan the disturbances are placed
        by). In lockstep every step is one period: exactly ``dt_s``, as before.
        """
        n = 1 if self._t_last is None else round((t_s - self._t_last) / self.dt_s)
        self._t_last = t_s
        if n <= 1:
            return self.dt_s
        return min(n, self._max_elapsed_s) * self.dt_s

    def step(self, t_s: float, q: np.ndarray, dq: np.ndarray, wrench_tool: np.ndarray) -> Output:
        """Torque for the state at sim time ``t_s`` [s]: joints ``q``, ``dq`` (7,), F/T (6,).

        Called once per control period; if periods were skipped, it integrates over the time
        that passed since the previous call (:meth:`_elapsed_s`).
        """
        cfg, task = self.config, self.task
        dt = self._elapsed_s(t_s)
        # A non-finite F/T sample would stay in the PID, filter and reference states for good:
        # hold the last finite one instead.
        if type(wrench_tool) is np.ndarray and not wrench_tool.flags.writeable:
            wrench_arr = wrench_tool  # a decoded message's: nobody changes it later
        else:
            wrench_arr = np.array(wrench_tool, dtype=float)
        w = wrench_arr.tolist()
        if all(map(math.isfinite, w)):
            self._wrench, self._w = wrench_arr, w
        else:
            wrench_arr, w = self._wrench, self._w

        # Kinematics (Pinocchio): the tool point, its rotation, the Jacobian, the twist.
        dynamics = self.dynamics
        p, R, J = dynamics.kinematics(q)
        self._p, self._R = p, R
        if self._q0 is None:
            self._q0, self._t_start = q.tolist(), t_s
            self.ref.reset(p, R)
        v_arr = J.dot(dq)  # (6,) world
        v = v_arr.tolist()
        k_imp, k_src = adaptation_scales(self.kind, self.law, t_s, cfg.compliant_fraction)

        # Pattern phase: advances after the settling time, at the adapted speed.
        if t_s - self._t_start >= task.settle_s:
            self.phase += k_src * dt / task.period_s
        phase = self.phase
        f_target = task.target_force_n(phase)

        # The measured force (environment on tool) in world, and the surface normal estimate.
        f_world = R.dot(wrench_arr[:3]).tolist()
        a = self._anchor
        from_anchor = [p[0] - a[0], p[1] - a[1], p[2] - a[2]]
        far = far_blend(dot3(from_anchor, self._task_z), cfg.approach_near_m)  # height → [0, 1]
        normal = self.normal
        v_slide = normal.sliding_velocity(dt, w, v, R)
        f_n, mu = normal.update(dt, f_world, v_slide, far, phase)
        n = normal.n
        f_measured = dot3(f_world, n)

        # The velocity sources, V_d = V_VMP + V_f + V_r + V_t.
        force = self.force
        v_vmp, v_pattern, p_path, dduv = self.pattern.velocity(
            phase, k_src / task.period_s, p, k_src, (1.0 - force.contact_ramp) * far
        )
        may_integrate = cfg.integrate_force_in_recovery or self.law.mode != "recovery"
        v_f = force.velocity(f_target, f_measured, n, dt, k_src, far, may_integrate)
        w_r = self.direction.velocity(R.tolist(), n, dt, k_src)
        w_t = self.moment.velocity(R[:, :2], w, dt, k_src)
        v_d = [
            v_vmp[0] + v_f[0],
            v_vmp[1] + v_f[1],
            v_vmp[2] + v_f[2],
            w_r[0] + w_t[0],
            w_r[1] + w_t[1],
            w_r[2] + w_t[2],
        ]

        # The impedance law on the reference pose integrated from V_d.
        ref = self.ref
        e_x = ref.integrate_list(v_d, dt, p, R)
        gains = self.gains.at(k_imp)
        k_t = gains[0]
        if hold_pressing_on_ramp(e_x, n, k_t, self._k_t_prev, cfg.ramp_hold_force):
            ref.follow(p, e_x)
        self._k_t_prev = k_t
        if limit_pressing(e_x, n, f_target, cfg.press_margin_n, k_t):
            ref.follow(p, e_x)
        e_v = [
            v_d[0] - v[0],
            v_d[1] - v[1],
            v_d[2] - v[2],
            v_d[3] - v[3],
            v_d[4] - v[4],
            v_d[5] - v[5],
        ]
        de_v = self.error_rate.update(e_v, dt) if self.gains.has_inertia else None
        F_m = wrench(gains, e_x, e_v, de_v)
        if cfg.feedforward_friction > 0.0 and f_n > cfg.contact_force_n:
            c = cfg.feedforward_friction * k_imp
            push = sliding_force(
                normal.friction, min(f_n, f_target + cfg.press_margin_n), v_pattern
            )
            F_m[0] += c * push[0]
            F_m[1] += c * push[1]
            F_m[2] += c * push[2]
        workspace_pull(
            F_m,
            from_anchor,
            v,
            self._workspace_radius_m,
            cfg.workspace_stiffness_n_per_m,
            cfg.workspace_damping_ns_per_m,
        )

        # Null-space posture and inverse dynamics.
        J_pinv_T = dynamics.pinv_T(J)
        posture = dynamics.posture(q, dq, self._q0, J, J_pinv_T)
        ddq = None
        if dduv is not None:
            a_world = self.pattern.axes.dot(dduv)
            ddq = dynamics.feedforward_acceleration(a_world, cfg.feedforward_inertia, J_pinv_T)
        tau = dynamics.torque(F_m, q, dq, J, posture, ddq)

        Rt = R.T
        return Output(
            tau,
            phase,
            f_target,
            f_measured,
            np.array(n),
            np.concatenate((Rt.dot(v_arr[:3]), Rt.dot(v_arr[3:]))),
            np.array(ref._p),
            p_path,
            np.array(e_x),
            k_imp,
            k_t,
            cfg.kp_force * k_src,
            mu,
        )


def task_spec_from_message(msg) -> TaskSpec:
    """The controller's view of a ``Task`` message."""
    quat = np.asarray(msg.quat_world_task, dtype=float)
    R = pin.Quaternion(quat[0], quat[1], quat[2], quat[3]).normalized().toRotationMatrix()
    return TaskSpec(
        pattern=msg.pattern,
        size_m=msg.size_m,
        period_s=msg.period_s,
        force_n=msg.force_n,
        force_amplitude_n=msg.force_amplitude_n,
        settle_s=msg.settle_s,
        anchor_world=np.asarray(msg.anchor_world, dtype=float).copy(),
        R_world_task=R,
    )


__all__ = [
    "CONTROLLERS",
    "ControllerConfig",
    "ForceImpedanceController",
    "TaskSpec",
    "task_spec_from_message",
]
