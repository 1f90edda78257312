"""services.controller.hold.HoldController: the hold law."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import N_JOINTS, Q_READY, RobotModel
from services.controller.hold import HoldConfig, HoldController

# --- HoldController ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.mark.parametrize("push_n", [0.0, 10.0, 15.0])
def test_hold_torque_at_the_hold_pose_is_gravity_plus_the_push(robot, push_n):
    """At the hold pose at rest the impedance, damping and posture terms vanish:
    τ = g(q) + Jᵀ [push·n; 0] with n the tool z axis."""
    rng = np.random.default_rng(3)
    for q in (Q_READY, Q_READY + rng.uniform(-0.4, 0.4, N_JOINTS)):
        ctl = HoldController(robot, HoldConfig(push_n=push_n))
        dq = np.zeros(N_JOINTS)
        first = ctl.torque(q, dq)  # latches the hold pose
        tau = ctl.torque(q, dq)
        _, R = robot.tool_pose(q)
        J = robot.tool_jacobian(q)
        expected = robot.gravity(q) + J.T @ np.r_[push_n * R[:, 2], np.zeros(3)]
        np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(first, expected, rtol=0, atol=1e-9)


def test_hold_torque_pulls_back_a_tangential_displacement(robot):
    """Off the hold pose, the tangential impedance pushes the tool back (and not along n)."""
    ctl = HoldController(robot, HoldConfig(push_n=0.0, null_stiffness_nm_per_rad=0.0))
    q0 = Q_READY
    ctl.torque(q0, np.zeros(N_JOINTS))
    J = robot.tool_jacobian(q0)
    # A small joint step that moves the tool along world +x (tangent: n is about -z here).
    dq_x = np.linalg.pinv(J) @ np.array([1e-3, 0, 0, 0, 0, 0])
    q = q0 + dq_x
    tau = ctl.torque(q, np.zeros(N_JOINTS)) - robot.gravity(q)
    wrench = np.linalg.pinv(robot.tool_jacobian(q).T) @ tau  # (6,) the commanded wrench
    assert wrench[0] == pytest.approx(-ctl.config.stiffness_n_per_m * 1e-3, rel=0.02)
    assert abs(wrench[2]) < 0.05 * abs(wrench[0])
