"""The simulated robot: MuJoCo world + disturbances, one physics step per control tick.

This is the robot side of the bridge protocol, free of any transport: :meth:`SimRobot.step`
applies a joint torque command for one tick and :meth:`SimRobot.state` reads what a real arm's
driver would report. The service in :mod:`services.sim.service` puts it on Zenoh.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import mujoco
import numpy as np

from common.pattern import pattern_uv
from common.robot import N_JOINTS, RobotModel, build_urdf, scenario_robot, urdf_joint_limits
from common.scenario import ScenarioError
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
    q: np.ndarray  # (n,) [rad]
    dq: np.ndarray  # (n,) [rad/s]
    tau_measured: np.ndarray  # (n,) [N·m]
    p_world_tool: np.ndarray  # (3,) [m]
    quat_world_tool: np.ndarray  # (4,) w, x, y, z
    v_world_tool: np.ndarray  # (6,) linear, angular [m/s, rad/s]
    wrench_tool: np.ndarray  # (6,) environment on tool, tool frame [N, N·m]
    contact: bool
    held: bool


def state_slices(n: int) -> tuple[slice, ...]:
    """Where :meth:`SimRobot.read_state` writes each array of :class:`RobotState` for an arm of
    ``n`` joints, in field order (q, dq, tau_measured, p_world_tool, quat_world_tool,
    v_world_tool, wrench_tool)."""
    ends = np.cumsum([0, n, n, n, 3, 4, 6, 6]).tolist()
    return tuple(slice(a, b) for a, b in itertools.pairwise(ends))


def state_size(n: int) -> int:
    """Floats of one robot report of an arm of ``n`` joints (:meth:`SimRobot.read_state`):
    q, dq, tau_measured (n each), p_world_tool (3), quat_world_tool (4), v_world_tool (6),
    wrench_tool (6)."""
    return 3 * n + 19


STATE_SLICES = state_slices(N_JOINTS)
"""The default arm's (the Panda's) :func:`state_slices`."""
N_STATE_VALUES = state_size(N_JOINTS)
"""The default arm's :func:`state_size`."""


def _index(adr: np.ndarray) -> slice | np.ndarray:
    """A slice for consecutive addresses (a view, no index array per read), else the array."""
    adr = np.asarray(adr)
    if adr.size and np.array_equal(adr, np.arange(adr[0], adr[0] + adr.size)):
        return slice(int(adr[0]), int(adr[0]) + adr.size)
    return adr


def start_pose(geometry, task) -> tuple[np.ndarray, np.ndarray]:
    """Tool pose at the pattern's start: on the surface, z into it, x along the surface x.

    Returns ``(p_world_tool (3,), R_world_tool (3, 3))``.
    """
    p, R_task = geometry.task_frame(pattern_uv(task.pattern, task.size_m, 0.0))
    # Tool z into the surface, x along the task's x: a half turn about the task's x axis.
    return p, R_task * np.array([1.0, -1.0, -1.0])


def bridging_gap(geometry, u0: float, half_length_m: float) -> float:
    """How far [m] the surface rises above a flat face laid tangent to it at local x = ``u0``.

    The face is ``2 * half_length_m`` long along the surface's local x (the profile is uniform
    along y). 0 on flat and convex patches; > 0 where the surface curves up into the face: the
    half-cylinder's walls, the wave where it curves up. A rigid sponge at the start point rests on
    those high points, this far above the point itself.
    """
    theta = float(np.arctan(geometry.slope(u0)))
    t = np.array([np.cos(theta), np.sin(theta)])  # face direction in the profile plane (x, z)
    n = np.array([-np.sin(theta), np.cos(theta)])  # outward surface normal at u0
    x = u0 + np.linspace(-2.0 * half_length_m, 2.0 * half_length_m, 801)
    d = np.stack([x - u0, geometry.height(x) - geometry.height(u0)], axis=-1)  # (K, 2)
    under = np.abs(d @ t) <= half_length_m  # surface points in the face's shadow
    return max(0.0, float(np.max((d @ n)[under])))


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
        self.description = scenario_robot(scenario)
        self.world = build_world(scenario, self.description, config=world_config)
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
        self._tool_com_ft_l = tuple(np.asarray(self._tool_com_ft, dtype=float).tolist())
        self._r_ft_tool_l = tuple(self._r_ft_tool.tolist())
        # MjData's arrays keep their memory for the data's lifetime: views taken once save a
        # binding call per field and tick.
        d = self._d
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._qfrc_bias, self._actuator_force = d.qfrc_bias, d.actuator_force
        self._site_xpos, self._site_xmat, self._sensordata = d.site_xpos, d.site_xmat, d.sensordata
        self._qpos_idx, self._dof_idx = _index(w.qpos_adr), _index(w.dof_adr)
        if w.ft_torque_adr != w.ft_force_adr + 3:
            raise ValueError("the F/T sensor's force and torque must be adjacent sensor data")
        self._ft_slice = slice(w.ft_force_adr, w.ft_force_adr + 6)
        self._neg_tau_max = -w.tau_max
        self.dof = w.description.dof
        self.slices = state_slices(self.dof)
        self.state_size = state_size(self.dof)
        v = self.slices[5]
        self._v_lin, self._v_ang = slice(v.start, v.start + 3), slice(v.start + 3, v.stop)
        # The robot description's bridge: an arm that adds gravity to the command itself (from
        # its own model: Pinocchio's of the same URDF), a wrench with or without the tool's weight.
        self._arm_gravity = RobotModel(w.description) if w.description.gravity == "bridge" else None
        self._compensated = w.description.ft.compensated
        self._quat = np.zeros(4)
        self._forward_fresh = False  # mj_forward ran at the current state (read_state)
        self._reset()
        self.disturbances = DisturbanceSchedule(w, scenario)

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model of the world."""
        return self._m

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data of the world (its state)."""
        return self._d

    @property
    def dof_index(self) -> np.ndarray:
        """The MuJoCo dof addresses of the arm's joints, in joint order (7,)."""
        return self._dof_idx

    @property
    def t_sim(self) -> float:
        """Sim time of the current tick [s]."""
        return self.tick * self.dt_s

    def _reset(self) -> None:
        """Place the arm where the scenario's ``[robot] start`` says: by IK with the sponge
        just above the pattern's start point (``path``), in the ready posture, or at the given
        joint positions (checked against the joints' limits: ScenarioError naming the key).

        The gap is measured from the surface's highest point under the sponge, so a flat sponge
        on a curved surface does not start with its edges inside it.
        """
        w = self.world
        robot = self.scenario.robot
        if robot.start == "ready":
            q0 = np.array(w.description.ready_rad)
        elif robot.start == "joints":
            q0 = self._start_joints(np.array(robot.start_joints_rad, dtype=float))
        else:
            p, R = start_pose(w.geometry, self.scenario.task)
            u0 = float(pattern_uv(self.scenario.task.pattern, self.scenario.task.size_m, 0.0)[0])
            lift = bridging_gap(w.geometry, u0, 0.5 * w.tool.sponge_size_m[0])
            p = p - R[:, 2] * (self.config.start_clearance_m + lift)
            q0 = RobotModel(w.description).inverse_kinematics(p, R)
        mujoco.mj_resetData(self._m, self._d)
        self._d.qpos[w.qpos_adr] = q0
        mujoco.mj_forward(self._m, self._d)

    def _start_joints(self, q: np.ndarray) -> np.ndarray:
        """``[robot] start_joints_rad`` checked against the arm: one value per joint, each
        within its joint's position limits."""
        key = f"{self.scenario.source}: [robot].start_joints_rad"
        d = self.world.description
        if q.shape != (d.dof,):
            raise ScenarioError(f"{key} has {q.size} values: the arm has {d.dof} joints")
        urdf = build_urdf(d)
        lo = urdf_joint_limits(urdf, "lower", d.joints)
        hi = urdf_joint_limits(urdf, "upper", d.joints)
        for i in range(d.dof):
            if not lo[i] <= q[i] <= hi[i]:
                raise ScenarioError(
                    f"{key}[{i}] = {q[i]:g} is out of joint {i + 1}'s limits "
                    f"[{lo[i]:g}, {hi[i]:g}] rad"
                )
        return q

    def step(self, tau: np.ndarray | None) -> list[tuple[str, int]]:
        """Advance one tick with joint torques ``tau`` (n,) [N·m], or hold if None; for a
        description whose bridge compensates gravity (``gravity = "bridge"``) the arm adds its
        g(q) to ``tau`` first, as such an arm's own controller does.

        Torques are clipped to the arm's limits, as the real arm's driver does; a non-finite
        command is never applied (the bridge holds instead). Returns the disturbance
        transitions of this tick.
        """
        events = self.disturbances.step(self.t_sim)
        if tau is None or tau.shape != (self.dof,) or not np.isfinite(tau).all():
            self.held = True
            # Damped gravity compensation: the arm keeps its pose and bleeds off velocity.
            dof = self._dof_idx
            tau = self._qfrc_bias[dof] - self.config.hold_damping_nms * self._qvel[dof]
        else:
            self.held = False
            if self._arm_gravity is not None:  # the command is what the arm adds g(q) to
                tau = tau + self._arm_gravity.gravity(self._qpos[self._qpos_idx])
        np.clip(tau, self._neg_tau_max, self.world.tau_max, out=self._ctrl)
        if self._forward_fresh and not self.disturbances.moved:
            # read_state's mj_forward ran at this very state and only the control (and a force
            # on the tool) changed since: the acceleration stage and the integration are all of
            # mj_step that is left to compute, the same numbers (mj_step = mj_forward + them).
            mujoco.mj_step2(self._m, self._d)
        else:
            mujoco.mj_step(self._m, self._d)
        self._forward_fresh = False
        self.tick += 1
        return events

    def _contact(self) -> bool:
        """True if the sponge touches anything."""
        d = self._d
        n = d.ncon
        return bool(n) and self.world.sponge_geom in d.contact.geom[:n]

    def read_state(self, out: np.ndarray) -> tuple[bool, bool]:
        """The robot's report for the current tick (after the last step), written into ``out``
        (float64 (:attr:`state_size`,), the arrays of :class:`RobotState` one after the
        other in the order of :attr:`slices`); returns ``(contact, held)``. The same
        numbers as :meth:`state`, without an array per field: the service's 1 kHz path."""
        m, d, w = self._m, self._d, self.world
        _Q, _DQ, _TAU, _P, _QUAT, _V, _WRENCH = self.slices
        # Sensors are computed in mj_step before integration; refresh them at the new state.
        mujoco.mj_forward(m, d)
        self._forward_fresh = True
        out[_Q] = self._qpos[self._qpos_idx]
        out[_DQ] = self._qvel[self._dof_idx]
        out[_TAU] = self._actuator_force
        out[_P] = self._site_xpos[w.tool_site]
        # The sensor measures what the sensor body exerts on the tool. Remove the tool's static
        # weight (a calibrated sensor's gravity compensation); what is left is the environment's
        # wrench on the tool, about the measuring frame's origin. Python floats: the same IEEE
        # operations in the same order as numpy's elementwise ones, without an array each.
        R_ft = self._site_xmat[w.ft_site].reshape(3, 3)
        fx, fy, fz, tx, ty, tz = self._sensordata[self._ft_slice].tolist()
        w0, w1, w2 = (R_ft.T @ self._tool_weight_world).tolist()  # weight_ft
        if not self._compensated:  # the sensor's raw reading: the weight stays in it
            w0 = w1 = w2 = 0.0
        f0, f1, f2 = -fx - w0, -fy - w1, -fz - w2  # f_env
        c0, c1, c2 = self._tool_com_ft_l
        # m_env = -raw_m - com × weight_ft
        e0 = -tx - (c1 * w2 - c2 * w1)
        e1 = -ty - (c2 * w0 - c0 * w2)
        e2 = -tz - (c0 * w1 - c1 * w0)
        # Shift the moment to the tool point, r = (0, 0, L) in the measuring frame: m - r × f.
        r0, r1, r2 = self._r_ft_tool_l
        n0, n1, n2, n3, n4, n5 = (self.rng.standard_normal(6) * self._noise_std).tolist()
        out[_WRENCH] = (
            f0 + n0,
            f1 + n1,
            f2 + n2,
            (e0 - (r1 * f2 - r2 * f1)) + n3,
            (e1 - (r2 * f0 - r0 * f2)) + n4,
            (e2 - (r0 * f1 - r1 * f0)) + n5,
        )
        quat = self._quat
        mujoco.mju_mat2Quat(quat, self._site_xmat[w.tool_site])
        out[_QUAT] = quat
        twist = self._twist
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, w.tool_site, twist, 0)
        out[self._v_lin] = twist[3:]  # MuJoCo: (angular, linear)
        out[self._v_ang] = twist[:3]
        return self._contact(), self.held

    def state(self) -> RobotState:
        """The robot's report for the current tick (after the last step)."""
        v = np.empty(self.state_size)
        contact, held = self.read_state(v)
        q, dq, tau, p, quat, twist, wrench = (v[sl].copy() for sl in self.slices)
        return RobotState(
            tick=self.tick,
            t_sim=self.t_sim,
            q=q,
            dq=dq,
            tau_measured=tau,
            p_world_tool=p,
            quat_world_tool=quat,
            v_world_tool=twist,
            wrench_tool=wrench,
            contact=contact,
            held=held,
        )
