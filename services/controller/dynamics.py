"""Kinematics, the null-space posture and the inverse dynamics of the paper's controller:

    τ = Jᵀ F_m + C(q, q̇) q̇ + g(q) + N(q)·τ_null,    τ_null = K_q (q₀ − q) − D_q q̇

with N = I − Jᵀ (J⁺)ᵀ the projector onto the null space of J (J⁺ = Jᵀ (J Jᵀ + εI)⁻¹), so that
the posture term pulls towards the start posture without disturbing the tool. With the
pattern's inertia feed-forward on, C q̇ + g becomes M(q) q̈ + C q̇ + g for q̈ = J⁺ a (one RNEA
pass).

Pinocchio computes one pass per tick (:meth:`ArmDynamics.kinematics`); the matrix products are
numpy's ``dot`` (the kernels of ``@``, without its per-call overhead).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.robot import RobotModel
from services.controller.config import ControllerConfig

try:  # numpy.linalg.solve's own kernel, without its per-call checks (~10 µs of ~17 here)
    from numpy.linalg import _umath_linalg

    def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """a⁻¹ b for a float64 (n, n) and (n, m): the LAPACK gesv that np.linalg.solve runs."""
        return _umath_linalg.solve(a, b, signature="dd->d")

except ImportError:  # a numpy without that module: the public function, the same result
    solve = np.linalg.solve


class ArmDynamics:
    """The arm's kinematics at the tool point and the torque of the control law."""

    def __init__(self, model: RobotModel, config: ControllerConfig) -> None:
        self.model = model
        self._pin_model, self._pin_data, self._tool = model.model, model.data, model.tool_id
        self._eps = config.pinv_damping * np.eye(6)
        self._k_null = config.null_stiffness_nm_per_rad
        self._d_null = config.null_damping_nms_per_rad

    def kinematics(self, q: np.ndarray) -> tuple[list[float], np.ndarray, np.ndarray]:
        """``(p (3,) list, R (3, 3), J (6, 7))`` of the tool point at ``q``: world position,
        rotation and the world-aligned Jacobian (rows linear, angular)."""
        m, d, tool = self._pin_model, self._pin_data, self._tool
        pin.computeJointJacobians(m, d, q)
        T = pin.updateFramePlacement(m, d, tool)  # the tool frame only: the others are unused
        J = pin.getFrameJacobian(m, d, tool, pin.LOCAL_WORLD_ALIGNED)
        return T.translation.tolist(), T.rotation.copy(), J

    def pinv_T(self, J: np.ndarray) -> np.ndarray:
        """(J⁺)ᵀ = (J Jᵀ + εI)⁻¹ J, (6, 7)."""
        JJt = J.dot(J.T)
        JJt += self._eps
        return solve(JJt, J)

    def posture(
        self, q: np.ndarray, dq: np.ndarray, q0: list[float], J: np.ndarray, J_pinv_T: np.ndarray
    ) -> np.ndarray:
        """N·(K_q (q₀ − q) − D_q q̇), (7,): the posture torque projected on J's null space."""
        k, d = self._k_null, self._d_null
        tau = np.array(
            [k * (a - b) - d * c for a, b, c in zip(q0, q.tolist(), dq.tolist(), strict=True)]
        )
        tau -= J.T.dot(J_pinv_T.dot(tau))
        return tau

    def torque(
        self,
        wrench: list[float],
        q: np.ndarray,
        dq: np.ndarray,
        J: np.ndarray,
        posture: np.ndarray,
        ddq: np.ndarray | None = None,
    ) -> np.ndarray:
        """τ = Jᵀ F_m + C q̇ + g + posture, (7,); with joint accelerations ``ddq`` (7,) the
        dynamics are M(q) q̈ + C q̇ + g (RNEA)."""
        m, d = self._pin_model, self._pin_data
        if ddq is None:
            dynamics = pin.nonLinearEffects(m, d, q, dq)  # C q̇ + g
        else:
            dynamics = pin.rnea(m, d, q, dq, ddq)
        return J.T.dot(np.array(wrench)) + dynamics + posture

    @staticmethod
    def feedforward_acceleration(
        a_world: np.ndarray, share: float, J_pinv_T: np.ndarray
    ) -> np.ndarray:
        """q̈ = J⁺ (share·a) (7,), the least-norm joint accelerations of a tool acceleration
        ``a_world`` (3,) [m/s²]; the rate of J (J̇ q̇) is left out, as it is at these speeds."""
        return (share * a_world).dot(J_pinv_T[:3])
