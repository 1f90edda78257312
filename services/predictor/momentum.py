"""The momentum observer on the telemetry: the ``momentum`` baseline's input.

Each telemetry tick carries the joint state of the State the controller answered (``q``,
``dq``, ``tau_measured``) and its measured tool wrench. :class:`MomentumFeed` steps one
the :class:`~services.predictor.observer.MomentumObserver` per
tick and returns its residual with the joint
torques of that wrench taken out [N·m] (7,): what acts on the arm elsewhere than at the F/T
sensor. A tick that does not follow the previous one (the first, a gap, a new episode) starts
the observer again at that state, with residual 0: the integral of a missing tick is unknown.

Its cost is Pinocchio's M, C, g and the tool Jacobian once per tick, in the predictor's loop
thread; it runs only while a ``momentum`` model is served or offered.
"""

from __future__ import annotations

import numpy as np

from common.messages import MAX_JOINTS
from common.robot import RobotModel
from services.predictor.observer import MomentumObserver


def joint_input(n: int) -> int:
    """Floats of one tick's observer input for an arm of ``n`` joints: q, dq, tau_measured
    (n each), wrench_tool (6)."""
    return 3 * n + 6


JOINT_INPUT = joint_input(7)
"""The Panda's :func:`joint_input`."""

GAIN_PER_S = 100.0
"""The observer's K [1/s]: the residual follows an external torque with a 10-ms time constant."""


class MomentumFeed:
    """One observer over consecutive telemetry ticks (see the module docstring).

    robot: the arm with its tool (the controller's model, :class:`common.robot.RobotModel`).
    dt_s: the control period [s].
    """

    def __init__(self, dt_s: float, robot: RobotModel | None = None) -> None:
        self.observer = MomentumObserver(robot or RobotModel(), GAIN_PER_S, dt_s)
        self.last_tick: int | None = None
        self.restarts = 0  # the observer started again (first tick, gaps, new episodes)
        self.mismatched = 0  # telemetry whose joint count is not the robot's (not observed)

    def step(self, tick: int, joints: np.ndarray) -> np.ndarray:
        """The residual (MAX_JOINTS,) [N·m] at ``tick`` from its input ``joints``
        (:func:`joint_input` of the arm's n,): the arm's n joints, zeros after."""
        n = self.observer.robot.dof
        if len(joints) != joint_input(n):  # telemetry of another arm: nothing to observe
            self.mismatched += 1
            self.last_tick = None
            return np.zeros(MAX_JOINTS)
        q, dq, tau, wrench = joints[0:n], joints[n : 2 * n], joints[2 * n : 3 * n], joints[3 * n :]
        follows = self.last_tick is not None and tick == self.last_tick + 1
        self.last_tick = tick
        if not follows:
            self.restarts += 1
            self.observer.reset(q, dq)
            return np.zeros(MAX_JOINTS)
        out = np.zeros(MAX_JOINTS)
        out[:n] = self.observer.update(q, dq, tau, wrench_tool=wrench)
        return out
