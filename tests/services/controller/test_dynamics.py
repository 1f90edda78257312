"""Kinematics, null-space posture and inverse dynamics (services/controller/dynamics.py) against
the robot model and the closed forms."""

import numpy as np
import pinocchio as pin

from common.robot import N_JOINTS, Q_READY, RobotModel
from services.controller.config import ControllerConfig
from services.controller.dynamics import ArmDynamics, solve

CFG = ControllerConfig()
MODEL = RobotModel()
RNG = np.random.default_rng(7)
Q = Q_READY + np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2, 0.1])
DQ = RNG.uniform(-0.5, 0.5, N_JOINTS)


def test_the_null_space_solve_is_numpy_s_to_the_bit():
    for _ in range(50):
        J = RNG.standard_normal((6, 7))
        A = J @ J.T + 1e-6 * np.eye(6)
        np.testing.assert_array_equal(solve(A, J), np.linalg.solve(A, J))


def test_the_kinematics_are_the_robot_model_s():
    p, R, J = ArmDynamics(MODEL, CFG).kinematics(Q)
    p_ref, R_ref = RobotModel().tool_pose(Q)
    assert p == p_ref.tolist()
    np.testing.assert_array_equal(R, R_ref)
    np.testing.assert_array_equal(J, RobotModel().tool_jacobian(Q))


def test_the_posture_torque_is_the_null_space_projection_and_moves_no_tool():
    arm = ArmDynamics(MODEL, CFG)
    _, _, J = arm.kinematics(Q)
    J_pinv_T = arm.pinv_T(J)
    np.testing.assert_allclose(
        J_pinv_T, np.linalg.inv(J @ J.T + CFG.pinv_damping * np.eye(6)) @ J, rtol=1e-9
    )
    q0 = Q_READY.tolist()
    posture = arm.posture(Q, DQ, q0, J, J_pinv_T)
    raw = CFG.null_stiffness_nm_per_rad * (Q_READY - Q) - CFG.null_damping_nms_per_rad * DQ
    N = np.eye(N_JOINTS) - J.T @ J_pinv_T
    np.testing.assert_allclose(posture, N @ raw, atol=1e-12)
    # No task-space force comes of it: (J⁺)ᵀ N τ = 0 up to the regularisation (ε over the
    # smallest eigenvalue of J Jᵀ, ~2e-5 here), and to round-off without it.
    assert np.abs(J_pinv_T @ posture).max() < 1e-4 * np.abs(raw).max()
    exact = ArmDynamics(MODEL, ControllerConfig(pinv_damping=0.0))
    J_pinv_T = exact.pinv_T(J)
    assert np.abs(J_pinv_T @ exact.posture(Q, DQ, q0, J, J_pinv_T)).max() < 1e-12


def test_the_torque_is_the_papers_inverse_dynamics():
    arm = ArmDynamics(MODEL, CFG)
    _, _, J = arm.kinematics(Q)
    F = RNG.standard_normal(6)
    posture = RNG.standard_normal(N_JOINTS)
    tau = arm.torque(F.tolist(), Q, DQ, J, posture)
    nle = MODEL.nonlinear_effects(Q, DQ)
    np.testing.assert_allclose(tau, J.T @ F + nle + posture, atol=1e-12)
    # With joint accelerations: M(q) q̈ + C q̇ + g.
    ddq = RNG.standard_normal(N_JOINTS)
    tau = arm.torque(F.tolist(), Q, DQ, J, posture, ddq)
    np.testing.assert_allclose(tau, J.T @ F + MODEL.mass_matrix(Q) @ ddq + nle + posture, atol=1e-9)
    np.testing.assert_allclose(
        tau - J.T @ F - posture, pin.rnea(MODEL.model, MODEL.data, Q, DQ, ddq)
    )


def test_the_feed_forward_acceleration_is_the_least_norm_one():
    arm = ArmDynamics(MODEL, CFG)
    _, _, J = arm.kinematics(Q)
    a = np.array([0.3, -0.1, 0.2])
    ddq = arm.feedforward_acceleration(a, 0.5, arm.pinv_T(J))
    damped_pinv = J.T @ np.linalg.inv(J @ J.T + CFG.pinv_damping * np.eye(6))  # (7, 6)
    np.testing.assert_allclose(ddq, damped_pinv[:, :3] @ (0.5 * a), rtol=1e-9, atol=1e-12)
