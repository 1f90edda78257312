"""The simulated robot: MuJoCo world + disturbances, one physics step per control tick.

This is the robot side of the bridge protocol, free of any transport: :meth:`SimRobot.step`
applies a joint torque command for one tick and :meth:`SimRobot.state` reads what a real arm's
driver would report. The service in :mod:`services.sim.service` puts it on Zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.pattern import pattern_uv
from common.robot import N_JOINTS, RobotModel
from services.sim.disturbances import DisturbanceSchedule
from services.sim.world import WorldConfig, build_world


@dataclass(frozen=True)
class RobotConfig:
    """Sensor and safety settings of the simulated robot.

    ft_noise_n / ft_noise_nm: standard deviation of the F/T sensor's white noise [N] / [N·m],
        seeded by the scenario's seed (a real sensor is never clean).
    start_clearance_m: gap between sponge and surface at the start, along the normal [m].
    hold_damping_nms: joint damping of the hold (damped gravity compensation) [N·m·s/rad].
    """

    ft_noise_n: float = 0.05
    ft_noise_nm: float = 0.002
    start_clearance_m: float = 0.002
    hold_damping_nms: float = 5.0


@dataclass
class RobotState:
    """What the robot reports each tick (arrays float64, frames as in docs/protocol.md)."""

    tick: int
    t_sim: float
    q: np.ndarray  # (7,) [rad]
    dq: np.ndarray  # (7,) [rad/s]
    tau_measured: np.ndarray  # (7,) [N·m]
    p_world_tool: np.ndarray  # (3,) [m]
    quat_world_tool: np.ndarray  # (4,) w, x, y, z
    v_world_tool: np.ndarray  # (6,) linear, angular [m/s, rad/s]
    wrench_tool: np.ndarray  # (6,) environment on tool, tool frame [N, N·m]
    contact: bool
    held: bool


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross costs ~15 µs, this ~2 µs)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def start_pose(geometry, task) -> tuple[np.ndarray, np.ndarray]:
    """Tool pose at the pattern's start: on the surface, z into it, x along the surface x.

    Returns ``(p_world_tool (3,), R_world_tool (3, 3))``.
    """
    uv0 = pattern_uv(task.pattern, task.size_m, 0.0)
    n = geometry.normal_world(uv0)
    x = geometry.R_world_surface[:, 0]
    x = x - n * (x @ n)
    x /= np.linalg.norm(x)
    z = -n
    R = np.column_stack([x, np.cross(z, x), z])
    return geometry.point_world(uv0), R


class SimRobot:
    """A scenario's world, stepped at ``WorldConfig.dt_s``."""

    def __init__(
        self,
        scenario,
        world_config: WorldConfig = WorldConfig(),
        robot_config: RobotConfig = RobotConfig(),
    ) -> None:
        self.scenario = scenario
        self.config = robot_config
        self.world = build_world(scenario, config=world_config)
        self.dt_s = world_config.dt_s
        self.rng = np.random.default_rng(scenario.seed)
        self.tick = 0
        self.held = False
        w = self.world
        self._m, self._d = w.model, w.data
        self._tool_weight_world = w.tool.tool_mass_kg * self._m.opt.gravity.copy()
        self._twist = np.zeros(6)
        self._noise_std = np.repeat([robot_config.ft_noise_n, robot_config.ft_noise_nm], 3)
        self._tool_com_ft = self.world.tool.tool_com_ft
        self._r_ft_tool = np.array([0.0, 0.0, self.world.tool.tool_length_m])
        self._reset()
        self.disturbances = DisturbanceSchedule(w, scenario)

    @property
    def t_sim(self) -> float:
        """Sim time of the current tick [s]."""
        return self.tick * self.dt_s

    def _reset(self) -> None:
        """Place the arm by IK with the sponge just above the pattern's start point."""
        w = self.world
        p, R = start_pose(w.geometry, self.scenario.task)
        p = p - R[:, 2] * self.config.start_clearance_m
        q0 = RobotModel(w.tool).inverse_kinematics(p, R)
        mujoco.mj_resetData(self._m, self._d)
        self._d.qpos[w.qpos_adr] = q0
        mujoco.mj_forward(self._m, self._d)

    def step(self, tau: np.ndarray | None) -> list[tuple[str, int]]:
        """Advance one tick with joint torques ``tau`` (7,) [N·m], or hold if None.

        Torques are clipped to the arm's limits, as the real arm's driver does; a non-finite
        command is never applied (the bridge holds instead). Returns the disturbance
        transitions of this tick.
        """
        d, w = self._d, self.world
        events = self.disturbances.step(self.t_sim)
        if tau is None or tau.shape != (N_JOINTS,) or not np.all(np.isfinite(tau)):
            self.held = True
            # Damped gravity compensation: the arm keeps its pose and bleeds off velocity.
            tau = d.qfrc_bias[w.dof_adr] - self.config.hold_damping_nms * d.qvel[w.dof_adr]
        else:
            self.held = False
        d.ctrl[:] = np.clip(tau, -w.tau_max, w.tau_max)
        mujoco.mj_step(self._m, self._d)
        self.tick += 1
        return events

    def _contact(self) -> bool:
        """True if the sponge touches anything."""
        d = self._d
        return bool(d.ncon) and bool(np.any(d.contact.geom[: d.ncon] == self.world.sponge_geom))

    def state(self) -> RobotState:
        """The robot's report for the current tick (after the last step)."""
        m, d, w = self._m, self._d, self.world
        # Sensors are computed in mj_step before integration; refresh them at the new state.
        mujoco.mj_forward(m, d)
        R_ft = d.site_xmat[w.ft_site].reshape(3, 3)
        raw_f = d.sensordata[w.ft_force_adr : w.ft_force_adr + 3]
        raw_m = d.sensordata[w.ft_torque_adr : w.ft_torque_adr + 3]
        # The sensor measures what the sensor body exerts on the tool. Remove the tool's static
        # weight (a calibrated sensor's gravity compensation); what is left is the environment's
        # wrench on the tool, about the measuring frame's origin.
        weight_ft = R_ft.T @ self._tool_weight_world
        f_env = -raw_f - weight_ft
        m_env = -raw_m - _cross(self._tool_com_ft, weight_ft)
        # Shift the moment to the tool point, (0, 0, L) in the measuring frame.
        m_tool = m_env - _cross(self._r_ft_tool, f_env)
        wrench = np.concatenate([f_env, m_tool]) + self.rng.standard_normal(6) * self._noise_std

        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[w.tool_site])
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, w.tool_site, self._twist, 0)
        twist = np.concatenate([self._twist[3:], self._twist[:3]])  # MuJoCo: (angular, linear)
        return RobotState(
            tick=self.tick,
            t_sim=self.t_sim,
            q=d.qpos[w.qpos_adr].copy(),
            dq=d.qvel[w.dof_adr].copy(),
            tau_measured=d.actuator_force.copy(),
            p_world_tool=d.site_xpos[w.tool_site].copy(),
            quat_world_tool=quat,
            v_world_tool=twist,
            wrench_tool=wrench,
            contact=self._contact(),
            held=self.held,
        )
