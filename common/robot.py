"""The arm and its wiping tool: one URDF, loaded by Pinocchio here and by MuJoCo in the sim.

The robot description (:mod:`common.robot_description`, ``deploy/robots/panda.toml`` by
default) names the arm's URDF; :func:`build_urdf` rewrites it once: the links the tool replaces
(a gripper) are removed, the wiping tool is mounted on the flange — a force/torque sensor body,
then a sponge holder with the sponge below it — and mesh paths are made absolute. Pinocchio
(controller kinematics and dynamics) and MuJoCo (the simulated robot) both load that same text,
so their gravity torques and mass matrices agree to round-off; joint armature and damping come
from the description in both.

Frames (all right-handed):
- ``world``: the robot base frame (the URDF's root), z up.
- ``flange``: the description's flange link, z out of the flange.
- ``tool_body``: the measuring frame of the F/T sensor (the origin of the tool link, between
  sensor body and tool), z along the flange z.
- ``tool``: the tool point, centre of the sponge's contact face, axes parallel to ``tool_body``;
  z points out of the sponge into the surface.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from common.config import load_table
from common.errors import ConfigError
from common.robot_description import (
    RobotConfig,
    RobotDescription,
    ToolSpec,
    example_robot_data_dir,
    load_description,
)
from common.scenario import ScenarioError

PANDA = load_description("panda")
"""The default robot's description (``deploy/robots/panda.toml``)."""
N_JOINTS = PANDA.dof
"""The default arm's (the Panda's) joints."""
ARM_JOINTS = PANDA.joints
FLANGE_FRAME = PANDA.flange
TOOL_FRAME = "tool"
TOOL_BODY = "tool_body"
FT_BODY = "ft_body"
SPONGE_GEOM = "sponge"

Q_READY = np.array(PANDA.ready_rad)
"""The default robot's ready posture (rad): elbow up, flange pointing down. IK starts here."""


def panda_description_dir() -> Path:
    """Folder of example-robot-data's ``panda_description`` (URDF and meshes)."""
    return example_robot_data_dir() / "panda_description"


def _num(*values: float) -> str:
    """URDF number list: shortest exact text of each value."""
    return " ".join(repr(float(v)) for v in values)


def _inertial(parent: ET.Element, mass: float, com: tuple[float, float, float], box: tuple) -> None:
    """Add an <inertial> of a solid box of size ``box`` [m] and ``mass`` [kg] at ``com``."""
    sx, sy, sz = box
    ixx = mass * (sy**2 + sz**2) / 12
    iyy = mass * (sx**2 + sz**2) / 12
    izz = mass * (sx**2 + sy**2) / 12
    inertial = ET.SubElement(parent, "inertial")
    ET.SubElement(inertial, "origin", xyz=_num(*com), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=_num(mass))
    ET.SubElement(
        inertial, "inertia", ixx=_num(ixx), ixy="0", ixz="0", iyy=_num(iyy), iyz="0", izz=_num(izz)
    )


def _box_collision(parent: ET.Element, name: str, center: tuple, size: tuple) -> None:
    col = ET.SubElement(parent, "collision", name=name)
    ET.SubElement(col, "origin", xyz=_num(*center), rpy="0 0 0")
    geom = ET.SubElement(col, "geometry")
    ET.SubElement(geom, "box", size=_num(*size))


def _fixed_joint(root: ET.Element, name: str, parent: str, child: str, xyz: tuple) -> None:
    joint = ET.SubElement(root, "joint", name=name, type="fixed")
    ET.SubElement(joint, "origin", xyz=_num(*xyz), rpy="0 0 0")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)


def _mesh_path(filename: str, urdf_dir: Path) -> str:
    """The absolute path of a URDF mesh reference: ``package://example-robot-data/robots/...``
    or a path relative to the URDF's folder."""
    package = "package://example-robot-data/robots/"
    if filename.startswith(package):
        return str(example_robot_data_dir() / filename[len(package) :])
    if filename.startswith("package://"):
        raise ConfigError(f"mesh {filename!r}: only example-robot-data packages are known")
    return str((urdf_dir / filename.removeprefix("file://")).resolve())


@functools.cache
def build_urdf(description: RobotDescription = PANDA) -> str:
    """The arm-with-tool URDF text of ``description``, shared by Pinocchio and MuJoCo.

    Removes the links the tool replaces (with their joints), adds the F/T sensor link, the tool
    link (holder + sponge) and the massless ``tool`` frame at the sponge face on the flange, and
    makes mesh paths absolute. Only collision geometry is kept (MuJoCo cannot read the visual
    .dae meshes). ConfigError if the flange or a joint is not in the URDF.
    """
    path = description.urdf_path()
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ConfigError(f"{description.source}: urdf {path}: not valid XML ({e})") from None
    links = {link.get("name") for link in root.findall("link")}
    joints = {j.get("name") for j in root.findall("joint")}
    for kind, names, have in (
        ("flange", (description.flange,), links),
        ("joints", description.joints, joints),
        ("remove_links", description.remove_links, links),
    ):
        missing = [n for n in names if n not in have]
        if missing:
            raise ConfigError(f"{description.source}: {kind}: {missing[0]!r} is not in {path}")
    removed = set(description.remove_links)
    for link in list(root.findall("link")):
        if link.get("name") in removed:
            root.remove(link)
    for joint in list(root.findall("joint")):
        if joint.find("child").get("link") in removed:
            root.remove(joint)
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for mesh in root.iter("mesh"):
        mesh.set("filename", _mesh_path(mesh.get("filename"), path.parent))
    _add_tool(root, description.tool, description.flange)
    return ET.tostring(root, encoding="unicode")


def _add_tool(root: ET.Element, tool: ToolSpec, flange: str) -> None:
    """Mount the F/T sensor, the tool link and the ``tool`` frame on ``flange``."""
    ft = ET.SubElement(root, "link", name=FT_BODY)
    _inertial(
        ft,
        tool.ft_mass_kg,
        (0.0, 0.0, tool.ft_length_m / 2),
        (2 * tool.ft_radius_m, 2 * tool.ft_radius_m, tool.ft_length_m),
    )
    col = ET.SubElement(ft, "collision", name="ft_housing")
    ET.SubElement(col, "origin", xyz=_num(0, 0, tool.ft_length_m / 2), rpy="0 0 0")
    ET.SubElement(
        ET.SubElement(col, "geometry"),
        "cylinder",
        radius=_num(tool.ft_radius_m),
        length=_num(tool.ft_length_m),
    )
    _fixed_joint(root, "ft_mount", flange, FT_BODY, (0.0, 0.0, 0.0))

    # The tool link's origin is the F/T measuring frame, so a MuJoCo site there measures the
    # interaction between sensor and tool, like the real sensor's measuring plane.
    body = ET.SubElement(root, "link", name=TOOL_BODY)
    hz, sz = tool.holder_size_m[2], tool.sponge_size_m[2]
    com = tuple(tool.tool_com_ft)
    _inertial(body, tool.tool_mass_kg, com, (tool.holder_size_m[0], tool.holder_size_m[1], hz + sz))
    _box_collision(body, "holder", (0.0, 0.0, hz / 2), tool.holder_size_m)
    _box_collision(body, SPONGE_GEOM, (0.0, 0.0, hz + sz / 2), tool.sponge_size_m)
    _fixed_joint(root, "ft_joint", FT_BODY, TOOL_BODY, (0.0, 0.0, tool.ft_length_m))

    ET.SubElement(root, "link", name=TOOL_FRAME)
    _fixed_joint(root, "tool_joint", TOOL_BODY, TOOL_FRAME, (0.0, 0.0, tool.tool_length_m))


def urdf_joint_limits(urdf: str, attribute: str, names: tuple[str, ...] = ARM_JOINTS) -> np.ndarray:
    """One ``<limit>`` attribute (n,) of the joints ``names`` from the URDF: ``effort`` [N·m],
    ``velocity`` [rad/s], ``lower`` / ``upper`` [rad]."""
    joints = {j.get("name"): j for j in ET.fromstring(urdf).findall("joint")}
    return np.array([float(joints[name].find("limit").get(attribute)) for name in names])


@dataclass(frozen=True)
class Limits:
    """Joint limits: position, velocity and torque from the URDF, the torque rate from the
    description (the URDF has none). Units: rad, rad/s, N·m; torque rate [N·m/s]."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    tau_max: np.ndarray
    dtau_max: np.ndarray = field(default_factory=lambda: np.array(PANDA.torque_rate_nm_per_s))


class RobotModel:
    """Pinocchio kinematics and dynamics of the arm with its tool, from its description.

    All methods take joint positions ``q`` (n,) [rad] and, where needed, velocities ``dq``
    (n,) [rad/s]. Jacobians are 6×n with rows (linear, angular) in the world-aligned tool frame.
    """

    def __init__(self, description: RobotDescription = PANDA) -> None:
        self._pin = pin
        self.description = description
        self.tool = description.tool
        self.urdf = build_urdf(description)
        self.model = pin.buildModelFromXML(self.urdf)
        names = tuple(self.model.names)[1:]
        if names != description.joints:
            raise ConfigError(
                f"{description.source}: joints: the URDF's actuated joints are "
                f"{', '.join(names)} in that order, the description names "
                f"{', '.join(description.joints)}"
            )
        if self.model.nq != description.dof:
            raise ConfigError(f"{description.source}: only revolute and prismatic joints")
        self.dof = description.dof
        self.model.armature = np.array(description.armature_kgm2, dtype=float)
        self.data = self.model.createData()
        self.tool_id = self.model.getFrameId(TOOL_FRAME)
        self.ready = np.array(description.ready_rad)
        self.limits = Limits(
            q_min=self.model.lowerPositionLimit.copy(),
            q_max=self.model.upperPositionLimit.copy(),
            dq_max=self.model.velocityLimit.copy(),
            tau_max=self.model.effortLimit.copy(),
            dtau_max=np.array(description.torque_rate_nm_per_s),
        )

    def forward(self, q: np.ndarray) -> None:
        """Update frame placements and joint Jacobians for ``q`` (call before the queries)."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        pin.computeJointJacobians(self.model, self.data, q)

    def tool_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(p_world_tool (3,), R_world_tool (3, 3))`` of the tool point [m]."""
        self.forward(q)
        T = self.data.oMf[self.tool_id]
        return T.translation.copy(), T.rotation.copy()

    def tool_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Jacobian of the tool point, world-aligned, shape (6, n): v_world_tool = J @ dq."""
        self.forward(q)
        return self._pin.getFrameJacobian(
            self.model, self.data, self.tool_id, self._pin.LOCAL_WORLD_ALIGNED
        )

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques g(q) (n,) [N·m]."""
        return self._pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Coriolis, centrifugal and gravity torques C(q, dq)·dq + g(q), shape (n,) [N·m]."""
        return self._pin.nonLinearEffects(self.model, self.data, q, dq).copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia M(q) (n, n) [kg·m²], armature included, symmetric."""
        M = self._pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def inverse_kinematics(
        self,
        p_world_tool: np.ndarray,
        R_world_tool: np.ndarray,
        q0: np.ndarray | None = None,
        iters: int = 500,
        tol: float = 1e-10,
    ) -> np.ndarray:
        """Joint positions that put the tool at the given pose (damped least squares).

        Starts from ``q0`` (the ready posture if None) and stays within the joint limits.
        Raises ConfigError if the pose is not reached to 1e-6 m / rad, naming the residual (the
        target is out of reach).
        """
        pin = self._pin
        target = pin.SE3(np.asarray(R_world_tool, float), np.asarray(p_world_tool, float))
        q0 = self.ready if q0 is None else np.asarray(q0, dtype=float)
        q = np.array(q0, dtype=float)
        damping = 1e-6
        err = np.full(6, np.inf)
        for _ in range(iters):
            self.forward(q)
            # Error in the world-aligned tool frame: linear part, then rotation vector.
            T = self.data.oMf[self.tool_id]
            e_lin = target.translation - T.translation
            e_rot = pin.log3(target.rotation @ T.rotation.T)
            err = np.concatenate([e_lin, e_rot])
            if np.linalg.norm(err) < tol:
                break
            J = pin.getFrameJacobian(self.model, self.data, self.tool_id, pin.LOCAL_WORLD_ALIGNED)
            # Null-space pull towards q0 keeps the elbow in the ready posture's branch.
            JJt = J @ J.T + damping * np.eye(6)
            J_pinv = J.T @ np.linalg.solve(JJt, np.eye(6))
            dq = J_pinv @ err + (np.eye(self.dof) - J_pinv @ J) @ (0.1 * (q0 - q))
            q = np.clip(q + dq, self.limits.q_min, self.limits.q_max)
        if np.linalg.norm(err[:3]) > 1e-6 or np.linalg.norm(err[3:]) > 1e-6:
            raise ConfigError(
                f"tool pose p={np.round(p_world_tool, 3).tolist()} is out of reach: IK residual "
                f"{np.linalg.norm(err[:3]):.2e} m, {np.linalg.norm(err[3:]):.2e} rad"
            )
        return q


def tool_weight_wrench(tool: ToolSpec, R_world_tool: np.ndarray, gravity: np.ndarray) -> np.ndarray:
    """What the carried tool's weight adds to an F/T wrench that is not compensated for it:
    (force, moment) (6,) in the tool frame at the tool point, for the tool's rotation
    ``R_world_tool`` (3, 3) and ``gravity`` (3,) world [m/s²]. A compensated wrench is the
    uncompensated one minus this."""
    f = tool.tool_mass_kg * (np.asarray(R_world_tool).T @ np.asarray(gravity, float))
    com = tool.tool_com_ft - np.array([0.0, 0.0, tool.tool_length_m])  # from the tool point
    return np.concatenate((f, np.cross(com, f)))


def scenario_robot(scenario) -> RobotDescription:
    """The description of the scenario's ``[robot] description``: a shipped name, or a path
    relative to the scenario file's folder; ScenarioError naming the key."""
    name = scenario.robot.description
    source = Path(scenario.source)
    if ("/" in name or name.endswith(".toml")) and not Path(name).is_absolute():
        if source.suffix == ".toml":
            name = str(source.parent / name)
    try:
        return load_description(name)
    except ConfigError as e:
        raise ScenarioError(f"{scenario.source}: [robot].description: {e}") from None


def configured_robot(
    config_path: str | Path | None, description: str | None = None
) -> RobotDescription:
    """The robot a service serves: ``description`` (a shipped name or a path, the command
    line's) or else the ``[robot]`` table of config file ``config_path`` (the Panda without
    one); ConfigError naming the file and the key."""
    robot = load_table(RobotConfig, config_path, "robot")
    source = f"{config_path}: robot.description" if description is None else "--description"
    name = robot.description if description is None else description
    try:
        return load_description(name)
    except ConfigError as e:
        raise ConfigError(f"{source} = {name!r}: {e}") from None
