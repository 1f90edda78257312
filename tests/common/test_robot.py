"""The arm model: Pinocchio (controller) against MuJoCo (sim), Jacobians against finite differences.

Both load the one URDF of :func:`common.robot.build_urdf`, so dynamics and kinematics must agree
to round-off at any configuration, not just near the ready pose.
"""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from common.errors import ConfigError
from common.robot import (
    ARM_JOINTS,
    FT_BODY,
    N_JOINTS,
    Q_READY,
    TOOL_BODY,
    TOOL_FRAME,
    RobotModel,
    ToolSpec,
    build_urdf,
    urdf_joint_limits,
)
from common.scenario import Scenario
from services.sim.world import build_world

N_CONFIGS = 20
TOL = 1e-9


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def world():
    return build_world(Scenario())


@pytest.fixture(scope="module")
def configs(robot: RobotModel) -> np.ndarray:
    """Random joint positions within the limits, (N_CONFIGS, 7) [rad]."""
    rng = np.random.default_rng(1234)
    return rng.uniform(robot.limits.q_min, robot.limits.q_max, size=(N_CONFIGS, N_JOINTS))


def mujoco_at(world, q: np.ndarray, dq: np.ndarray | None = None):
    """MuJoCo's data after mj_forward at arm positions ``q`` and velocities ``dq``."""
    m, d = world.model, world.data
    mujoco.mj_resetData(m, d)
    d.qpos[world.qpos_adr] = q
    if dq is not None:
        d.qvel[world.dof_adr] = dq
    mujoco.mj_forward(m, d)
    return d


# --- MuJoCo vs Pinocchio ----------------------------------------------------------------------


def test_the_models_have_the_same_joints(robot, world):
    assert world.model.nq == world.model.nv == N_JOINTS
    assert [world.model.joint(int(j)).name for j in range(N_JOINTS)] == list(ARM_JOINTS)
    assert list(robot.model.names)[1:] == list(ARM_JOINTS)


def test_gravity_torques_agree(robot, world, configs):
    for q in configs:
        d = mujoco_at(world, q)
        g_mj = d.qfrc_bias[world.dof_adr]  # qvel = 0: bias is gravity only
        np.testing.assert_allclose(g_mj, robot.gravity(q), rtol=0, atol=TOL)


def test_mass_matrices_agree(robot, world, configs):
    nv = world.model.nv
    for q in configs:
        d = mujoco_at(world, q)
        M_mj = np.zeros((nv, nv))
        mujoco.mj_fullM(world.model, d, M_mj)
        M_mj = M_mj[np.ix_(world.dof_adr, world.dof_adr)]
        M_pin = robot.mass_matrix(q)
        np.testing.assert_allclose(M_mj, M_pin, rtol=0, atol=TOL)
        np.testing.assert_array_equal(M_pin, M_pin.T)
    # Armature is on the diagonal of both (else they would differ by it).
    armature = robot.description.armature_kgm2
    np.testing.assert_allclose(world.model.dof_armature[world.dof_adr], armature)


def test_coriolis_and_gravity_agree_at_speed(robot, world, configs):
    rng = np.random.default_rng(5678)
    for q in configs:
        dq = rng.uniform(-2.0, 2.0, N_JOINTS)  # [rad/s]
        d = mujoco_at(world, q, dq)
        nle_mj = d.qfrc_bias[world.dof_adr]  # C(q, dq) dq + g(q); damping is in qfrc_passive
        nle_pin = robot.nonlinear_effects(q, dq)
        assert np.linalg.norm(nle_pin - robot.gravity(q)) > 1e-3  # the velocity terms matter
        np.testing.assert_allclose(nle_mj, nle_pin, rtol=0, atol=TOL)


def test_tool_poses_agree(robot, world, configs):
    for q in configs:
        d = mujoco_at(world, q)
        p_pin, R_pin = robot.tool_pose(q)
        np.testing.assert_allclose(d.site_xpos[world.tool_site], p_pin, rtol=0, atol=TOL)
        R_mj = d.site_xmat[world.tool_site].reshape(3, 3)
        np.testing.assert_allclose(R_mj, R_pin, rtol=0, atol=TOL)


def test_mujoco_site_jacobian_agrees(robot, world, configs):
    nv = world.model.nv
    for q in configs:
        d = mujoco_at(world, q)
        jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
        mujoco.mj_jacSite(world.model, d, jacp, jacr, world.tool_site)
        J = robot.tool_jacobian(q)  # (6, 7)
        np.testing.assert_allclose(jacp[:, world.dof_adr], J[:3], rtol=0, atol=TOL)
        np.testing.assert_allclose(jacr[:, world.dof_adr], J[3:], rtol=0, atol=TOL)


# --- Jacobian against finite differences ------------------------------------------------------


def test_tool_jacobian_matches_finite_differences(robot, configs):
    h = 1e-6  # [rad]; central differences: truncation ~h², round-off ~1e-16 / h
    for q in configs[:10]:
        J = robot.tool_jacobian(q)  # (6, 7), world-aligned at the tool point
        J_fd = np.zeros((6, N_JOINTS))
        for i in range(N_JOINTS):
            e = np.zeros(N_JOINTS)
            e[i] = h
            p_plus, R_plus = robot.tool_pose(q + e)
            p_minus, R_minus = robot.tool_pose(q - e)
            J_fd[:3, i] = (p_plus - p_minus) / (2 * h)
            # R₊ = exp([ω]× 2h) R₋ with ω in world axes.
            J_fd[3:, i] = pin.log3(R_plus @ R_minus.T) / (2 * h)
        np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-6)


# --- Inverse kinematics -----------------------------------------------------------------------


def test_inverse_kinematics_reaches_a_reachable_pose(robot):
    rng = np.random.default_rng(7)
    for _ in range(3):
        q_target = Q_READY + rng.uniform(-0.3, 0.3, N_JOINTS)
        p, R = robot.tool_pose(q_target)
        q = robot.inverse_kinematics(p, R)
        p_q, R_q = robot.tool_pose(q)
        assert np.linalg.norm(p_q - p) < 1e-6
        assert np.linalg.norm(pin.log3(R @ R_q.T)) < 1e-6
        assert np.all(q >= robot.limits.q_min) and np.all(q <= robot.limits.q_max)


def test_inverse_kinematics_rejects_an_unreachable_pose(robot):
    p, R = robot.tool_pose(Q_READY)
    far = p + np.array([2.0, 0.0, 0.0])  # the Panda reaches about 0.85 m
    with pytest.raises(ConfigError, match="out of reach"):
        robot.inverse_kinematics(far, R)


# --- The URDF ---------------------------------------------------------------------------------


def test_urdf_has_the_tool_and_no_gripper():
    root = ET.fromstring(build_urdf())
    links = {link.get("name") for link in root.findall("link")}
    gripper = {"panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"}
    assert not links & gripper
    joint_links = {
        j.find(tag).get("link") for j in root.findall("joint") for tag in ("parent", "child")
    }
    assert not joint_links & gripper
    assert {FT_BODY, TOOL_BODY, TOOL_FRAME} <= links
    # Only collision geometry: MuJoCo cannot read the visual meshes.
    assert not root.findall(".//visual")


def test_tool_frame_sits_at_the_sponge_face(robot):
    tool = ToolSpec()
    model, data = robot.model, robot.data
    robot.forward(Q_READY)
    T_world_flange = data.oMf[model.getFrameId("panda_link8")]
    T_world_measuring = data.oMf[model.getFrameId(TOOL_BODY)]
    T_world_tool = data.oMf[model.getFrameId(TOOL_FRAME)]
    T_flange_tool = T_world_flange.inverse() * T_world_tool
    T_measuring_tool = T_world_measuring.inverse() * T_world_tool
    np.testing.assert_allclose(T_flange_tool.rotation, np.eye(3), atol=1e-12)
    length = tool.ft_length_m + tool.tool_length_m
    np.testing.assert_allclose(T_flange_tool.translation, [0, 0, length], atol=1e-12)
    np.testing.assert_allclose(T_measuring_tool.translation, [0, 0, tool.tool_length_m], atol=1e-12)


def test_urdf_effort_limits_are_the_pandas():
    tau_max = urdf_joint_limits(build_urdf(), "effort")
    np.testing.assert_array_equal(tau_max, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_array_equal(RobotModel().limits.tau_max, tau_max)
