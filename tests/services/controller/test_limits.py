"""services.controller.safety: the joints' position and velocity limits (joint_limits_k,
TorqueSafety), on single ticks and in closed loop from a start far from the task."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from common.robot import Q_READY, RobotModel
from common.scenario import load_scenario
from common.task_spec import task_spec_from_message
from services.controller.config import ControllerConfig
from services.controller.force_impedance import ForceImpedanceController
from services.controller.safety import (
    L_D_VEL,
    L_JERK,
    L_LO,
    L_V_CLAMP,
    L_V_SOFT,
    LIMIT_POSITION,
    LIMIT_VELOCITY,
    LIMIT_VELOCITY_CLAMP,
    TorqueGuard,
    TorqueSafety,
    joint_limits_k,
    limit_params,
)
from services.sim.bridge import SimRobot
from services.supervisor.task import task_message
from tests.support.paths import SCENARIOS

MODEL = RobotModel()
CFG = ControllerConfig()
L = limit_params(MODEL.limits, CFG)


def _apply(q, dq, tau):
    """joint_limits_k at (q, dq) with the arm's own C q̇ + g, M and M⁻¹."""
    m, d = MODEL.model, MODEL.data
    nle = pin.nonLinearEffects(m, d, q, dq).copy()
    M, Minv = pin.crba(m, d, q).copy(), pin.computeMinverse(m, d, q).copy()
    out = np.empty(7)
    bits = joint_limits_k(q, dq, nle, tau, M, Minv, L, CFG.velocity_clamp_horizon_s, out)
    return out, bits, nle, MODEL.mass_matrix(q)


def test_a_torque_far_from_every_limit_passes_unchanged():
    q, dq = Q_READY.copy(), np.full(7, 0.1)
    tau = MODEL.nonlinear_effects(q, dq) + np.linspace(-2.0, 2.0, 7)
    out, bits, _, _ = _apply(q, dq, tau)
    np.testing.assert_array_equal(out, tau)
    assert bits == 0


def test_a_joint_inside_its_position_margin_is_pushed_back():
    q, dq = Q_READY.copy(), np.zeros(7)
    q[3] = L[L_LO, 3] - 0.05  # 5 cm rad inside joint 4's lower margin
    dq[3] = -0.2  # and moving towards the limit
    tau = MODEL.nonlinear_effects(q, dq)
    out, bits, _, _ = _apply(q, dq, tau)
    assert bits & LIMIT_POSITION
    assert out[3] > tau[3]  # towards the inside of the range
    np.testing.assert_array_equal(np.delete(out, 3), np.delete(tau, 3))


def test_a_joint_above_its_soft_velocity_is_damped():
    q, dq = Q_READY.copy(), np.zeros(7)
    dq[0] = L[L_V_SOFT, 0] + 0.02
    tau = MODEL.nonlinear_effects(q, dq)  # no acceleration asked: the clamp has nothing to do
    out, bits, _, _ = _apply(q, dq, tau)
    assert bits & LIMIT_VELOCITY and not bits & LIMIT_VELOCITY_CLAMP
    assert out[0] == pytest.approx(tau[0] - L[L_D_VEL, 0] * (dq[0] - L[L_V_SOFT, 0]))


@pytest.mark.parametrize("joint", range(7))
@pytest.mark.parametrize("share", [0.0, 0.8, 0.95])
def test_the_clamp_bounds_each_joint_s_acceleration_so_that_it_can_still_stop(joint, share):
    """A large torque along the velocity: the acceleration it leaves is at most the one from
    which the joint still stops at its clamp velocity with the torque rate it counts on."""
    q, dq = Q_READY.copy(), np.zeros(7)
    dq[joint] = share * L[L_V_CLAMP, joint]
    tau = MODEL.nonlinear_effects(q, dq)
    tau[joint] += 50.0
    out, bits, nle, M = _apply(q, dq, tau)
    ddq = np.linalg.solve(M, out - nle)
    bound = math.sqrt(2.0 * L[L_JERK, joint] / M[joint, joint] * (1 - share) * L[L_V_CLAMP, joint])
    assert bits & LIMIT_VELOCITY_CLAMP
    assert ddq[joint] == pytest.approx(bound, rel=1e-9)


def test_above_the_clamp_velocity_the_joint_brakes():
    q, dq = Q_READY.copy(), np.zeros(7)
    dq[5] = 1.1 * L[L_V_CLAMP, 5]
    out, bits, nle, M = _apply(q, dq, MODEL.nonlinear_effects(q, dq) + 30.0)
    assert bits & LIMIT_VELOCITY_CLAMP
    brake = (L[L_V_CLAMP, 5] - dq[5]) / CFG.velocity_clamp_horizon_s  # < 0
    assert np.linalg.solve(M, out - nle)[5] == pytest.approx(brake, rel=1e-9)


def test_a_non_finite_torque_is_passed_on_for_the_guard():
    q, dq = Q_READY.copy(), np.zeros(7)
    tau = np.full(7, np.nan)
    out, _, _, _ = _apply(q, dq, tau)
    assert np.isnan(out).all()


# --- closed loop: from a start far from the task ----------------------------------------------

FAR_START = np.array([1.2, 0.2, 0.3, -1.6, 0.4, 1.4, 0.0])  # tool ~0.4 m from the path
TICKS = 1500


def _far_start_speeds(with_limits: bool) -> np.ndarray:
    """The fastest joint's |dq_i| / dq_max_i per tick, from FAR_START, the law's torque through
    TorqueSafety (the service's path) or through the torque guard alone. No planned approach:
    the law pulls the tool from there itself (as after a drag threw the arm off), the hardest
    case for the limits."""
    scenario = load_scenario(SCENARIOS / "flat.toml")
    sim = SimRobot(scenario)
    mujoco.mj_resetData(sim.model, sim.data)
    sim.data.qpos[sim.world.qpos_adr] = FAR_START
    mujoco.mj_forward(sim.model, sim.data)
    task = task_spec_from_message(task_message(scenario, 0))
    no_approach = dataclasses.replace(CFG, approach_skip_m=2.0, approach_skip_rad=4.0)
    law = ForceImpedanceController(MODEL, task, no_approach, dt_s=sim.dt_s)
    lim = MODEL.limits
    safety = TorqueSafety(RobotModel(), CFG, sim.dt_s)
    guard = TorqueGuard(lim.tau_max, lim.dtau_max, sim.dt_s)
    shares = []
    state = sim.state()
    for _ in range(TICKS):
        out = law.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        if with_limits:
            tau = safety.apply(state.q, state.dq, law.nle, out.tau, np.zeros(7))
        else:
            guard.start_from(law.nle)
            tau = guard.apply(out.tau, np.zeros(7))
        sim.step(tau)
        state = sim.state()
        shares.append(np.max(np.abs(state.dq) / lim.dq_max))
    return np.array(shares)


def test_from_a_far_start_the_limits_keep_every_joint_within_its_velocity_limit():
    without = _far_start_speeds(False)
    assert without.max() > 1.5  # the law alone drives joints far beyond their limits
    assert _far_start_speeds(True).max() <= 1.0
