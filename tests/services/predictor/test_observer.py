"""services.predictor.observer.MomentumObserver against MuJoCo: the residual converges to the
external joint torques, whatever the arm's motion, and the tool's measured wrench can be taken
out of it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.robot import RobotModel
from common.scenario import scenario_from_dict
from services.predictor.observer import MomentumObserver
from services.sim.bridge import SimRobot

FREE = {"name": "observer", "duration_s": 5.0, "surface": {"center_m": [0.5, 0.0, 0.0]}}
"""The arm starts 2 cm over a table 20 cm lower than usual: nothing touches it while it holds."""


WAVE = np.array([0.3, 0.2, 0.3, 0.3, 0.4, 0.4, 0.5])
"""Amplitudes [rad] of the joints' 1-Hz swing: the arm moves fast, so C and M matter."""


def _run(
    force_body: str | None,
    force_n: np.ndarray,
    swing: float = 1.0,
    ticks: int = 400,
    gain: float = 100.0,
):
    """Swing every joint about the start posture (a joint PD plus MuJoCo's bias forces), push
    ``force_body`` at its centre of mass with ``force_n`` (world frame) from tick 100 on; the
    observer's residual, its residual without the tool's wrench, and the push's joint torques
    Jᵀ F, at the last tick. ``swing`` scales the swing (0: the arm holds still)."""
    sim = SimRobot(scenario_from_dict(FREE))
    m, d = sim.model, sim.data
    observer = MomentumObserver(RobotModel(sim.world.description), gain_per_s=gain)
    q0 = sim.state().q
    body = None if force_body is None else m.body(force_body).id
    tau = np.zeros(7)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for k in range(ticks):
        s = sim.state()
        residual = observer.update(s.q, s.dq, s.tau_measured)
        without_tool = residual - observer.tool_torques(s.q, s.wrench_tool)
        if body is not None and k >= 100:
            d.xfrc_applied[body, :3] = force_n
        q_ref = q0 + swing * WAVE * np.sin(2.0 * np.pi * k * sim.dt_s)
        tau = d.qfrc_bias[sim.dof_index] + 200.0 * (q_ref - s.q) - 20.0 * s.dq
        sim.step(tau)
    expected = np.zeros(7)
    if body is not None:
        mujoco.mj_forward(m, d)
        mujoco.mj_jac(m, d, jacp, jacr, d.xipos[body], body)
        expected = jacp[:, sim.dof_index].T @ force_n
    return residual, without_tool, expected


def test_without_external_force_the_residual_stays_near_zero_while_the_arm_swings():
    residual, _, _ = _run(None, np.zeros(3))
    assert np.max(np.abs(residual)) < 0.1, residual


@pytest.mark.parametrize("body", ["panda_link4", "panda_link6"])
def test_a_push_on_a_link_shows_as_its_joint_torques_while_the_arm_swings(body):
    force = np.array([0.0, 15.0, 10.0])
    residual, _, expected = _run(body, force)
    assert np.linalg.norm(expected) > 1.0  # a push the joints feel
    np.testing.assert_allclose(residual, expected, atol=0.05 * np.linalg.norm(expected) + 0.05)


def test_a_push_on_a_link_stays_when_the_tool_wrench_is_taken_out():
    force = np.array([0.0, 15.0, 10.0])
    _, without_tool, expected = _run("panda_link4", force, swing=0.0)
    np.testing.assert_allclose(without_tool, expected, atol=0.05 * np.linalg.norm(expected) + 0.1)


def test_a_push_on_the_tool_is_in_the_residual_and_out_of_it_with_the_wrench_taken_out():
    force = np.array([10.0, 0.0, 15.0])
    residual, _, expected = _run("tool_body", force)
    assert np.linalg.norm(expected) > 1.0
    np.testing.assert_allclose(residual, expected, atol=0.05 * np.linalg.norm(expected) + 0.05)
    _, without_tool, expected = _run("tool_body", force, swing=0.0)
    assert np.linalg.norm(without_tool) < 0.05 * np.linalg.norm(expected) + 0.1, without_tool


def test_the_tool_wrench_carries_the_tool_inertia_of_a_fast_swing():
    """What the sensor reads of the tool's own inertia is not taken out: in the 1-Hz swing
    about 1 N·m is left where nothing pushes (the docstring's figure)."""
    _, without_tool, _ = _run(None, np.zeros(3))
    assert 0.3 < np.max(np.abs(without_tool)) < 3.0, without_tool


def test_the_gain_must_keep_the_discrete_filter_stable():
    robot = RobotModel()
    with pytest.raises(ValueError, match="below 1/dt_s"):
        MomentumObserver(robot, gain_per_s=2000.0, dt_s=0.001)
    with pytest.raises(ValueError, match="> 0"):
        MomentumObserver(robot, gain_per_s=0.0)
