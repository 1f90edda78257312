"""The task-space impedance law of the paper, on velocity sources.

    F_m = D_c (V_d − V) + K_c ∫(V_d − V) dt + M_c d/dt (V_d − V)

The integral of the velocity error is kept as a reference pose (p_ref, R_ref) integrated from
the desired twist V_d, so that ∫(V_d − V) = (p_ref − p, log(R_ref Rᵀ)) exactly, without drift.
The torque is τ = Jᵀ F_m + C(q, q̇)q̇ + g(q) + N(q)·τ_null (the paper's inverse dynamics).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from common.spatial import norm3


def impedance_wrench(
    pose_error: np.ndarray,
    velocity_error: np.ndarray,
    velocity_error_rate: np.ndarray,
    stiffness: np.ndarray,
    damping: np.ndarray,
    inertia: np.ndarray,
) -> np.ndarray:
    """F_m = K_c·e_x + D_c·e_v + M_c·ė_v with diagonal gains; all arguments (6,) or scalars.

    pose_error: ∫(V_d − V) [m, rad]; velocity_error: V_d − V [m/s, rad/s];
    velocity_error_rate: d/dt (V_d − V) [m/s², rad/s²]. Gains in N/m, N·s/m, kg (linear rows)
    and N·m/rad, N·m·s/rad, kg·m² (angular rows). Returns the wrench (force, moment) [N, N·m].
    """
    return stiffness * pose_error + damping * velocity_error + inertia * velocity_error_rate


@dataclass
class ReferencePose:
    """The integral state of the impedance law: a pose integrated from V_d.

    max_error_m / max_error_rad: bound of |p_ref − p| and of the rotation error; when the tool is
    blocked, the reference waits for it instead of winding up (the force stays bounded by
    K_c·max_error).
    """

    max_error_m: float = 0.03
    max_error_rad: float = 0.3
    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def reset(self, p_world: np.ndarray, R_world: np.ndarray) -> None:
        """Put the reference on the measured pose (no pose error)."""
        self.p = np.array(p_world, dtype=float)
        self.R = np.array(R_world, dtype=float)

    def integrate(self, v_d: np.ndarray, dt_s: float, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Advance by the desired twist ``v_d`` (6,) over ``dt_s``; return the pose error (6,).

        The error is (p_ref − p, log(R_ref Rᵀ)) in world, clamped to the bounds (the reference is
        pulled back along with it).
        """
        self.p = self.p + v_d[:3] * dt_s
        self.R = pin.exp3(v_d[3:] * dt_s) @ self.R
        e_p = self.p - p
        n = norm3(e_p)
        if n > self.max_error_m:
            e_p *= self.max_error_m / n
            self.p = p + e_p
        e_r = pin.log3(self.R @ R.T)
        n = norm3(e_r)
        if n > self.max_error_rad:
            e_r *= self.max_error_rad / n
            self.R = pin.exp3(e_r) @ R
        return np.concatenate([e_p, e_r])
