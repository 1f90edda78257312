"""services.controller.approach: the planned approach from any reachable start pose, in closed
loop with the sim, the force-impedance law and the joint limits (the service's path)."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import Q_READY, RobotModel
from common.scenario import load_scenario, scenario_from_dict, scenario_to_dict
from common.task_spec import task_spec_from_message
from services.controller.approach import min_jerk, plan_approach, wiping_start
from services.controller.config import ControllerConfig
from services.controller.force_impedance import ForceImpedanceController
from services.controller.safety import TorqueSafety
from services.sim.bridge import SimRobot
from services.supervisor.task import task_message
from tests.support.paths import SCENARIOS

MODEL = RobotModel()
CFG = ControllerConfig()
STARTS = {  # the ready posture and three others, 0.4 to 0.8 m from the path
    "ready": Q_READY.tolist(),
    "left": [1.2, 0.2, 0.3, -1.6, 0.4, 1.4, 0.0],
    "right": [-1.0, -0.6, 0.0, -2.6, 0.0, 2.2, 0.0],
    "twisted": [0.3, 0.5, -0.4, -1.2, -0.3, 2.5, 1.5],
}


def _task(scenario):
    return task_spec_from_message(task_message(scenario, 0))


def _with_start(name: str, joints: list[float]):
    data = scenario_to_dict(load_scenario(SCENARIOS / f"{name}.toml"))
    data["robot"] = {"start": "joints", "start_joints_rad": joints}
    return scenario_from_dict(data)


def test_min_jerk_is_at_rest_at_both_ends():
    assert min_jerk(0.0) == (0.0, 0.0) and min_jerk(1.0) == (1.0, 0.0)
    assert min_jerk(0.5)[1] == pytest.approx(1.875)


@pytest.mark.parametrize("name", ["flat", "slope", "half_circle", "wave", "step"])
def test_no_approach_from_the_sim_s_start_above_the_first_point(name):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    sim = SimRobot(scenario)
    assert plan_approach(MODEL, sim.state().q, _task(scenario), CFG) is None


def test_a_tool_below_the_hover_height_rises_first_and_the_plan_ends_at_rest_above_the_path():
    scenario = load_scenario(SCENARIOS / "flat.toml")
    task = _task(scenario)
    goal, R_goal = wiping_start(task, CFG.approach_hover_m)
    low = goal + np.array([0.15, 0.1, -CFG.approach_hover_m - 0.01])  # beside, below the plane
    q = MODEL.inverse_kinematics(low, R_goal)
    plan = plan_approach(MODEL, q, task, CFG)
    assert plan is not None and plan.via and len(plan.segments) == 2
    rise = plan.segments[0]
    rise_m = CFG.approach_hover_m + 0.01  # along the task's normal, world z here
    np.testing.assert_allclose(rise.goal - rise.start, [0, 0, rise_m], atol=1e-6)  # IK's 1e-6
    p, v, R, w = plan.reference(0.0)
    np.testing.assert_allclose(p, low, atol=1e-6)
    np.testing.assert_allclose(np.r_[v, w], 0.0, atol=1e-12)
    p, v, R, w = plan.reference(plan.duration_s)
    np.testing.assert_allclose(p, goal, atol=1e-12)
    np.testing.assert_allclose(R, R_goal, atol=1e-9)
    np.testing.assert_allclose(np.r_[v, w], 0.0, atol=1e-12)


def _run(scenario, seconds: float):
    """Sim, law and joint limits as the service runs them: per tick the fastest joint's share
    of its velocity limit, the largest torque step, the force error and the phase."""
    sim = SimRobot(scenario)
    law = ForceImpedanceController(MODEL, _task(scenario), CFG, dt_s=sim.dt_s)
    safety = TorqueSafety(RobotModel(), CFG, sim.dt_s)
    dq_max = MODEL.limits.dq_max
    state, prev = sim.state(), None
    shares, steps, f_err, phase = [], [], [], []
    for _ in range(round(seconds / sim.dt_s)):
        out = law.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        tau = safety.apply(state.q, state.dq, law.nle, out.tau, np.zeros(7))
        if prev is not None:
            steps.append(np.max(np.abs(tau - prev)))
        prev = tau
        sim.step(tau)
        state = sim.state()
        shares.append(np.max(np.abs(state.dq) / dq_max))
        f_err.append(out.f_measured_n - out.f_target_n)
        phase.append(out.phase)
    return law, np.array(shares), np.array(steps), np.array(f_err), np.array(phase)


@pytest.mark.parametrize("start", list(STARTS))
def test_from_any_reachable_start_the_tool_reaches_the_path_within_the_limits_and_wipes(start):
    scenario = _with_start("flat", STARTS[start])
    plan = plan_approach(MODEL, np.array(STARTS[start]), _task(scenario), CFG)
    assert plan is not None
    seconds = plan.duration_s + 1.0 + 2.5  # the approach, the landing and settling, wiping
    law, shares, steps, f_err, phase = _run(scenario, seconds)
    assert shares.max() <= 1.0  # no joint beyond its velocity limit at any tick
    assert steps.max() <= MODEL.limits.dtau_max.max() * 1e-3 * (1 + 1e-9)  # 1 N·m per tick
    assert law.approach is None  # the approach ended and the law took over
    wiping = phase > 0.25
    assert wiping.any() and phase[-1] > 0.4
    assert np.sqrt(np.mean(f_err[wiping] ** 2)) <= 0.5
