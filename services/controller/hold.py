"""Hold controller: keep the tool's pose in the tangent plane and press with a constant force.

The first controller of the project and the reference for the F/T sensor test: a Cartesian
impedance in the tangent directions and the orientation, pure force along the pressing axis, so
that in steady state the contact force along that axis equals the commanded push exactly.

    F_m = K_t (I − n nᵀ)(p₀ − p) − D v + f_push n          (linear, world)
    M_m = K_r log(R₀ Rᵀ) − D_r ω                            (angular, world)
    τ   = Jᵀ [F_m; M_m] + C(q, q̇) q̇ + g(q) + N (K_q (q₀ − q) − D_q q̇)

with n the tool z axis at the start (into the surface) and N the null-space projector of J.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.config import check, setting
from common.robot import RobotModel


@dataclass(frozen=True)
class HoldConfig:
    """Gains of the hold controller.

    push_n: force the tool presses along its z axis into the surface [N].
    stiffness_n_per_m: tangential stiffness K_t [N/m].
    damping_ns_per_m: translational damping D, all three axes [N·s/m].
    rot_stiffness_nm_per_rad: orientation stiffness K_r [N·m/rad].
    rot_damping_nms_per_rad: orientation damping D_r [N·m·s/rad].
    null_stiffness_nm_per_rad / null_damping_nms_per_rad: posture K_q, D_q in the null space.
    """

    push_n: float = setting(10.0, ge=0, unit="N")
    stiffness_n_per_m: float = setting(1500.0, ge=0, unit="N/m")
    damping_ns_per_m: float = setting(60.0, ge=0, unit="N·s/m")
    rot_stiffness_nm_per_rad: float = setting(40.0, ge=0, unit="N·m/rad")
    rot_damping_nms_per_rad: float = setting(2.0, ge=0, unit="N·m·s/rad")
    null_stiffness_nm_per_rad: float = setting(5.0, ge=0, unit="N·m/rad")
    null_damping_nms_per_rad: float = setting(1.0, ge=0, unit="N·m·s/rad")

    def __post_init__(self) -> None:
        check(self)


class HoldController:
    """Holds the pose of the first state it sees and presses along the tool z axis."""

    def __init__(self, model: RobotModel, config: HoldConfig = HoldConfig()) -> None:
        self.model = model
        self.config = config
        self.q0: np.ndarray | None = None
        self.p0 = np.zeros(3)
        self.R0 = np.eye(3)

    def torque(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Joint torques (n,) [N·m] for joint positions ``q`` and velocities ``dq``."""
        cfg, model = self.config, self.model
        p, R = model.tool_pose(q)
        if self.q0 is None:
            self.q0, self.p0, self.R0 = q.copy(), p, R
        J = model.tool_jacobian(q)  # (6, 7), world-aligned at the tool point
        v = J @ dq  # (6,) linear, angular
        n = self.R0[:, 2]
        P_t = np.eye(3) - np.outer(n, n)
        f = cfg.stiffness_n_per_m * P_t @ (self.p0 - p) - cfg.damping_ns_per_m * v[:3]
        f += cfg.push_n * n
        m = cfg.rot_stiffness_nm_per_rad * pin.log3(self.R0 @ R.T)
        m -= cfg.rot_damping_nms_per_rad * v[3:]
        J_pinv = J.T @ np.linalg.inv(J @ J.T + 1e-6 * np.eye(6))  # (7, 6)
        N = np.eye(model.dof) - J.T @ J_pinv.T
        posture = cfg.null_stiffness_nm_per_rad * (self.q0 - q) - cfg.null_damping_nms_per_rad * dq
        return J.T @ np.r_[f, m] + model.nonlinear_effects(q, dq) + N @ posture
