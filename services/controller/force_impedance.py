"""The adaptive force-impedance controller (paper, "Adaptive Force Impedance Control").

Velocity sources, all in world frame at the tool point:
- V_VMP: the VMP pattern velocity in the task's tangent plane, plus a proportional pull back onto
  the path (``k_track``) so that a displaced tool returns to the pattern;
- V_f: PID on the force error along the estimated surface normal n̂ (target profile F_d(t));
- V_r: PID turning the tool's z axis onto −n̂, so the force is applied perpendicular to the
  surface; n̂ comes from the measured force corrected for friction (online estimate of μ);
- V_t: PID on the contact moment about the tool's x and y axes (target profile, default zero).

V_d = V_VMP + V_f + V_r + V_t feeds the impedance law (:mod:`impedance`) and the inverse dynamics
τ = Jᵀ F_m + C q̇ + g + N τ_null. Every adaptable parameter (K_c, D_c, M_c, the PID gains and the
pattern speed) follows the adaptation law (:mod:`adaptive`) switched by the supervisor's modes.

Two feed-forward terms of the pattern can be switched on (``feedforward_inertia``,
``feedforward_friction``; off by default, the shipped models describe the controller without
them): its acceleration through the arm's mass matrix, τ += M(q) J⁺ a_VMP, and the estimated
sliding friction along its velocity, F_m += μ̂ N v̂_VMP. Without them the impedance needs a pose
error to turn the arm at a stroke's end and to drag the sponge against friction; both errors
flip at every reversal of a zigzag, and the arm's coupled inertia turns them into a dip or a
lift of the sponge (about 1 N of force error at each corner, ``docs/controller.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import pinocchio as pin

from common.errors import ConfigError
from common.pattern import pattern_uv
from common.robot import RobotModel
from common.spatial import all_finite, cross3, norm3, turn_towards, unit
from services.controller.adaptive import AdaptationLaw, scaled
from services.controller.impedance import ReferencePose, impedance_wrench
from services.controller.pid import PID, FrictionEstimator
from services.controller.vmp import VMP

CONTROLLERS = ("adaptive", "fixed_stiff", "fixed_compliant")


SLIDE_CONE_SIN = 0.866  # sin 60°: a velocity over 60° out of the tangent plane is not sliding
_EPS_I6 = 1e-6 * np.eye(6)  # regularises J Jᵀ near singular postures

try:  # numpy.linalg.solve's own kernel, without its per-call checks (~10 µs of ~17 here)
    from numpy.linalg import _umath_linalg

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """a⁻¹ b for a float64 (n, n) and (n, m): the LAPACK gesv that np.linalg.solve runs."""
        return _umath_linalg.solve(a, b, signature="dd->d")

except ImportError:  # a numpy without that module: the public function, the same result
    _solve = np.linalg.solve

MAX_ELAPSED_TICKS = 20
"""The longest time one ``step`` integrates over, in control periods: the bridge's watchdog
(20 ticks by default) holds the robot after that many missed commands anyway, and integrating
a long stall in one step would jump the reference pose and the PID integrals."""


@dataclass(frozen=True)
class ControllerConfig:
    """Every gain of the force-impedance controller, at its maximum (normal mode).

    Impedance (the robot's stiffness while wiping):
    k_trans_n_per_m, k_rot_nm_per_rad: K_c, translational / rotational.
    d_trans_ns_per_m, d_rot_nms_per_rad: D_c.
    m_trans_kg, m_rot_kgm2: M_c (acts on the rate of the velocity error; 0 = off).
    feedforward_inertia: share of the pattern's acceleration fed forward through the arm's
        mass matrix, τ += M(q)·J⁺·a_VMP [-] (0: off).
    feedforward_friction: share of the estimated sliding friction μ̂·N (N the measured pressing
        force, at most F_d + ``press_margin_n``) pushed along the pattern's velocity while in
        contact [-] (0: off); it scales with the stiffness as K_c does.
    d_floor_fraction: share of D_c kept when compliant, so a released arm is still damped (the
        paper lets every parameter reach 0; a real arm should not float undamped).

    Velocity sources:
    kp_force, ki_force, kd_force: force PID [m/s per N, per N·s, per N/s].
    force_velocity_limit_m_s: bound of V_f in contact [m/s]: how fast the tool may follow
        the surface along its normal (a 2 cm step crossed in 0.15 s needs 0.13 m/s).
    approach_speed_m_s: bound of V_f while the measured force is below ``contact_force_n``
        (the approach before the first contact, or after losing it) [m/s].
    far_approach_speed_m_s: that bound while the tool is more than 2·``approach_near_m``
        above the task's plane (the Task's anchor and normal), e.g. after a drag threw the
        arm off the surface [m/s]; between ``approach_near_m`` and twice that it blends
        linearly down to ``approach_speed_m_s``, so the landing is as slow as the first one.
    approach_near_m: height above the task plane below which the approach is slow [m].
    contact_ramp_s: time for the bound of V_f to move between the two [s].
    kp_dir, ki_dir: force-direction PID [rad/s per rad, per rad·s].
    kp_torque: contact-moment PID [rad/s per N·m].
    k_track_per_s: pull back onto the VMP path [1/s]; track_velocity_limit_m_s bounds it
        [m/s], and without contact that bound blends up to ``far_approach_speed_m_s`` with the
        height above the task plane, as V_f's does.
    n_filter_s: time constant of the surface-normal estimate [s].
    n_relax_s: without a contact force the normal estimate relaxes towards the task's normal
        with this time constant [s] (0: it keeps its last value). Free air holds no evidence
        about the surface, and a drag's pull read as contact tilts the estimate to
        ``max_tilt_deg``; kept, the tool landed 26° tilted after a drag on the wave.
    max_tilt_deg: the surface-normal estimate stays within this angle of the task's normal
        [deg]. A flat sponge cannot wipe a surface steeper than that relative to the task
        plane; at an edge (a step's riser) the contact force points along the edge's normal,
        and following it tilted the tool by up to 65° at every crossing.
    cop_filter_s: time constant of the centre-of-pressure estimate (from the F/T moments) that
        gives the sliding velocity of the contact [s].
    slip_speed_m_s: sliding speed from which friction is the full μN [m/s]. Slower, friction
        is taken to grow linearly with the speed (a regularised Coulomb law; the simulated
        sponge rubs with 0.12 N per N of pressing at 5–10 mm/s, 0.29 at 10–20, 0.47–0.49 from
        20 mm/s up), in the surface-normal estimate's friction correction, and μ is learned
        only from faster sliding. With the full μN at any speed n̂ tilted by up to 21° before
        each reversal of a line on a flat table.
    contact_force_n: force above which the measured direction is trusted [N].
    press_margin_n: the impedance's pressing pose error is capped at (F_d + margin) / K_c [N].
    ramp_hold_force: share of the pose error along the normal taken back while K_c rises
        (recovery), so that K_c·e_n, the impedance's pressing, holds instead of growing with
        K_c [-] (1: held; 0: off): the force loop then has the force error alone to correct.
    integrate_force_in_recovery: whether the force PID's integral integrates in recovery
        mode (the paper's controller: yes). It holds by default: the force loop's gain goes
        with K_c times its own scaled gains, so it is slow at the start of a recovery, and
        what the integral gathers while the tool lands then pushes the force past the target
        once the stiffness has grown (docs/controller.md, "Recovery").
    workspace_margin_m: the arm yields freely within ``size_m`` + this of the task's anchor
        (the pattern's centre) [m]; beyond, ``workspace_stiffness_n_per_m`` and
        ``workspace_damping_ns_per_m`` pull it back along the line to the anchor, in every
        mode. A compliant arm under a steady push otherwise goes wherever it is pushed: 30 N
        for 2 s threw it 1.2 m, over its base into a stretched elbow, and from there the
        task-space approach never brought it back (a probe of 2026-12-21, docs/results.md).
        0 stiffness and damping: no bound.

    Adaptation and posture:
    drop_s: max → 0 in adaptive mode [s]; recover_s: 0 → max in recovery mode [s].
    compliant_fraction: impedance share used by the ``fixed_compliant`` baseline.
    null_stiffness_nm_per_rad, null_damping_nms_per_rad: posture control in the null space.
    vmp_kernels: kernels of the pattern's VMP.
    """

    k_trans_n_per_m: float = 2000.0
    k_rot_nm_per_rad: float = 60.0
    d_trans_ns_per_m: float = 90.0
    d_rot_nms_per_rad: float = 3.0
    m_trans_kg: float = 0.0
    m_rot_kgm2: float = 0.0
    feedforward_inertia: float = 0.0
    feedforward_friction: float = 0.0
    d_floor_fraction: float = 0.1
    kp_force: float = 0.03
    ki_force: float = 0.05
    kd_force: float = 0.0
    force_velocity_limit_m_s: float = 0.15
    approach_speed_m_s: float = 0.05
    far_approach_speed_m_s: float = 0.2
    approach_near_m: float = 0.05
    contact_ramp_s: float = 0.3
    kp_dir: float = 2.0
    ki_dir: float = 0.0
    kp_torque: float = 0.5
    k_track_per_s: float = 4.0
    track_velocity_limit_m_s: float = 0.05
    n_filter_s: float = 0.1
    n_relax_s: float = 0.5
    max_tilt_deg: float = 30.0
    cop_filter_s: float = 0.02
    slip_speed_m_s: float = 0.02
    contact_force_n: float = 1.0
    press_margin_n: float = 5.0
    ramp_hold_force: float = 1.0
    integrate_force_in_recovery: bool = False
    workspace_margin_m: float = 0.1
    workspace_stiffness_n_per_m: float = 1000.0
    workspace_damping_ns_per_m: float = 100.0
    drop_s: float = 0.25
    recover_s: float = 3.0
    compliant_fraction: float = 0.1
    null_stiffness_nm_per_rad: float = 5.0
    null_damping_nms_per_rad: float = 1.0
    vmp_kernels: int = 40

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"controller.{f.name} = {v!r} must be finite and >= 0")
        for name in (
            "d_floor_fraction",
            "compliant_fraction",
            "feedforward_inertia",
            "feedforward_friction",
            "ramp_hold_force",
        ):
            if getattr(self, name) > 1:
                raise ConfigError(f"controller.{name} must be in [0, 1]")
        for name in ("drop_s", "recover_s", "contact_ramp_s", "approach_near_m"):
            if getattr(self, name) <= 0:
                unit = "m" if name.endswith("_m") else "s"
                raise ConfigError(f"controller.{name} must be > 0 {unit}")
        if not 0 < self.max_tilt_deg <= 90:
            raise ConfigError(f"controller.max_tilt_deg = {self.max_tilt_deg} must be in (0, 90]")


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
        return self.force_n - self.force_amplitude_n * np.sin(2.0 * np.pi * phase)


@dataclass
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


@dataclass
class ForceImpedanceController:
    """One instance per episode; ``step`` once per control tick."""

    model: RobotModel
    task: TaskSpec
    config: ControllerConfig = ControllerConfig()
    kind: str = "adaptive"
    dt_s: float = 0.001
    law: AdaptationLaw = field(init=False)
    phase: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        if self.kind not in CONTROLLERS:
            raise ConfigError(
                f"controller {self.kind!r} is not allowed; allowed: {', '.join(CONTROLLERS)}"
            )
        cfg, task = self.config, self.task
        self.law = AdaptationLaw(drop_s=cfg.drop_s, recover_s=cfg.recover_s)
        x = np.linspace(0.0, 1.0, 8 * cfg.vmp_kernels, endpoint=False)
        self.vmp = VMP(2, n_kernels=cfg.vmp_kernels, periodic=True).fit(
            x, pattern_uv(task.pattern, task.size_m, 2.0 * np.pi * x)
        )
        self.ref = ReferencePose()
        self.pid_force = PID(
            cfg.kp_force,
            cfg.ki_force,
            cfg.kd_force,
            dim=1,
            integral_limit=20.0,
            output_limit=cfg.force_velocity_limit_m_s,
        )
        self.pid_dir = PID(cfg.kp_dir, cfg.ki_dir, dim=3, integral_limit=0.5, output_limit=1.0)
        self.pid_torque = PID(cfg.kp_torque, dim=2, output_limit=0.5)
        self.friction = FrictionEstimator(min_speed_m_s=cfg.slip_speed_m_s)
        self.n_world = task.R_world_task[:, 2].copy()  # outward surface normal estimate
        self._t_start: float | None = None
        self._t_last: float | None = None  # sim time of the previous step [s]
        self._q0: np.ndarray | None = None
        self._e_v_prev = np.zeros(6)
        self._de_v = np.zeros(6)
        self._tau_zero = np.zeros(2)
        self._wrench_last = np.zeros(6)  # last finite F/T sample, (6,) tool frame
        self._k_t_prev = 0.0  # the previous step's translational stiffness [N/m]
        sponge = self.model.tool.sponge_size_m
        self._sponge_half_m = (0.5 * sponge[0], 0.5 * sponge[1])
        self._cop_tool = np.zeros(3)  # filtered centre of pressure, tool frame [m]
        self._contact_ramp = 0.0  # 0 approaching … 1 in contact: blends the bound of V_f
        self._max_tilt_rad = float(np.radians(cfg.max_tilt_deg))
        self._workspace_radius_m = task.size_m + cfg.workspace_margin_m

    def _centre_of_pressure_tool(self, wrench_tool: np.ndarray) -> np.ndarray:
        """Centre of pressure (3,) in the tool frame [m], on the sponge's bottom plane (z = 0).

        A force f applied at r = (x, y, 0) gives the moment m = r × f about the tool point, so
        x = −m_y / f_z and y = m_x / f_z; bounded to the sponge's footprint.
        """
        fz = wrench_tool[2]
        if abs(fz) < 2.0 * self.config.contact_force_n:  # moments / a tiny force: noise
            return np.zeros(3)
        hx, hy = self._sponge_half_m
        x = min(max(-wrench_tool[4] / fz, -hx), hx)
        y = min(max(wrench_tool[3] / fz, -hy), hy)
        return np.array([x, y, 0.0])

    def _friction_push(self, pressing_n: float, v_pattern: np.ndarray) -> np.ndarray:
        """The estimated sliding friction for ``pressing_n`` [N] at the pattern's speed, as a
        force (3,) along the pattern's velocity ``v_pattern`` (3,) world: what the arm must push
        with to slide at that velocity (the estimator's regularised law, so it fades to 0 as the
        pattern's speed does)."""
        speed = norm3(v_pattern)
        if speed <= 1e-9:
            return np.zeros(3)
        return (self.friction.force(pressing_n, speed) / speed) * v_pattern

    def _bound_to_workspace(self, wrench: np.ndarray, d: np.ndarray, v: np.ndarray) -> None:
        """Add to ``wrench`` (6,) the pull back of a tool beyond the workspace radius: a spring
        on the distance past it and a damper on the radial speed, along the line from the
        task's anchor to the tool point (``d``: the tool point minus the anchor, (3,) world;
        ``v``: its twist, (6,) world). Nothing inside."""
        cfg = self.config
        r = norm3(d)
        if r <= self._workspace_radius_m:
            return
        u = d / r
        radial_speed = float(v[:3] @ u)
        wrench[:3] -= (
            cfg.workspace_stiffness_n_per_m * (r - self._workspace_radius_m)
            + cfg.workspace_damping_ns_per_m * radial_speed
        ) * u

    def _far_blend(self, height_m: float) -> float:
        """How far into free air ``height_m`` above the task plane is: 0 up to
        ``approach_near_m``, 1 from twice that, linear between."""
        near = self.config.approach_near_m
        return min(max((height_m - near) / near, 0.0), 1.0)

    def _free_air_bound(self, slow_m_s: float, far: float) -> float:
        """A speed bound that is ``slow_m_s`` near the surface and rises to
        ``far_approach_speed_m_s`` (never below ``slow_m_s``) as ``far`` (:meth:`_far_blend`)
        goes from 0 to 1: the approach along the normal and the pull back onto the path."""
        fast = max(self.config.far_approach_speed_m_s, slow_m_s)
        return slow_m_s + far * (fast - slow_m_s)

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
            self.pid_force.reset()
            self.pid_dir.reset()
            self.pid_torque.reset()
        self.law.set_mode(mode, t_s)

    @property
    def mode(self) -> str:
        """The mode in force."""
        return self.law.mode

    # -- one tick ------------------------------------------------------------------------------

    def _scales(self, t_s: float) -> tuple[float, float]:
        """(impedance factor, velocity-source factor) for this tick."""
        if self.kind == "fixed_stiff":
            return 1.0, 1.0
        if self.kind == "fixed_compliant":
            return self.config.compliant_fraction, 1.0
        s = self.law.update(t_s)
        return s, s

    def _elapsed_s(self, t_s: float) -> float:
        """The time this step integrates over [s]: ``dt_s`` times the control periods since the
        previous step, at least one and at most ``MAX_ELAPSED_TICKS``.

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
        return min(n, MAX_ELAPSED_TICKS) * self.dt_s

    def step(self, t_s: float, q: np.ndarray, dq: np.ndarray, wrench_tool: np.ndarray) -> Output:
        """Torque for the state at sim time ``t_s`` [s]: joints ``q``, ``dq`` (7,), F/T (6,).

        Called once per control period; if periods were skipped, it integrates over the time
        that passed since the previous call (:meth:`_elapsed_s`).
        """
        cfg, task, model = self.config, self.task, self.model
        dt = self._elapsed_s(t_s)
        # A non-finite F/T sample would stay in the PID, filter and reference states for good:
        # hold the last finite one instead.
        wrench = np.array(wrench_tool, dtype=float)
        if all_finite(wrench):
            self._wrench_last = wrench
        wrench_tool = self._wrench_last
        pin_model, pin_data = model.model, model.data
        pin.computeJointJacobians(pin_model, pin_data, q)
        pin.updateFramePlacements(pin_model, pin_data)
        T = pin_data.oMf[model.tool_id]
        p, R = T.translation.copy(), T.rotation.copy()
        J = pin.getFrameJacobian(pin_model, pin_data, model.tool_id, pin.LOCAL_WORLD_ALIGNED)
        self._p, self._R = p, R
        if self._q0 is None:
            self._q0, self._t_start = q.copy(), t_s
            self.ref.reset(p, R)
        v = J @ dq  # (6,) world
        k_imp, k_src = self._scales(t_s)

        # Pattern phase: advances after the settling time, at the adapted speed.
        if t_s - self._t_start >= task.settle_s:
            self.phase += k_src * dt / task.period_s
        f_target = task.target_force_n(self.phase)

        # Measured force (environment on tool) in world, and the surface normal estimate.
        f_world = R @ wrench_tool[:3]
        R_t = task.R_world_task
        from_anchor = p - task.anchor_world
        far = self._far_blend(float(from_anchor @ R_t[:, 2]))  # height → [0, 1]
        # Sliding velocity where the sponge touches: the tool point's velocity plus ω × r,
        # r the centre of pressure from the measured moments. Its direction depends on
        # measurements only, not on the normal or friction estimates, so neither feeds back on
        # itself through it. (Projecting the tool point's velocity on the plane ⟂ n̂ instead
        # makes the loop marginal: a forward tilt δ of n̂ adds N·sin δ of apparent friction,
        # and μ̂ drifted to 2× the true value on the half-cylinder, tilting n̂ further.)
        a_cop = dt / (cfg.cop_filter_s + dt)
        self._cop_tool += a_cop * (self._centre_of_pressure_tool(wrench_tool) - self._cop_tool)
        v_slide = v[:3] + cross3(v[3:], R @ self._cop_tool)
        speed = norm3(v_slide)
        f_n = float(f_world @ self.n_world)
        mu = self.friction.mu
        # Sliding means moving mostly along the surface: while approaching or lifting off the
        # motion is along the normal and is no evidence of friction (n̂ serves only as this
        # coarse gate, 60° from the tangent plane).
        if speed > 1e-4 and abs(float(v_slide @ self.n_world)) > SLIDE_CONE_SIN * speed:
            speed = 0.0
        # The surface lies near the task plane: a force measured in free air (twice
        # ``approach_near_m`` above it) is something else pulling (a drag threw the arm 1.27 m
        # up, the estimates learned μ̂ = 0.05 from its 30 N, and the tool landed tilted by 15°).
        if f_n > cfg.contact_force_n and far < 1.0:
            # Friction on the tool opposes its sliding: f = N·n − F_t·v̂, so N·n = f + F_t·v̂,
            # F_t the estimator's regularised Coulomb law (full μ̂N from the slip speed up).
            f_t = self.friction.force(f_n, speed)
            n_meas = f_world + (f_t / speed) * v_slide if speed > 1e-4 else f_world
            a = dt / (cfg.n_filter_s + dt)
            self.n_world = turn_towards(
                R_t[:, 2],
                unit(self.n_world + a * (unit(n_meas) - self.n_world)),
                self._max_tilt_rad,
            )
            # Isotropic friction acts along −v̂ only, so f splits into a normal part f − (f·v̂)v̂
            # and the friction −(f·v̂)v̂: the sample depends on neither μ̂ nor n̂. Learn μ only
            # while the pattern runs (an impact on landing spins the tool and shows force
            # "against" a contact velocity that is no sliding: μ̂ jumped to 3.8 there).
            if speed > 1e-4 and self.phase > 0.0:
                f_against = -float(f_world @ v_slide) / speed
                f_normal = f_world + f_against * (v_slide / speed)
                mu = self.friction.update(norm3(f_normal), max(f_against, 0.0), speed)
        elif f_n <= cfg.contact_force_n and cfg.n_relax_s > 0.0:
            a = dt / (cfg.n_relax_s + dt)
            self.n_world = unit(self.n_world + a * (R_t[:, 2] - self.n_world))
        n = self.n_world
        f_measured = float(f_world @ n)

        # V_VMP: pattern velocity in the tangent plane + pull back onto the path.
        rate = k_src / task.period_s
        if cfg.feedforward_inertia > 0.0:
            uv, duv, dduv = self.vmp.evaluate_with_acceleration(self.phase, rate)
        else:
            uv, duv = self.vmp.evaluate(self.phase, rate)
        v_pattern = R_t[:, :2] @ duv
        p_path = task.anchor_world + R_t[:, :2] @ uv
        e_path = p_path - p
        e_path -= R_t[:, 2] * (e_path @ R_t[:, 2])  # the normal is the force task's
        # In contact (the ramp of V_f's bound, below) the pull back is the slow one whatever
        # the height, so a tall surface is never wiped at the free-air speed.
        track_limit = self._free_air_bound(
            cfg.track_velocity_limit_m_s, (1.0 - self._contact_ramp) * far
        )
        v_track = cfg.k_track_per_s * e_path
        n_track = norm3(v_track)
        if n_track > track_limit:
            v_track *= track_limit / n_track
        v_vmp = v_pattern + k_src * v_track
        # V_f: pressing harder means moving along −n.
        # Before contact the force error only says "go down": the integral would wind up over
        # the whole approach and kick at the landing, so it integrates in contact only (and
        # not in recovery, where it would gather a whole slow landing: ControllerConfig). The
        # bound of V_f rises from the approach speed to the in-contact limit over
        # ``contact_ramp_s`` once in contact (and falls back the same way without it), so it
        # never steps.
        in_contact = f_measured >= cfg.contact_force_n
        step = dt / cfg.contact_ramp_s
        self._contact_ramp = min(max(self._contact_ramp + (step if in_contact else -step), 0), 1)
        integrate = in_contact and (cfg.integrate_force_in_recovery or self.law.mode != "recovery")
        v_f_n = self.pid_force.update(
            np.array([f_target - f_measured]), dt, k_src, integrate=integrate
        )[0]
        approach = self._free_air_bound(cfg.approach_speed_m_s, far)
        bound = approach + self._contact_ramp * (cfg.force_velocity_limit_m_s - approach)
        v_f = -min(max(v_f_n, -bound), bound) * n
        # V_r: turn the tool's z onto −n (rotation vector z × z_d, |·| = sin of the angle), and
        # keep its x on the task's x about z. Without the yaw term, tilting back and forth
        # while circling on a curved surface turns the tool about z a little every loop (the
        # holonomy of the tilts) until the wrist runs out of range.
        z_tool = R[:, 2]
        x_des = R_t[:, 0] - z_tool * (R_t[:, 0] @ z_tool)
        e_dir = cross3(z_tool, -n) + float(cross3(R[:, 0], unit(x_des)) @ z_tool) * z_tool
        w_r = self.pid_dir.update(e_dir, dt, k_src)
        # V_t: yield to contact moments about the tool's x, y (target profile zero).
        w_t = R[:, :2] @ self.pid_torque.update(wrench_tool[3:5] - self._tau_zero, dt, k_src)
        v_d = np.concatenate([v_vmp + v_f, w_r + w_t])

        e_x = self.ref.integrate(v_d, dt, p, R)
        k_t = scaled(cfg.k_trans_n_per_m, k_imp)
        if k_t > self._k_t_prev > 0.0 and cfg.ramp_hold_force > 0.0:
            # A rising stiffness on a held pose error presses harder by itself (K̇·e_n), faster
            # than the force loop, whose gain goes with K_c · its scaled gains, corrects it:
            # take e_n back by K_prev / K so that K·e_n holds.
            e_n = float(e_x[:3] @ n)
            e_x[:3] -= (cfg.ramp_hold_force * (1.0 - self._k_t_prev / k_t) * e_n) * n
            self.ref.p = p + e_x[:3]
        self._k_t_prev = k_t
        # The pressing part of the pose error may not ask for more than the target force plus
        # a margin: while the stiffness is low the force source keeps moving the reference into
        # the surface, and recovering stiffness would then press far too hard.
        e_press = -float(e_x[:3] @ n)
        limit = (f_target + cfg.press_margin_n) / max(k_t, 1e-9)
        if e_press > limit:
            e_x[:3] += (e_press - limit) * n
            self.ref.p = p + e_x[:3]
        e_v = v_d - v
        a = dt / (0.005 + dt)
        self._de_v += a * ((e_v - self._e_v_prev) / dt - self._de_v)
        self._e_v_prev = e_v
        k_r = scaled(cfg.k_rot_nm_per_rad, k_imp)
        floor = cfg.d_floor_fraction
        d_t = scaled(cfg.d_trans_ns_per_m, k_imp, floor * cfg.d_trans_ns_per_m)
        d_r = scaled(cfg.d_rot_nms_per_rad, k_imp, floor * cfg.d_rot_nms_per_rad)
        K = np.array([k_t, k_t, k_t, k_r, k_r, k_r])
        D = np.array([d_t, d_t, d_t, d_r, d_r, d_r])
        m_t, m_r = scaled(cfg.m_trans_kg, k_imp), scaled(cfg.m_rot_kgm2, k_imp)
        M = np.array([m_t, m_t, m_t, m_r, m_r, m_r])
        F_m = impedance_wrench(e_x, e_v, self._de_v, K, D, M)
        if cfg.feedforward_friction > 0.0 and f_n > cfg.contact_force_n:
            F_m[:3] += (cfg.feedforward_friction * k_imp) * self._friction_push(
                min(f_n, f_target + cfg.press_margin_n), v_pattern
            )
        self._bound_to_workspace(F_m, from_anchor, v)

        # Null-space posture: pull towards the start posture without disturbing the tool.
        JJt = J @ J.T + _EPS_I6
        J_pinv_T = _solve(JJt, J)  # (6, 7) = (J⁺)ᵀ
        tau_null = (
            cfg.null_stiffness_nm_per_rad * (self._q0 - q) - cfg.null_damping_nms_per_rad * dq
        )
        tau_null -= J.T @ (J_pinv_T @ tau_null)
        if cfg.feedforward_inertia > 0.0:
            # M(q) q̈ + C q̇ + g in one pass, q̈ = J⁺ a the least-norm joint accelerations of the
            # pattern's; the rate of J (J̇ q̇) is left out, as it is at these speeds.
            ddq = (cfg.feedforward_inertia * (R_t[:, :2] @ dduv)) @ J_pinv_T[:3]
            dynamics = pin.rnea(pin_model, pin_data, q, dq, ddq)
        else:
            dynamics = pin.nonLinearEffects(pin_model, pin_data, q, dq)  # C q̇ + g
        tau = J.T @ F_m + dynamics + tau_null

        Rt = R.T
        return Output(
            tau=tau,
            phase=self.phase,
            f_target_n=f_target,
            f_measured_n=f_measured,
            n_target_world=n.copy(),
            v_tool=np.concatenate([Rt @ v[:3], Rt @ v[3:]]),
            p_ref_world=self.ref.p.copy(),
            p_path_world=p_path,
            pose_error=e_x,
            stiffness_scale=k_imp,
            k_trans_n_per_m=k_t,
            kp_force=cfg.kp_force * k_src,
            friction_mu=mu,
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
