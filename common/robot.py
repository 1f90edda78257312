"""The arm and its wiping tool: one URDF, loaded by Pinocchio here and by MuJoCo in the sim.

The Franka Panda URDF of ``example-robot-data`` is the single source of truth. :func:`build_urdf`
rewrites it once: the gripper (hand and fingers) is replaced by the wiping tool — a force/torque
sensor body on the flange and a sponge holder with the sponge below it — and mesh paths are made
absolute. Pinocchio (controller kinematics and dynamics) and MuJoCo (the simulated robot) both
load that same text, so their gravity torques and mass matrices agree to round-off; joint armature
and damping are set from :class:`JointSpec` in both.

Frames (all right-handed):
- ``world``: the robot base frame (``panda_link0``), z up.
- ``flange``: ``panda_link8``, z out of the flange.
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

import cmeel  # shipped with example-robot-data
import numpy as np
import pinocchio as pin

from common.errors import ConfigError

N_JOINTS = 7
ARM_JOINTS = tuple(f"panda_joint{i + 1}" for i in range(N_JOINTS))
FLANGE_FRAME = "panda_link8"
TOOL_FRAME = "tool"
TOOL_BODY = "tool_body"
FT_BODY = "ft_body"
SPONGE_GEOM = "sponge"

# A comfortable wiping posture (rad): elbow up, flange pointing down. IK starts from here.
Q_READY = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, np.pi / 4])


@dataclass(frozen=True)
class ToolSpec:
    """Geometry and inertia of the wiping tool that replaces the gripper.

    The sensor is a cylinder on the flange; the tool body below it holds a box sponge. Masses
    matter: the controller compensates their gravity through Pinocchio, the bridge removes the
    tool's static load from the raw F/T reading as a calibrated real sensor would.
    """

    ft_mass_kg: float = 0.25  # F/T sensor housing (about an ATI Mini45 with adapter)
    ft_radius_m: float = 0.035
    ft_length_m: float = 0.03  # flange → measuring frame
    holder_mass_kg: float = 0.12  # sponge holder plate (rigid)
    holder_size_m: tuple[float, float, float] = (0.09, 0.07, 0.015)
    sponge_mass_kg: float = 0.03
    sponge_size_m: tuple[float, float, float] = (0.09, 0.07, 0.03)  # x, y, thickness

    @property
    def tool_length_m(self) -> float:
        """Distance from the F/T measuring frame to the sponge face [m]."""
        return self.holder_size_m[2] + self.sponge_size_m[2]

    @property
    def tool_mass_kg(self) -> float:
        """Mass below the F/T measuring frame [kg]: what the sensor carries."""
        return self.holder_mass_kg + self.sponge_mass_kg

    @property
    def tool_com_ft(self) -> np.ndarray:
        """Centre of mass of the carried tool in the measuring (``tool_body``) frame [m], (3,)."""
        z_holder = self.holder_size_m[2] / 2
        z_sponge = self.holder_size_m[2] + self.sponge_size_m[2] / 2
        z = (self.holder_mass_kg * z_holder + self.sponge_mass_kg * z_sponge) / self.tool_mass_kg
        return np.array([0.0, 0.0, z])


@dataclass(frozen=True)
class JointSpec:
    """Joint parameters added to the URDF's, identical in both models.

    armature: reflected rotor inertia per joint [kg·m²]; stabilises the stiff 1 ms loop.
    damping: viscous joint friction per joint [N·m·s/rad], seen only by the simulated robot's
        physics; the controller does not model it (as on a real arm).
    """

    armature: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05)
    damping: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2)

    def __post_init__(self) -> None:
        for name in ("armature", "damping"):
            values = getattr(self, name)
            if len(values) != N_JOINTS or any(v < 0 for v in values):
                raise ConfigError(f"JointSpec.{name} must be {N_JOINTS} values >= 0, got {values}")


@functools.cache
def panda_description_dir() -> Path:
    """Folder of example-robot-data's ``panda_description`` (URDF and meshes)."""
    base = Path(cmeel.__file__).resolve().parent
    candidates = [
        base.parent / "cmeel.prefix/share/example-robot-data/robots/panda_description",
        *Path(base.parent).glob("**/example-robot-data/robots/panda_description"),
    ]
    for c in candidates:
        if (c / "urdf" / "panda.urdf").is_file():
            return c
    raise ConfigError(
        "example-robot-data's panda_description was not found; install example-robot-data "
        "(make setup does)"
    )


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


@functools.cache
def build_urdf(tool: ToolSpec = ToolSpec()) -> str:
    """The arm-with-tool URDF text, shared by Pinocchio and MuJoCo.

    Removes the gripper, adds the F/T sensor link, the tool link (holder + sponge) and the
    massless ``tool`` frame at the sponge face, and makes mesh paths absolute. Only collision
    geometry is kept (MuJoCo cannot read the visual .dae meshes).
    """
    desc = panda_description_dir()
    root = ET.parse(desc / "urdf" / "panda.urdf").getroot()
    gripper = {"panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"}
    for link in list(root.findall("link")):
        if link.get("name") in gripper:
            root.remove(link)
    for joint in list(root.findall("joint")):
        if joint.find("child").get("link") in gripper:
            root.remove(joint)
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for mesh in root.iter("mesh"):
        rel = mesh.get("filename").split("panda_description/", 1)[1]
        mesh.set("filename", str(desc / rel))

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
    _fixed_joint(root, "ft_mount", FLANGE_FRAME, FT_BODY, (0.0, 0.0, 0.0))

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
    return ET.tostring(root, encoding="unicode")


def urdf_joint_limits(urdf: str, attribute: str) -> np.ndarray:
    """One ``<limit>`` attribute (7,) of the arm joints from the URDF: ``effort`` [N·m],
    ``velocity`` [rad/s], ``lower`` / ``upper`` [rad]."""
    joints = {j.get("name"): j for j in ET.fromstring(urdf).findall("joint")}
    return np.array([float(joints[name].find("limit").get(attribute)) for name in ARM_JOINTS])


@dataclass(frozen=True)
class Limits:
    """Joint limits read from the URDF. Units: rad, rad/s, N·m; torque rate [N·m/s]."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    tau_max: np.ndarray
    # Franka's documented torque-rate limit; the URDF has none.
    dtau_max: np.ndarray = field(default_factory=lambda: np.full(N_JOINTS, 1000.0))


class RobotModel:
    """Pinocchio kinematics and dynamics of the arm with its tool.

    All methods take joint positions ``q`` (7,) [rad] and, where needed, velocities ``dq`` (7,)
    [rad/s]. Jacobians are 6×7 with rows (linear, angular) in the world-aligned tool frame.
    """

    def __init__(self, tool: ToolSpec = ToolSpec(), joints: JointSpec = JointSpec()) -> None:
        self._pin = pin
        self.tool = tool
        self.joints = joints
        self.urdf = build_urdf(tool)
        self.model = pin.buildModelFromXML(self.urdf)
        if self.model.nq != N_JOINTS:
            raise ConfigError(f"expected a {N_JOINTS}-joint arm, the URDF has {self.model.nq}")
        self.model.armature = np.array(joints.armature, dtype=float)
        self.data = self.model.createData()
        self.tool_id = self.model.getFrameId(TOOL_FRAME)
        self.limits = Limits(
            q_min=self.model.lowerPositionLimit.copy(),
            q_max=self.model.upperPositionLimit.copy(),
            dq_max=self.model.velocityLimit.copy(),
            tau_max=self.model.effortLimit.copy(),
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
        """Jacobian of the tool point, world-aligned, shape (6, 7): v_world_tool = J @ dq."""
        self.forward(q)
        return self._pin.getFrameJacobian(
            self.model, self.data, self.tool_id, self._pin.LOCAL_WORLD_ALIGNED
        )

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques g(q) (7,) [N·m]."""
        return self._pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Coriolis, centrifugal and gravity torques C(q, dq)·dq + g(q), shape (7,) [N·m]."""
        return self._pin.nonLinearEffects(self.model, self.data, q, dq).copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia M(q) (7, 7) [kg·m²], armature included, symmetric."""
        M = self._pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def inverse_kinematics(
        self,
        p_world_tool: np.ndarray,
        R_world_tool: np.ndarray,
        q0: np.ndarray = Q_READY,
        iters: int = 500,
        tol: float = 1e-10,
    ) -> np.ndarray:
        """Joint positions that put the tool at the given pose (damped least squares).

        Starts from ``q0`` and stays within the joint limits. Raises ConfigError if the pose is
        not reached to 1e-6 m / rad, naming the residual (the target is out of reach).
        """
        pin = self._pin
        target = pin.SE3(np.asarray(R_world_tool, float), np.asarray(p_world_tool, float))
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
            dq = J_pinv @ err + (np.eye(N_JOINTS) - J_pinv @ J) @ (0.1 * (q0 - q))
            q = np.clip(q + dq, self.limits.q_min, self.limits.q_max)
        if np.linalg.norm(err[:3]) > 1e-6 or np.linalg.norm(err[3:]) > 1e-6:
            raise ConfigError(
                f"tool pose p={np.round(p_world_tool, 3).tolist()} is out of reach: IK residual "
                f"{np.linalg.norm(err[:3]):.2e} m, {np.linalg.norm(err[3:]):.2e} rad"
            )
        return q
