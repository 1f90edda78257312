"""Kinematics, the null-space posture and the inverse dynamics of the paper's controller:

    τ = Jᵀ F_m + C(q, q̇) q̇ + g(q) + N(q)·τ_null,    τ_null = K_q (q₀ − q) − D_q q̇

with N = I − Jᵀ (J⁺)ᵀ the projector onto the null space of J (J⁺ = Jᵀ (J Jᵀ + εI)⁻¹), so that
the posture term pulls towards the start posture without disturbing the tool. With the
pattern's inertia feed-forward on, C q̇ + g becomes M(q) q̈ + C q̇ + g for q̈ = J⁺ a (one RNEA
pass).

Pinocchio computes one pass per tick (:meth:`ArmDynamics.kinematics`, called from Python); the
rest is compiled (the ``*_k`` kernels, :mod:`jit`): (J⁺)ᵀ by a Cholesky solve of the symmetric
positive definite J Jᵀ + εI, the projection and the torque's sum.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.robot import RobotModel
from services.controller.config import ControllerConfig
from services.controller.jit import kernel

try:  # numpy.linalg.solve's own kernel, without its per-call checks (~10 µs of ~17 here)
    from numpy.linalg import _umath_linalg

    def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """a⁻¹ b for a float64 (n, n) and (n, m): the LAPACK gesv that np.linalg.solve runs."""
        return _umath_linalg.solve(a, b, signature="dd->d")

except ImportError:  # a numpy without that module: the public function, the same result
    solve = np.linalg.solve


@kernel
def pinv_T_k(J, eps: float, out) -> None:
    """out (6, n) = (J⁺)ᵀ = (J Jᵀ + εI)⁻¹ J for J (6, n): Cholesky L Lᵀ of J Jᵀ + εI, then two
    triangular solves per column of J."""
    m, n = J.shape
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            a = eps if i == j else 0.0
            for k in range(n):
                a += J[i, k] * J[j, k]
            for k in range(j):
                a -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = np.sqrt(a)
            else:
                L[i, j] = a / L[j, j]
    for c in range(n):
        for i in range(m):  # L y = J[:, c]
            a = J[i, c]
            for k in range(i):
                a -= L[i, k] * out[k, c]
            out[i, c] = a / L[i, i]
        for i in range(m - 1, -1, -1):  # Lᵀ x = y
            a = out[i, c]
            for k in range(i + 1, m):
                a -= L[k, i] * out[k, c]
            out[i, c] = a / L[i, i]


@kernel
def posture_k(q, dq, q0, J, J_pinv_T, k: float, d: float, out) -> None:
    """out (n,) = N·(K_q (q₀ − q) − D_q q̇) with N = I − Jᵀ (J⁺)ᵀ (:meth:`ArmDynamics.posture`)."""
    m, n = J.shape
    for i in range(n):
        out[i] = k * (q0[i] - q[i]) - d * dq[i]
    y = np.zeros(m)
    for r in range(m):
        a = 0.0
        for i in range(n):
            a += J_pinv_T[r, i] * out[i]
        y[r] = a
    for i in range(n):
        a = 0.0
        for r in range(m):
            a += J[r, i] * y[r]
        out[i] -= a


@kernel
def jt_dot_k(J, F, out) -> None:
    """out (n,) = Jᵀ F for J (6, n), F (6,)."""
    m, n = J.shape
    for i in range(n):
        a = 0.0
        for r in range(m):
            a += J[r, i] * F[r]
        out[i] = a


class ArmDynamics:
    """The arm's kinematics at the tool point and the torque of the control law."""

    def __init__(self, model: RobotModel, config: ControllerConfig) -> None:
        self.model = model
        self._pin_model, self._pin_data, self._tool = model.model, model.data, model.tool_id
        self._eps = float(config.pinv_damping)
        self._k_null = config.null_stiffness_nm_per_rad
        self._d_null = config.null_damping_nms_per_rad

    def kinematics(self, q: np.ndarray) -> tuple[list[float], np.ndarray, np.ndarray]:
        """``(p (3,) list, R (3, 3), J (6, n))`` of the tool point at ``q``: world position,
        rotation and the world-aligned Jacobian (rows linear, angular)."""
        m, d, tool = self._pin_model, self._pin_data, self._tool
        pin.computeJointJacobians(m, d, q)
        T = pin.updateFramePlacement(m, d, tool)  # the tool frame only: the others are unused
        J = pin.getFrameJacobian(m, d, tool, pin.LOCAL_WORLD_ALIGNED)
        return T.translation.tolist(), T.rotation.copy(), J

    def pinv_T(self, J: np.ndarray) -> np.ndarray:
        """(J⁺)ᵀ = (J Jᵀ + εI)⁻¹ J, (6, n)."""
        out = np.empty((6, J.shape[1]))
        pinv_T_k(np.asarray(J, float), self._eps, out)
        return out

    def posture(
        self, q: np.ndarray, dq: np.ndarray, q0: list[float], J: np.ndarray, J_pinv_T: np.ndarray
    ) -> np.ndarray:
        """N·(K_q (q₀ − q) − D_q q̇), (7,): the posture torque projected on J's null space."""
        out = np.empty(J.shape[1])
        args = (np.asarray(q, float), np.asarray(dq, float), np.asarray(q0, float))
        posture_k(*args, J, J_pinv_T, self._k_null, self._d_null, out)
        return out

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
        jt = np.empty(J.shape[1])
        jt_dot_k(J, np.asarray(wrench, float), jt)
        return jt + dynamics + posture

    @staticmethod
    def feedforward_acceleration(
        a_world: np.ndarray, share: float, J_pinv_T: np.ndarray
    ) -> np.ndarray:
        """q̈ = J⁺ (share·a) (7,), the least-norm joint accelerations of a tool acceleration
        ``a_world`` (3,) [m/s²]; the rate of J (J̇ q̇) is left out, as it is at these speeds."""
        return (share * a_world).dot(J_pinv_T[:3])
