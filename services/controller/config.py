"""Every gain and threshold of the force-impedance controller: :class:`ControllerConfig`.

One flat frozen dataclass, read from TOML by ``comply controller --config`` (unknown keys and bad
values are errors naming the key). The rule modules (:mod:`sources`, :mod:`normal`,
:mod:`impedance`, :mod:`dynamics`, :mod:`adaptive`) take their numbers from here; none is a
constant of the code. The only literals left in them are numerical guards that are no gains
(a norm below 1e-12 has no direction; a stiffness floor of 1e-9 N/m against division by zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from common.errors import ConfigError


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

    Pattern (VMP):
    vmp_kernels: kernels of the pattern's VMP; vmp_width: their width relative to their
        spacing; vmp_ridge: the fit's regularisation; vmp_fit_samples_per_kernel: samples of
        the pattern the VMP is fitted to, per kernel.
    """

    k_trans_n_per_m: float = 2000.0
    k_rot_nm_per_rad: float = 60.0
    d_trans_ns_per_m: float = 90.0
    d_rot_nms_per_rad: float = 3.0
    m_trans_kg: float = 0.0
    m_rot_kgm2: float = 0.0
    velocity_error_filter_s: float = 0.005
    max_pose_error_m: float = 0.03
    max_pose_error_rad: float = 0.3
    feedforward_inertia: float = 0.0
    feedforward_friction: float = 0.0
    d_floor_fraction: float = 0.1
    kp_force: float = 0.03
    ki_force: float = 0.05
    kd_force: float = 0.0
    force_integral_limit_ns: float = 20.0
    pid_derivative_filter_s: float = 0.01
    force_velocity_limit_m_s: float = 0.15
    approach_speed_m_s: float = 0.05
    far_approach_speed_m_s: float = 0.2
    approach_near_m: float = 0.05
    contact_ramp_s: float = 0.3
    kp_dir: float = 2.0
    ki_dir: float = 0.0
    kd_dir: float = 0.0
    dir_integral_limit_rad_s: float = 0.5
    dir_velocity_limit_rad_s: float = 1.0
    kp_torque: float = 0.5
    ki_torque: float = 0.0
    kd_torque: float = 0.0
    torque_integral_limit_nms: float = 1.0
    torque_velocity_limit_rad_s: float = 0.5
    moment_target_nm: tuple[float, ...] = (0.0, 0.0)
    k_track_per_s: float = 4.0
    track_velocity_limit_m_s: float = 0.05
    n_filter_s: float = 0.1
    n_relax_s: float = 0.5
    max_tilt_deg: float = 30.0
    cop_filter_s: float = 0.02
    cop_min_force_n: float = 2.0
    sliding_min_speed_m_s: float = 1e-4
    slide_max_normal_share: float = 0.866
    slip_speed_m_s: float = 0.02
    friction_mu_init: float = 0.3
    friction_prior_weight_n2: float = 10.0
    friction_forgetting: float = 0.999
    friction_min_normal_n: float = 2.0
    friction_max_ratio: float = 1.5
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
    pinv_damping: float = 1e-6
    max_elapsed_ticks: int = 20
    vmp_kernels: int = 40
    vmp_width: float = 1.0
    vmp_ridge: float = 1e-8
    vmp_fit_samples_per_kernel: int = 8

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if isinstance(v, tuple):
                if len(v) != 2 or not all(
                    isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                    for x in v
                ):
                    raise ConfigError(f"controller.{f.name} = {v!r} must be 2 finite numbers")
                object.__setattr__(self, f.name, tuple(float(x) for x in v))
                continue
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"controller.{f.name} = {v!r} must be finite and >= 0")
        for name in (
            "d_floor_fraction",
            "compliant_fraction",
            "feedforward_inertia",
            "feedforward_friction",
            "ramp_hold_force",
            "friction_forgetting",
            "slide_max_normal_share",
        ):
            if getattr(self, name) > 1:
                raise ConfigError(f"controller.{name} must be in [0, 1]")
        for name in (
            "drop_s",
            "recover_s",
            "contact_ramp_s",
            "approach_near_m",
            "friction_forgetting",
            "vmp_width",
        ):
            if getattr(self, name) <= 0:
                unit = {"approach_near_m": " m", "friction_forgetting": "", "vmp_width": ""}
                raise ConfigError(f"controller.{name} must be > 0{unit.get(name, ' s')}")
        if not 0 < self.max_tilt_deg <= 90:
            raise ConfigError(f"controller.max_tilt_deg = {self.max_tilt_deg} must be in (0, 90]")
        for name, least in (
            ("max_elapsed_ticks", 1),
            ("vmp_kernels", 2),
            ("vmp_fit_samples_per_kernel", 1),
        ):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < least:
                raise ConfigError(f"controller.{name} must be an integer >= {least}")
