"""The generalized-momentum observer (De Luca's residual): external joint torques from the joint
state and the applied torques, the detector industrial arms run beside their controller.

With p = M(q) q̇ and the arm's dynamics M q̈ + C q̇ + g + D q̇ = τ + τ_ext (D the joints' viscous
friction), ṗ = τ + τ_ext + Cᵀ q̇ − g − D q̇ (Ṁ = C + Cᵀ), and the residual

    r(t) = K (p(t) − p(0) − ∫₀ᵗ (τ + Cᵀ q̇ − g − D q̇ + r) ds)

obeys ṙ = K (τ_ext − r): a first-order filter of τ_ext with time constant 1/K, without joint
accelerations. Discretised with the period dt (explicit Euler on the integral, r of the previous
step inside it), stable for K·dt < 1.

The F/T sensor measures what the environment does at the tool; its joint torques
τ_tool = J_toolᵀ w_tool (``wrench_tool``: tool frame, about the tool point; J in the tool's
local frame) are part of τ_ext. ``update(..., wrench_tool=w)`` returns r − τ̃_tool, τ̃_tool being
τ_tool through the residual's own first-order filter (τ̃ ← τ̃ + K·dt (τ_tool − τ̃), from 0 at a
reset, as r): what acts on the arm elsewhere (a collision with a link, a hand pulling on the
arm), which the force model never sees; without it, r itself. Taking the unfiltered τ_tool out
of the filtered r would leave −(dτ_tool/dt)/K: a sponge meeting an obstacle would show as 5 N·m
on the arm for 10 ms. The sensor also reads the tool's own inertia (its mass times
its acceleration; only the static weight is compensated), which stays in r − τ_tool: about
1 N·m on the shoulder joints while every joint swings 0.2–0.5 rad at 1 Hz, under 0.2 N·m while
the arm holds still (``tests/test_observer.py``), small at wiping speeds.

Pinocchio computes M (``crba``), C (``computeCoriolisMatrix``), g and the tool Jacobian from
the same model the controller uses (:class:`common.robot.RobotModel`, the arm with its tool).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.robot import RobotModel


class MomentumObserver:
    """One observer on one arm.

    gain_per_s: K [1/s], one for every joint or (7,); 1/K is the residual's time constant.
    dt_s: the period of :meth:`update` [s] (K·dt must be below 1).
    damping: the joints' viscous friction D [N·m·s/rad] (7,) known to the model (default the
        robot description's ``damping_nms_per_rad``); what the model does not know shows as
        external torque.
    """

    def __init__(
        self,
        robot: RobotModel,
        gain_per_s: float | np.ndarray = 100.0,
        dt_s: float = 0.001,
        damping: np.ndarray | None = None,
    ) -> None:
        self._pin = pin
        self.robot = robot
        n = robot.dof
        self.gain = np.broadcast_to(np.asarray(gain_per_s, dtype=float), (n,)).copy()
        if not np.all(self.gain > 0) or not np.all(self.gain * dt_s < 1.0):
            raise ValueError(
                f"gain_per_s must be > 0 and below 1/dt_s = {1.0 / dt_s:g} /s, got {self.gain}"
            )
        self.dt_s = float(dt_s)
        d = robot.description.damping_nms_per_rad if damping is None else damping
        self.damping = np.asarray(d, dtype=float).reshape(n)
        self._data = robot.model.createData()
        self.residual = np.zeros(n)
        self._p0: np.ndarray | None = None
        self._integral = np.zeros(n)
        self._tool = np.zeros(n)  # τ̃_tool, the tool's joint torques through r's filter

    def momentum(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """p = M(q) q̇ (7,)."""
        M = self._pin.crba(self.robot.model, self._data, q)
        M = np.triu(M) + np.triu(M, 1).T
        return M @ dq

    def reset(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Start at the state (q, q̇) with a zero residual."""
        self._p0 = self.momentum(q, dq)
        self._integral[:] = 0.0
        self.residual[:] = 0.0
        self._tool[:] = 0.0

    def update(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        tau: np.ndarray,
        wrench_tool: np.ndarray | None = None,
    ) -> np.ndarray:
        """One step with the joint state and the torque τ (7,) the joints applied during the
        period before it: the residual (7,) [N·m], minus the filtered joint torques of
        ``wrench_tool`` (6,) if given (module docstring). The first call after construction
        resets at its state (residual 0)."""
        pin, model, data = self._pin, self.robot.model, self._data
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        if self._p0 is None:
            self.reset(q, dq)
            return self.residual.copy()
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g = pin.computeGeneralizedGravity(model, data, q)
        beta = C.T @ dq - g - self.damping * dq
        self._integral += (np.asarray(tau, dtype=float) + beta + self.residual) * self.dt_s
        self.residual = self.gain * (self.momentum(q, dq) - self._p0 - self._integral)
        if wrench_tool is None:
            return self.residual.copy()
        self._tool += self.gain * self.dt_s * (self.tool_torques(q, wrench_tool) - self._tool)
        return self.residual - self._tool

    def tool_torques(self, q: np.ndarray, wrench_tool: np.ndarray) -> np.ndarray:
        """τ_tool = J_toolᵀ w (7,) of a wrench (6,) at the tool point in the tool frame."""
        pin, model, data = self._pin, self.robot.model, self._data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, self.robot.tool_id, pin.LOCAL)
        return J.T @ np.asarray(wrench_tool, dtype=float)
