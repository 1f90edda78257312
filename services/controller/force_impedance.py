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

The tick is one compiled kernel (:func:`tick_k`, numba, :mod:`jit`) composed of the rule
modules' kernels over one preallocated state buffer and one parameter buffer (each rule object
keeps views of its slices, so its Python API shows the state the tick works on); Pinocchio's
kinematics and C q̇ + g are called from Python before it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.errors import ConfigError
from common.messages import MAX_JOINTS
from common.pattern import pattern_uv
from common.robot import RobotModel, tool_weight_wrench
from common.task_spec import TaskSpec, task_spec_from_message
from services.controller.adaptive import AdaptationLaw, adaptation_scales
from services.controller.approach import Approach, plan_approach
from services.controller.config import ControllerConfig
from services.controller.dynamics import ArmDynamics, jt_dot_k, pinv_T_k, posture_k
from services.controller.friction import FrictionEstimator, sliding_force_k
from services.controller.impedance import (
    GAINS_PARAMS,
    RATE_STATE,
    REF_PARAMS,
    REF_STATE,
    ImpedanceGains,
    ReferencePose,
    VelocityErrorRate,
    error_rate_k,
    gains_k,
    hold_pressing_k,
    limit_pressing_k,
    ref_follow_k,
    ref_integrate_k,
    workspace_pull_k,
    wrench_k,
)
from services.controller.jit import dot3, kernel
from services.controller.normal import (
    NORMAL_PARAMS,
    NORMAL_STATE,
    SurfaceNormal,
    normal_update_k,
    sliding_velocity_k,
)
from services.controller.sources import (
    DIRECTION_PARAMS,
    DIRECTION_STATE,
    FORCE_PARAMS,
    FORCE_STATE,
    MOMENT_PARAMS,
    MOMENT_STATE,
    PATTERN_PARAMS,
    DirectionSource,
    ForceSource,
    MomentSource,
    PatternSource,
    direction_velocity_k,
    far_blend,
    force_velocity_k,
    moment_velocity_k,
    pattern_velocity_k,
)
from services.controller.vmp import VMP, vmp_eval_k, vmp_unpack_k

CONTROLLERS = ("adaptive", "fixed_stiff", "fixed_compliant")

DEFAULT_CONFIG = ControllerConfig()

MAX_ELAPSED_TICKS = DEFAULT_CONFIG.max_elapsed_ticks
"""The default of ``ControllerConfig.max_elapsed_ticks``: the longest time one ``step``
integrates over, in control periods."""

_TWO_PI = 2.0 * np.pi


# -- the compiled tick ---------------------------------------------------------------------------
# One state buffer S and one parameter buffer P hold every rule's arrays (each rule object keeps
# views of its slices, :meth:`bind`), so the tick is one call from Python. Offsets:
S_NORMAL = 0
S_FORCE = S_NORMAL + NORMAL_STATE
S_DIR = S_FORCE + FORCE_STATE
S_MOM = S_DIR + DIRECTION_STATE
S_REF = S_MOM + MOMENT_STATE
S_RATE = S_REF + REF_STATE
MAXJ = MAX_JOINTS  # the buffers hold this many joints; a tick uses the arm's (J's columns)
S_CTRL = S_RATE + RATE_STATE  # phase, t_start, t_last, has q0, k_t_prev, q0 (MAXJ), wrench (6)
S_Q0 = 5  # offsets in the S_CTRL block
S_WRENCH = S_Q0 + MAXJ
S_SIZE = S_CTRL + S_WRENCH + 6
P_NORMAL = 0
P_PATTERN = P_NORMAL + NORMAL_PARAMS
P_FORCE = P_PATTERN + PATTERN_PARAMS
P_DIR = P_FORCE + FORCE_PARAMS
P_MOM = P_DIR + DIRECTION_PARAMS
P_REF = P_MOM + MOMENT_PARAMS
P_GAINS = P_REF + REF_PARAMS
P_CTRL = P_GAINS + GAINS_PARAMS  # see ForceImpedanceController._ctrl_params
P_SIZE = P_CTRL + 27
# The output row of one tick: tau (n of MAXJ), n̂ (3), the tool's twist in the tool frame (6),
# p_ref (3), the path point (3), e_x (6), phase, F_d, f·n̂, K_c translational, μ̂; Jᵀ F_m, the
# posture torque and q̈ of the inertia feed-forward (n of MAXJ each).
O_TAU = 0
O_N = O_TAU + MAXJ
O_V, O_PREF, O_PATH, O_EX, O_SCALARS = O_N + 3, O_N + 9, O_N + 12, O_N + 15, O_N + 21
O_JTF = O_SCALARS + 5
O_POSTURE, O_DDQ = O_JTF + MAXJ, O_JTF + 2 * MAXJ
O_WORK = O_DDQ + MAXJ  # the tick's scratch after the row
W_PINV = 69  # (J⁺)ᵀ (6, n) in the scratch
O_SIZE = O_WORK + W_PINV + 6 * MAXJ


@kernel
def elapsed_k(ctl, prm, t_s: float) -> float:
    """The time the step at ``t_s`` integrates over [s]: ``dt_s`` times the whole control
    periods since the previous step, at least one and at most ``max_elapsed_ticks``; records
    ``t_s`` as the previous step's (:meth:`ForceImpedanceController.elapsed_s`)."""
    dt_s = prm[0]
    if ctl[2] != ctl[2]:  # NaN: the first step
        dt = dt_s
    else:
        n_ticks = np.rint((t_s - ctl[2]) / dt_s)
        dt = dt_s if n_ticks <= 1.0 else min(n_ticks, prm[1]) * dt_s
    ctl[2] = t_s
    return dt


@kernel
def tick_k(S, P, V, x, J, H, nle, t_s, k_imp, k_src, may_integrate, out) -> None:
    """One tick of the law (:meth:`ForceImpedanceController.step`): ``V`` the pattern's VMP
    packed (:meth:`VMP.packed`), ``x`` = (q, q̇, F/T), J the tool's Jacobian, H its pose (4, 4),
    ``nle`` C q̇ + g; writes the output row ``out``."""
    vmp_c, vmp_w, kappa, inv_var, periodic, vmp_hx, vmp_hy = vmp_unpack_k(V)
    ctl, prm = S[S_CTRL:], P[P_CTRL:]
    n_j = J.shape[1]
    q, dq, w_in = x[0:n_j], x[n_j : 2 * n_j], x[2 * n_j : 2 * n_j + 6]
    dt = elapsed_k(ctl, prm, t_s)
    # A non-finite F/T sample would stay in the filters and integrals for good: hold the last.
    w_last = ctl[S_WRENCH : S_WRENCH + 6]
    finite = True
    for i in range(6):
        if not np.isfinite(w_in[i]):
            finite = False
    if finite:
        w_last[:] = w_in
    w = w_last
    p = H[0:3, 3]
    R = H[0:3, 0:3]
    q0 = ctl[S_Q0 : S_Q0 + n_j]
    if ctl[3] == 0.0:
        q0[:] = q
        ctl[1] = t_s
        ctl[3] = 1.0
        S[S_REF : S_REF + 3] = p
        S[S_REF + 3 : S_REF + 12] = R.ravel()
    work = out[O_WORK:]  # scratch: views of the output row, no allocation per tick
    v = work[0:6]
    for r in range(6):
        a = 0.0
        for i in range(n_j):
            a += J[r, i] * dq[i]
        v[r] = a
    # Pattern phase: advances after the settling time, at the adapted speed.
    if t_s - ctl[1] >= prm[2]:
        ctl[0] += k_src * dt / prm[3]
    phase = ctl[0]
    f_target = prm[4] - prm[5] * np.sin(_TWO_PI * phase)
    f_world = work[6:9]
    for r in range(3):
        f_world[r] = R[r, 0] * w[0] + R[r, 1] * w[1] + R[r, 2] * w[2]
    from_anchor = work[9:12]
    for r in range(3):
        from_anchor[r] = p[r] - prm[6 + r]
    far = far_blend(dot3(from_anchor, prm[9:12]), prm[12])
    s_n, p_n = S[S_NORMAL:S_FORCE], P[P_NORMAL:P_PATTERN]
    v_slide = work[12:15]
    sliding_velocity_k(s_n, p_n, dt, w, v, R, v_slide)
    f_n, mu = normal_update_k(s_n, p_n, dt, f_world, v_slide, far, phase)
    n = s_n[0:3]
    f_measured = dot3(f_world, n)
    # The velocity sources, V_d = V_VMP + V_f + V_r + V_t.
    with_acc = prm[24] != 0.0
    y = work[15:21].reshape((3, 2))
    y[:, :] = 0.0
    vmp_eval_k(
        phase, k_src / prm[3], vmp_c, vmp_w, kappa, inv_var, periodic, vmp_hx, vmp_hy, y, with_acc
    )
    s_f, p_f = S[S_FORCE:S_DIR], P[P_FORCE:P_DIR]
    pv = work[21:33].reshape((4, 3))
    pattern_velocity_k(P[P_PATTERN:P_FORCE], y, p, k_src, (1.0 - s_f[0]) * far, pv)
    v_f = work[33:36]
    force_velocity_k(s_f, p_f, f_target, f_measured, n, dt, k_src, far, may_integrate, v_f)
    w_r = work[36:39]
    direction_velocity_k(S[S_DIR:S_MOM], P[P_DIR:P_MOM], R, n, dt, k_src, w_r)
    w_t = work[39:42]
    moment_velocity_k(S[S_MOM:S_REF], P[P_MOM:P_REF], R, w, dt, k_src, w_t)
    v_d = work[42:48]
    for i in range(3):
        v_d[i] = pv[0, i] + v_f[i]
        v_d[3 + i] = w_r[i] + w_t[i]
    # The impedance law on the reference pose integrated from V_d.
    s_ref = S[S_REF:S_RATE]
    e_x = out[O_EX : O_EX + 6]
    ref_integrate_k(s_ref, P[P_REF:P_GAINS], v_d, dt, p, R, e_x)
    g = work[48:54]
    gains_k(P[P_GAINS:P_CTRL], k_imp, g)
    k_t = g[0]
    if hold_pressing_k(e_x, n, k_t, ctl[4], prm[13]):
        ref_follow_k(s_ref, p, e_x)
    ctl[4] = k_t
    if limit_pressing_k(e_x, n, f_target, prm[14], k_t):
        ref_follow_k(s_ref, p, e_x)
    e_v = work[54:60]
    for i in range(6):
        e_v[i] = v_d[i] - v[i]
    has_inertia = prm[23] != 0.0
    s_rate = S[S_RATE:S_CTRL]
    if has_inertia:
        error_rate_k(s_rate, prm[25], e_v, dt)
    F = work[60:66]
    wrench_k(g, e_x, e_v, s_rate[0:6], has_inertia, F)
    if prm[15] > 0.0 and f_n > prm[16]:
        c = prm[15] * k_imp
        push = work[66:69]
        push[:] = 0.0
        sliding_force_k(s_n[6:], p_n[14:], min(f_n, f_target + prm[14]), pv[1], push)
        F[0] += c * push[0]
        F[1] += c * push[1]
        F[2] += c * push[2]
    workspace_pull_k(F, from_anchor, v, prm[17], prm[18], prm[19])
    # Null-space posture and inverse dynamics.
    J_pinv_T = work[W_PINV : W_PINV + 6 * n_j].reshape((6, n_j))
    pinv_T_k(J, prm[20], J_pinv_T)
    posture = out[O_POSTURE : O_POSTURE + n_j]
    posture_k(q, dq, q0, J, J_pinv_T, prm[21], prm[22], posture)
    jtf = out[O_JTF : O_JTF + n_j]
    jt_dot_k(J, F, jtf)
    if with_acc:
        s = prm[26]
        for i in range(n_j):
            a = 0.0
            for r in range(3):
                a += (s * pv[3, r]) * J_pinv_T[r, i]
            out[O_DDQ + i] = a
    for i in range(n_j):
        out[O_TAU + i] = jtf[i] + nle[i] + posture[i]
    for i in range(3):
        out[O_N + i] = n[i]
        out[O_V + i] = R[0, i] * v[0] + R[1, i] * v[1] + R[2, i] * v[2]
        out[O_V + 3 + i] = R[0, i] * v[3] + R[1, i] * v[4] + R[2, i] * v[5]
        out[O_PREF + i] = s_ref[i]
        out[O_PATH + i] = pv[2, i]
    out[O_SCALARS] = phase
    out[O_SCALARS + 1] = f_target
    out[O_SCALARS + 2] = f_measured
    out[O_SCALARS + 3] = k_t
    out[O_SCALARS + 4] = mu


@dataclass(slots=True)
class Output:
    """What one tick computed: the torque and the telemetry fields."""

    tau: np.ndarray  # (n,) [N·m]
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
        self._H = np.eye(4)  # the tool's pose of the last step
        self.S = np.zeros(S_SIZE)
        self.P = np.zeros(P_SIZE)
        S, P = self.S, self.P
        self.normal.bind(S[S_NORMAL:S_FORCE], P[P_NORMAL:P_PATTERN])
        self.pattern.bind(S[0:0], P[P_PATTERN:P_FORCE])
        self.force.bind(S[S_FORCE:S_DIR], P[P_FORCE:P_DIR])
        self.direction.bind(S[S_DIR:S_MOM], P[P_DIR:P_MOM])
        self.moment.bind(S[S_MOM:S_REF], P[P_MOM:P_REF])
        self.ref.bind(S[S_REF:S_RATE], P[P_REF:P_GAINS])
        self.error_rate.bind(S[S_RATE:S_CTRL])
        P[P_GAINS:P_CTRL] = self.gains.prm
        P[P_CTRL:] = self._ctrl_params()
        S[S_CTRL + 2] = math.nan  # no step yet
        self._out = np.zeros(O_SIZE)
        self.dof = n = model.dof
        self._zeros = np.zeros(n)
        self.nle = np.zeros(n)  # C q̇ + g of the last tick [N·m]
        self._with_acc = self.pattern.with_acceleration
        self._integrate_in_recovery = c.integrate_force_in_recovery
        self._vmp = self.pattern.vmp
        self._pin = (model.model, model.data, model.tool_id)
        # The planned approach (:mod:`approach`): planned at the first tick, None once done or
        # when the tool starts at the wiping's start; ``notes`` what the service logs.
        # A wrench not compensated for the tool's weight (the description's ft.compensated):
        # the law removes it at every tick.
        self._weight = None
        if not model.description.ft.compensated:
            self._weight = (model.tool, model.model.gravity.linear.copy())
        self._plan_pending = True
        self.approach: Approach | None = None
        self.planned: Approach | None = None
        self._approach_t0 = 0.0
        self.notes: list[str] = []

    def _ctrl_params(self) -> list[float]:
        c, task = self.config, self.task
        return [
            self.dt_s,
            float(c.max_elapsed_ticks),
            task.settle_s,
            task.period_s,
            task.force_n,
            task.force_amplitude_n,
            *np.asarray(task.anchor_world, float),
            *np.asarray(task.R_world_task, float)[:, 2],
            c.approach_near_m,
            c.ramp_hold_force,
            c.press_margin_n,
            c.feedforward_friction,
            c.contact_force_n,
            task.size_m + c.workspace_margin_m,
            c.workspace_stiffness_n_per_m,
            c.workspace_damping_ns_per_m,
            c.pinv_damping,
            c.null_stiffness_nm_per_rad,
            c.null_damping_nms_per_rad,
            1.0 if self.gains.has_inertia else 0.0,
            1.0 if c.feedforward_inertia > 0.0 else 0.0,
            c.velocity_error_filter_s,
            c.feedforward_inertia,
        ]

    @property
    def phase(self) -> float:
        """The pattern's phase [loops]."""
        return float(self.S[S_CTRL])

    @phase.setter
    def phase(self, value: float) -> None:
        self.S[S_CTRL] = value

    @property
    def t_start(self) -> float | None:
        """Sim time of the first step [s] (None before it)."""
        return float(self.S[S_CTRL + 1]) if self.S[S_CTRL + 3] else None

    @t_start.setter
    def t_start(self, value: float) -> None:
        self.S[S_CTRL + 1] = value

    @property
    def q0(self) -> list[float] | None:
        """The start posture (n,) the null space pulls towards (None before the first step)."""
        start = S_CTRL + S_Q0
        return self.S[start : start + self.dof].tolist() if self.S[S_CTRL + 3] else None

    @q0.setter
    def q0(self, value) -> None:
        self.S[S_CTRL + S_Q0 : S_CTRL + S_Q0 + self.dof] = value
        self.S[S_CTRL + 3] = 1.0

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
        return self._H[0:3, 3].copy()

    @property
    def R_tool(self) -> np.ndarray:
        """The tool's rotation (3, 3) world of the last step."""
        return self._H[0:3, 0:3].copy()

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
        if mode == "recovery" and self.q0 is not None and self.law.update(t_s) <= 0.0:
            # Restart from where the released arm is: no pose error, no stale integrals. Not
            # mid-ramp: the arm still holds K·e_x there, and dropping it would step the torque.
            self.ref.reset(self._H[0:3, 3], self._H[0:3, 0:3])
            self.force.pid.reset()
            self.direction.pid.reset()
            self.moment.pid.reset()
        self.law.set_mode(mode, t_s)

    @property
    def mode(self) -> str:
        """The mode in force."""
        return self.law.mode

    # -- one tick ------------------------------------------------------------------------------

    def elapsed_s(self, t_s: float) -> float:
        """The time a step at ``t_s`` integrates over [s] (:func:`elapsed_k`): in lockstep
        exactly ``dt_s``; after a stall of a realtime loop the periods that passed."""
        return elapsed_k(self.S[S_CTRL:], self.P[P_CTRL:], float(t_s))

    def tick(self, t_s: float, x: np.ndarray) -> tuple[float, float]:
        """:meth:`step` on ``x`` = (q, q̇, F/T) (2n + 6,) float64, C-contiguous, for the service:
        the output row is left in :attr:`row` (``O_*``; overwritten by the next tick) and
        C q̇ + g in :attr:`nle`; returns the adaptation factors (impedance, velocity
        sources). A wrench the robot description says is not compensated for the tool's
        weight is compensated in ``x`` itself."""
        m, d, tool = self._pin
        n = self.dof
        qa, dqa = x[0:n], x[n : 2 * n]
        if self._plan_pending:
            self._plan_pending = False
            self.planned = self.approach = plan_approach(self.model, qa, self.task, self.config)
            self._approach_t0 = t_s
            if self.approach is not None:
                self.notes.append(self.approach.describe())
        # The forward kinematics and the tool's Jacobian in one call, then the tool frame only.
        J = pin.computeFrameJacobian(m, d, qa, tool, pin.LOCAL_WORLD_ALIGNED)
        H = pin.updateFramePlacement(m, d, tool).homogeneous
        self._H = H
        if self._weight is not None:  # the caller's F/T sample, compensated in place
            tool_w, gravity = self._weight
            x[2 * n : 2 * n + 6] -= tool_weight_wrench(tool_w, H[0:3, 0:3], gravity)
        with_acc = self._with_acc
        self.nle = nle = pin.nonLinearEffects(m, d, qa, dqa)  # the joint limits' too
        law = self.law
        if self.kind == "adaptive":
            k_imp = k_src = law.update(t_s)
        else:
            k_imp, k_src = adaptation_scales(self.kind, law, t_s, self.config.compliant_fraction)
        out = self._out
        if self.approach is not None:
            t_rel = t_s - self._approach_t0
            if not self.approach.done(t_rel, H[0:3, 3]):
                self._approach_row(t_rel, x, J, H, nle, k_imp)
                return k_imp, k_src
            self.approach = None
            self.notes.append(f"approach done after {t_rel:.2f} s: wiping starts")
        may_integrate = self._integrate_in_recovery or law.mode != "recovery"
        tick_k(self.S, self.P, self._vmp.packed(), x, J, H, self._zeros if with_acc else nle,
               t_s, k_imp, k_src, may_integrate, out)  # fmt: skip
        if with_acc:  # M(q) q̈ + C q̇ + g (RNEA) for the pattern's acceleration
            dyn = pin.rnea(m, d, qa, dqa, out[O_DDQ : O_DDQ + n])
            out[O_TAU : O_TAU + n] = out[O_JTF : O_JTF + n] + dyn + out[O_POSTURE : O_POSTURE + n]
        return k_imp, k_src

    def _approach_row(self, t_rel, x, J, H, nle, scale) -> None:
        """The output row of an approach tick: its torque, the plan's point as the reference
        and the path point, its pose error, no phase and no target force."""
        out = self._out
        n = self.dof
        q, dq, w = x[0:n], x[n : 2 * n], x[2 * n : 2 * n + 6]
        p_d, e, v = self.approach.torque(t_rel, q, dq, J, H, nle, scale, out[O_TAU : O_TAU + n])
        R = H[0:3, 0:3]
        n = self.task.R_world_task[:, 2]
        out[O_N : O_N + 3] = n
        out[O_V : O_V + 3] = R.T @ v[0:3]
        out[O_V + 3 : O_V + 6] = R.T @ v[3:6]
        out[O_PREF : O_PREF + 3] = p_d
        out[O_PATH : O_PATH + 3] = p_d
        out[O_EX : O_EX + 6] = e
        f_world = R @ (w[0:3] if np.isfinite(w[0:3]).all() else np.zeros(3))
        out[O_SCALARS : O_SCALARS + 5] = (
            0.0,
            0.0,
            float(f_world @ n),
            self.config.k_trans_n_per_m * scale,
            self.config.friction_mu_init,
        )

    @property
    def row(self) -> np.ndarray:
        """The output row of the last tick (``O_*``), the controller's own buffer."""
        return self._out

    def step(self, t_s: float, q: np.ndarray, dq: np.ndarray, wrench_tool: np.ndarray) -> Output:
        """Torque for the state at sim time ``t_s`` [s]: joints ``q``, ``dq`` (n,), F/T (6,).

        Called once per control period. A realtime loop that fell behind answers the newest
        state only, so a step may come two or more periods after the last one: it integrates
        over the whole periods since the previous call (at least one, at most
        ``max_elapsed_ticks``), so the pattern, the reference pose, the filters and the PID
        integrals keep the clock's pace; in lockstep every step is one period. A non-finite
        F/T sample is replaced by the last finite one (it would stay in the PID, filter and
        reference states for good).
        """
        x = np.concatenate((q, dq, wrench_tool), dtype=float)
        k_imp, k_src = self.tick(float(t_s), x)
        o = self._out.copy()
        phase, f_target, f_measured, k_t, mu = o[O_SCALARS : O_SCALARS + 5].tolist()
        return Output(
            o[O_TAU : O_TAU + self.dof],
            phase,
            f_target,
            f_measured,
            o[O_N : O_N + 3],
            o[O_V : O_V + 6],
            o[O_PREF : O_PREF + 3],
            o[O_PATH : O_PATH + 3],
            o[O_EX : O_EX + 6],
            k_imp,
            k_t,
            self.config.kp_force * k_src,
            mu,
        )


__all__ = [
    "CONTROLLERS",
    "ControllerConfig",
    "ForceImpedanceController",
    "TaskSpec",
    "task_spec_from_message",
]
