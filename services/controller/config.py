"""Every gain and threshold of the force-impedance controller: :class:`ControllerConfig`.

One flat frozen dataclass: the ``[controller]`` table of ``comply.toml`` (unknown keys and bad
values are errors naming the key, :mod:`common.config`). The rule modules (:mod:`sources`,
:mod:`normal`, :mod:`impedance`, :mod:`dynamics`, :mod:`adaptive`) take their numbers from here;
none is a constant of the code. The only literals left in them are numerical guards that are no
gains (a norm below 1e-12 has no direction; a stiffness floor of 1e-9 N/m against division by
zero).
"""

from __future__ import annotations

from dataclasses import dataclass

from common.config import check, from_dict, setting, table_data
from common.errors import ConfigError
from common.messages import BATCH_MAX_ROWS


@dataclass(frozen=True)
class ControllerConfig:
    """Every gain of the force-impedance controller, at its maximum (normal mode).

    Impedance (the robot's stiffness while wiping):
    k_trans_n_per_m, k_rot_nm_per_rad: K_c, translational / rotational.
    d_trans_ns_per_m, d_rot_nms_per_rad: D_c.
    m_trans_kg, m_rot_kgm2: M_c (acts on the rate of the velocity error; 0 = off).
    velocity_error_filter_s: time constant of the low-pass filter on that rate, d/dt(V_d − V)
        (a raw difference of a measured velocity at 1 kHz is noise) [s].
    max_pose_error_m, max_pose_error_rad: bound of the reference pose's error to the measured
        pose, ∫(V_d − V); a blocked tool makes the reference wait instead of winding up, so the
        force stays bounded by K_c·max_error [m, rad].
    feedforward_inertia: share of the pattern's acceleration fed forward through the arm's
        mass matrix, τ += M(q)·J⁺·a_VMP [-] (0: off).
    feedforward_friction: share of the estimated sliding friction μ̂·N (N the measured pressing
        force, at most F_d + ``press_margin_n``) pushed along the pattern's velocity while in
        contact [-] (0: off); it scales with the stiffness as K_c does.
    d_floor_fraction: share of D_c kept when compliant, so a released arm is still damped (the
        paper lets every parameter reach 0; a real arm should not float undamped).

    Velocity sources:
    kp_force, ki_force, kd_force: force PID [m/s per N, per N·s, per N/s].
    force_integral_limit_ns: bound of the force PID's integral of the force error [N·s].
    pid_derivative_filter_s: time constant of the PIDs' filtered derivative [s].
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
    kp_dir, ki_dir, kd_dir: force-direction PID [rad/s per rad, per rad·s, per rad/s].
    dir_integral_limit_rad_s: bound of its integral [rad·s]; dir_velocity_limit_rad_s bounds
        the norm of V_r [rad/s].
    kp_torque, ki_torque, kd_torque: contact-moment PID [rad/s per N·m, per N·m·s, per N·m/s];
        torque_integral_limit_nms bounds its integral [N·m·s]; torque_velocity_limit_rad_s
        bounds the norm of V_t [rad/s]; moment_target_nm: the target moment τ_d about the
        tool's x and y [N·m].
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
        gives the sliding velocity of the contact [s]; below cop_min_force_n of pressing
        (tool z) the moments are noise and the centre of pressure is taken at the tool point.
    sliding_min_speed_m_s: a contact slower than this has no sliding direction (no friction
        correction of n̂, no friction sample) [m/s].
    slide_max_normal_share: a contact velocity whose part along n̂ exceeds this share of its
        speed (0.866 ≈ sin 60°: more than 60° out of the tangent plane) is an approach or a
        lift-off, not sliding [-].
    slip_speed_m_s: sliding speed from which friction is the full μN [m/s]. Slower, friction
        is taken to grow linearly with the speed (a regularised Coulomb law; the simulated
        sponge rubs with 0.12 N per N of pressing at 5–10 mm/s, 0.29 at 10–20, 0.47–0.49 from
        20 mm/s up), in the surface-normal estimate's friction correction, and μ is learned
        only from faster sliding. With the full μN at any speed n̂ tilted by up to 21° before
        each reversal of a line on a flat table.
    friction_mu_init, friction_prior_weight_n2: the friction regression's prior μ and its
        weight [-, N²]; friction_forgetting: weight kept per sample (0.999 at 1 kHz ≈ 1 s of
        memory) [-]; friction_min_normal_n: samples need this much pressing [N];
        friction_max_ratio: a sample with more tangential than this × normal force is an edge
        or an obstacle, not friction, and is skipped [-].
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
        task-space approach never brought it back.
        0 stiffness and damping: no bound.

    Adaptation and posture:
    drop_s: max → 0 in adaptive mode [s]; recover_s: 0 → max in recovery mode [s].
    compliant_fraction: impedance share used by the ``fixed_compliant`` baseline.
    null_stiffness_nm_per_rad, null_damping_nms_per_rad: posture control in the null space.
    pinv_damping: added to the diagonal of J Jᵀ in the pseudo-inverse, so it stays regular
        near singular postures [m², as J Jᵀ's linear block].
    max_elapsed_ticks: the longest time one step integrates over, in control periods: the
        bridge's watchdog (20 ticks by default) holds the robot after that many missed
        commands anyway, and integrating a long stall in one step would jump the reference
        pose and the PID integrals.

    Planned approach (:mod:`~services.controller.approach`), before the law starts:
    approach_hover_m: the approach ends this far above the pattern's first point on the task
        plane, in the wiping orientation [m]; the law's own slow landing follows.
    approach_skip_m, approach_skip_rad: no approach when the tool starts within this distance
        of that point across the task plane, between this distance below the task plane and
        this much above the hover height, and within this angle of the wiping orientation
        [m, rad]: the sim's start, a few millimetres above the first point, turned to the
        surface's normal there (0.56 rad from the task plane's on
        ``deploy/scenarios/wave_sharp.toml``).
    approach_speed_max_m_s, approach_rate_max_rad_s: peak tool speed and turn rate of the
        approach [m/s, rad/s].
    approach_joint_speed_share: peak joint speed of the approach, as a share of each joint's
        velocity limit (estimated along the path by differential inverse kinematics) [-].
    approach_min_s: the shortest segment [s].
    approach_done_m, approach_timeout_s: the law takes over once the plan is over and the tool
        within approach_done_m of its end, or approach_timeout_s after the plan's end [m, s].

    Joint limits (every tick, every law, before the torque guard; the limits are the arm's):
    joint_margin_rad: inside this distance of a joint's position limit a spring pushes the
        joint back, reaching ``joint_margin_torque_share`` of its torque limit at the limit
        itself; joint_margin_damping_nms_per_rad damps its motion towards the limit there
        [rad, -, N·m·s/rad].
    velocity_damping_from: from this share of a joint's velocity limit its motion is damped,
        reaching ``velocity_damping_torque_share`` of its torque limit at
        ``velocity_clamp_from`` [-, -];
    velocity_clamp_from: above ``velocity_damping_from`` the joint's acceleration is also
        bounded (through the arm's mass matrix) so that its speed only approaches this share
        of the velocity limit, within velocity_clamp_horizon_s, and comes down if above [-, s];
        it counts on velocity_clamp_rate_share of the joint's torque-rate limit to brake (the
        other joints' torques ramp too, and the mass matrix couples them: with a share of 1
        joint 3 of the Panda overshot its limit by 18 % from a far start, with 0.3 it held) [-].

    Pattern (VMP):
    vmp_kernels: kernels of the pattern's VMP; vmp_width: their width relative to their
        spacing; vmp_ridge: the fit's regularisation; vmp_fit_samples_per_kernel: samples of
        the pattern the VMP is fitted to, per kernel.
    """

    k_trans_n_per_m: float = setting(2000.0, ge=0, unit="N/m")
    k_rot_nm_per_rad: float = setting(60.0, ge=0, unit="N·m/rad")
    d_trans_ns_per_m: float = setting(90.0, ge=0, unit="N·s/m")
    d_rot_nms_per_rad: float = setting(3.0, ge=0, unit="N·m·s/rad")
    m_trans_kg: float = setting(0.0, ge=0, unit="kg")
    m_rot_kgm2: float = setting(0.0, ge=0, unit="kg·m²")
    velocity_error_filter_s: float = setting(0.005, ge=0, unit="s")
    max_pose_error_m: float = setting(0.03, ge=0, unit="m")
    max_pose_error_rad: float = setting(0.3, ge=0, unit="rad")
    feedforward_inertia: float = setting(0.0, ge=0, le=1)
    feedforward_friction: float = setting(0.0, ge=0, le=1)
    d_floor_fraction: float = setting(0.1, ge=0, le=1)
    kp_force: float = setting(0.03, ge=0)
    ki_force: float = setting(0.05, ge=0)
    kd_force: float = setting(0.0, ge=0)
    force_integral_limit_ns: float = setting(20.0, ge=0, unit="N·s")
    pid_derivative_filter_s: float = setting(0.01, ge=0, unit="s")
    force_velocity_limit_m_s: float = setting(0.15, ge=0, unit="m/s")
    approach_speed_m_s: float = setting(0.05, ge=0, unit="m/s")
    far_approach_speed_m_s: float = setting(0.2, ge=0, unit="m/s")
    approach_near_m: float = setting(0.05, gt=0, unit="m")
    contact_ramp_s: float = setting(0.3, gt=0, unit="s")
    kp_dir: float = setting(2.0, ge=0)
    ki_dir: float = setting(0.0, ge=0)
    kd_dir: float = setting(0.0, ge=0)
    dir_integral_limit_rad_s: float = setting(0.5, ge=0, unit="rad·s")
    dir_velocity_limit_rad_s: float = setting(1.0, ge=0, unit="rad/s")
    kp_torque: float = setting(0.5, ge=0)
    ki_torque: float = setting(0.0, ge=0)
    kd_torque: float = setting(0.0, ge=0)
    torque_integral_limit_nms: float = setting(1.0, ge=0, unit="N·m·s")
    torque_velocity_limit_rad_s: float = setting(0.5, ge=0, unit="rad/s")
    moment_target_nm: tuple[float, ...] = setting((0.0, 0.0))
    k_track_per_s: float = setting(4.0, ge=0, unit="1/s")
    track_velocity_limit_m_s: float = setting(0.05, ge=0, unit="m/s")
    n_filter_s: float = setting(0.1, ge=0, unit="s")
    n_relax_s: float = setting(0.5, ge=0, unit="s")
    max_tilt_deg: float = setting(30.0, gt=0, le=90, unit="deg")
    cop_filter_s: float = setting(0.02, ge=0, unit="s")
    cop_min_force_n: float = setting(2.0, ge=0, unit="N")
    sliding_min_speed_m_s: float = setting(1e-4, ge=0, unit="m/s")
    slide_max_normal_share: float = setting(0.866, ge=0, le=1)
    slip_speed_m_s: float = setting(0.02, ge=0, unit="m/s")
    friction_mu_init: float = setting(0.3, ge=0)
    friction_prior_weight_n2: float = setting(10.0, ge=0, unit="N²")
    friction_forgetting: float = setting(0.999, gt=0, le=1)
    friction_min_normal_n: float = setting(2.0, ge=0, unit="N")
    friction_max_ratio: float = setting(1.5, ge=0)
    contact_force_n: float = setting(1.0, ge=0, unit="N")
    press_margin_n: float = setting(5.0, ge=0, unit="N")
    ramp_hold_force: float = setting(1.0, ge=0, le=1)
    integrate_force_in_recovery: bool = setting(False)
    workspace_margin_m: float = setting(0.1, ge=0, unit="m")
    workspace_stiffness_n_per_m: float = setting(1000.0, ge=0, unit="N/m")
    workspace_damping_ns_per_m: float = setting(100.0, ge=0, unit="N·s/m")
    drop_s: float = setting(0.25, gt=0, unit="s")
    recover_s: float = setting(3.0, gt=0, unit="s")
    compliant_fraction: float = setting(0.1, ge=0, le=1)
    null_stiffness_nm_per_rad: float = setting(5.0, ge=0, unit="N·m/rad")
    null_damping_nms_per_rad: float = setting(1.0, ge=0, unit="N·m·s/rad")
    pinv_damping: float = setting(1e-6, ge=0)
    max_elapsed_ticks: int = setting(20, ge=1)
    approach_hover_m: float = setting(0.03, ge=0, unit="m")
    approach_skip_m: float = setting(0.02, ge=0, unit="m")
    approach_skip_rad: float = setting(0.6, ge=0, unit="rad")
    approach_speed_max_m_s: float = setting(0.25, gt=0, unit="m/s")
    approach_rate_max_rad_s: float = setting(0.5, gt=0, unit="rad/s")
    approach_joint_speed_share: float = setting(0.4, gt=0, le=1)
    approach_min_s: float = setting(0.5, gt=0, unit="s")
    approach_done_m: float = setting(0.005, gt=0, unit="m")
    approach_timeout_s: float = setting(2.0, ge=0, unit="s")
    joint_margin_rad: float = setting(0.1, ge=0, unit="rad")
    joint_margin_torque_share: float = setting(0.3, ge=0, le=1)
    joint_margin_damping_nms_per_rad: float = setting(5.0, ge=0, unit="N·m·s/rad")
    velocity_damping_from: float = setting(0.6, gt=0, lt=1)
    velocity_clamp_from: float = setting(0.9, gt=0, le=1)
    velocity_damping_torque_share: float = setting(0.5, ge=0, le=1)
    velocity_clamp_horizon_s: float = setting(0.01, gt=0, unit="s")
    velocity_clamp_rate_share: float = setting(0.3, gt=0, le=1)
    vmp_kernels: int = setting(40, ge=2)
    vmp_width: float = setting(1.0, gt=0)
    vmp_ridge: float = setting(1e-8, ge=0)
    vmp_fit_samples_per_kernel: int = setting(8, ge=1)

    def __post_init__(self) -> None:
        check(self)
        if len(self.moment_target_nm) != 2:
            raise ConfigError(
                f"moment_target_nm = {list(self.moment_target_nm)}: expected 2 numbers (about "
                "the tool's x and y) [N·m]"
            )
        if self.velocity_clamp_from <= self.velocity_damping_from:
            raise ConfigError(
                f"velocity_clamp_from = {self.velocity_clamp_from}: expected more than "
                f"velocity_damping_from = {self.velocity_damping_from}"
            )


@dataclass(frozen=True)
class TimingConfig:
    """Timing of the controller service: the ``[controller.timing]`` table of ``comply.toml``.

    state_timeout_s: longest wait for a state [s] (it blocks, no polling; also how often stop
        is checked).
    mode_timeout_s: after the first mode message, go compliant if none came for this long [s].
    max_state_jump_ticks: a state this many ticks past the newest one answered is refused as
        from the future (a stalled realtime loop skips far fewer); a tick that goes back starts
        a new timeline (the bridge restarted).
    task_lead_s: a task stamped more than this past the newest state's ``t_sim`` is refused as
        from the future [s] (the supervisor stamps its task 0).
    telemetry_every_ticks: the telemetry of the ticks ``(k − 1)·E + 1 … k·E`` goes out in one
        ``telemetry_batch``, published with the command of tick ``k·E`` (1 to
        ``BATCH_MAX_ROWS``; set it to the predictor's scoring period, 11 ticks by default, or a
        divisor of it: each due tick's telemetry then reaches the predictor with that tick's
        command, as one message per tick would).
    telemetry_flush_s: a batch not yet full goes out when no state came for this long [s]
        (a bridge that paused, the episode's end; with ``telemetry_every_ticks`` a divisor of
        the scoring period, a lockstep bridge waiting for a decision has nothing pending).
    """

    state_timeout_s: float = setting(0.2, gt=0, le=10, unit="s")
    mode_timeout_s: float = setting(2.0, gt=0, le=60, unit="s")
    max_state_jump_ticks: int = setting(10_000, ge=1)
    task_lead_s: float = setting(1.0, ge=0, unit="s")
    telemetry_every_ticks: int = setting(11, ge=1, le=BATCH_MAX_ROWS)
    telemetry_flush_s: float = setting(0.02, gt=0, le=10, unit="s")

    def __post_init__(self) -> None:
        check(self)


def load_config(path: str | None) -> tuple[ControllerConfig, TimingConfig]:
    """The control law's gains (table ``[controller]`` of config file ``path``) and the
    service's timing (its sub-table ``[controller.timing]``); the defaults for ``path`` None or
    a table the file lacks. ConfigError naming the file and the key."""
    data = table_data(path, "controller")
    try:
        timing = from_dict(TimingConfig, data.pop("timing", {}), "controller.timing.")
        return from_dict(ControllerConfig, data, "controller."), timing
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
