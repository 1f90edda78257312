"""The simulated wiping world, compiled with MuJoCo's MjSpec.

The arm is the URDF of :mod:`common.robot` (the same text Pinocchio loads); this module adds what
only the simulation has: torque motors with the arm's torque limits, the F/T sensor at the
measuring frame, soft sponge contact, the scenario's surface and the bodies that disturbances
move in (obstacles, the hand). Geometry of the surfaces comes from :mod:`common.surface`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from common.robot import (
    FT_BODY,
    PANDA,
    SPONGE_GEOM,
    TOOL_BODY,
    TOOL_FRAME,
    build_urdf,
    urdf_joint_limits,
)
from common.robot_description import RobotDescription, ToolSpec
from common.surface import SurfaceGeometry

# Collision groups: robot geoms touch the environment, never each other; environment geoms
# (surface, obstacles) never touch each other. MuJoCo collides a pair when
# (contype_a & conaffinity_b) or (contype_b & conaffinity_a).
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 0
ENV_CONTYPE, ENV_CONAFFINITY = 0, 2

SURFACE_BODY = "surface"
PARK_POS = np.array([0.0, 0.0, -5.0])  # where idle obstacle bodies wait, far below the scene
HAND_FINGER_RADIUS_M = 0.009  # the block's finger capsules


@dataclass(frozen=True)
class WorldConfig:
    """Physics settings of the simulated world.

    dt_s: physics and control period [s]; the bridge publishes one state per step.
    sponge_solref: MuJoCo (timeconst [s], dampratio) of the sponge contact, critically damped.
    sponge_solimp: MuJoCo impedance (dmin, dmax, width [m], mid, power) of the sponge contact.
        MuJoCo's defaults make a nearly hard contact (µm penetration): with the arm's light
        distal links the sponge then hops as soon as it slides with friction, and a somewhat
        stiffer sponge still rocks onto an edge. These values give a sponge that compresses a
        few mm at 10 N and slides flat and smoothly (seen in development, not benchmarked).
    sponge_friction: sliding friction of the sponge geom; MuJoCo takes the max of the two geoms,
        so it is kept low and the surface's scenario friction governs.
    surface_segment_m: length of the chords that make up the curved surfaces [m].
    """

    dt_s: float = 0.001
    sponge_solref: tuple[float, float] = (0.05, 1.0)
    sponge_solimp: tuple[float, float, float, float, float] = (0.05, 0.2, 0.01, 0.5, 2.0)
    sponge_friction: float = 0.01
    surface_segment_m: float = 0.01


@dataclass
class World:
    """A compiled world and the ids the bridge needs each step."""

    model: mujoco.MjModel
    data: mujoco.MjData
    geometry: SurfaceGeometry
    description: RobotDescription
    qpos_adr: np.ndarray  # (n,) qpos addresses of the arm joints
    dof_adr: np.ndarray  # (n,) dof addresses
    tau_max: np.ndarray  # (n,) [N·m]
    ft_force_adr: int
    ft_torque_adr: int
    tool_body: int
    ft_body: int
    tool_site: int
    ft_site: int
    sponge_geom: int
    surface_body: int
    surface_mocap: int
    surface_geoms: tuple[int, ...]
    robot_geoms: frozenset[int]
    obstacle_mocap: dict[str, int]  # body name → mocap index

    @property
    def tool(self) -> ToolSpec:
        """The arm's wiping tool."""
        return self.description.tool


def _mujoco_urdf(description: RobotDescription) -> str:
    """The shared URDF plus MuJoCo's compiler options (ignored by Pinocchio)."""
    urdf = build_urdf(description)
    extra = '<mujoco><compiler discardvisual="true" fusestatic="false"/></mujoco>'
    return urdf.replace("</robot>", extra + "</robot>")


def _add_surface(spec: mujoco.MjSpec, geo: SurfaceGeometry, friction: float, segment_m: float):
    """Add the mocap body of the surface and its geoms, built from the analytic profile."""
    R = geo.R_world_surface
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.flatten())
    body = spec.worldbody.add_body(name=SURFACE_BODY, mocap=True, pos=geo.center_world, quat=quat)
    ext = geo.half_extent_m
    thick = 0.02
    common = dict(
        contype=ENV_CONTYPE,
        conaffinity=ENV_CONAFFINITY,
        friction=[friction, 0.005, 0.0001],
        rgba=[0.75, 0.72, 0.65, 1.0],
    )
    if geo.shape in ("flat", "slope"):
        body.add_geom(
            name="surface_0",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[ext, ext, thick],
            pos=[0, 0, -thick],
            **common,
        )
    elif geo.shape == "step" and geo.step_run_m <= 0.0:
        half = ext / 2
        body.add_geom(
            name="surface_0",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half, ext, thick],
            pos=[-half, 0, -thick],
            **common,
        )
        h = geo.step_height_m
        body.add_geom(
            name="surface_1",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half, ext, thick + max(h, 0) / 2 + max(-h, 0) / 2],
            pos=[half, 0, -thick + h / 2],
            **common,
        )
    else:
        # Curved profiles and a rounded riser as a chain of thin boxes, each the chord of one
        # segment of h(x).
        # (A MuJoCo height field was tried first: its per-prism contacts flip the contact
        # normal and friction direction under a sliding sponge, and force tracking was
        # several times worse than on the chain.)
        ext_x = geo.half_extent_x_m
        n = max(2, round(2 * ext_x / segment_m))
        xs = geo.profile_x(np.linspace(-ext_x, ext_x, n + 1))
        zs = geo.height(xs)
        for i in range(len(xs) - 1):
            dx, dz = xs[i + 1] - xs[i], zs[i + 1] - zs[i]
            angle = float(np.arctan2(dz, dx))
            normal = np.array([-np.sin(angle), 0.0, np.cos(angle)])
            center = np.array([(xs[i] + xs[i + 1]) / 2, 0.0, (zs[i] + zs[i + 1]) / 2])
            quat = np.zeros(4)
            mujoco.mju_axisAngle2Quat(quat, np.array([0.0, 1.0, 0.0]), -angle)
            # 2 % longer than the chord so neighbours overlap and leave no gap at the seams.
            body.add_geom(
                name=f"surface_{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.51 * float(np.hypot(dx, dz)), ext, thick],
                pos=center - thick * normal,
                quat=quat,
                **common,
            )
    return body


def obstacle_footprint_radius(dist) -> float:
    """Radius [m] about an obstacle body's origin of a circle that holds its whole footprint.

    dist: a collision or block disturbance; the shapes are those :func:`_add_obstacles` builds.
    """
    if dist.kind == "collision":
        return 0.5 * float(np.hypot(dist.size_m, dist.size_m))
    w = dist.size_m
    palm = float(np.hypot(w / 2, 0.45 * w))
    # The fingers reach past the palm along +x: tip at 1.1 w, outermost finger at 0.3 w.
    fingers = float(np.hypot(1.1 * w + HAND_FINGER_RADIUS_M, 0.3 * w + HAND_FINGER_RADIUS_M))
    return max(palm, fingers)


def _add_obstacles(spec: mujoco.MjSpec, disturbances) -> None:
    """One parked mocap body per collision / block disturbance; moved in when it starts."""
    for i, dist in enumerate(disturbances):
        name = f"obstacle_{i}"
        env = dict(contype=ENV_CONTYPE, conaffinity=ENV_CONAFFINITY, friction=[0.6, 0.005, 0.0001])
        if dist.kind == "collision":
            body = spec.worldbody.add_body(name=name, mocap=True, pos=PARK_POS)
            a = dist.size_m / 2
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[a, a, a],
                pos=[0, 0, a],
                rgba=[0.85, 0.35, 0.2, 1.0],
                **env,
            )
        elif dist.kind == "block":
            # A hand lying flat: palm box and four finger capsules, all on the surface.
            body = spec.worldbody.add_body(name=name, mocap=True, pos=PARK_POS)
            w = dist.size_m
            palm = [w / 2, 0.45 * w, 0.0125]
            skin = dict(rgba=[0.95, 0.76, 0.62, 1.0], solref=[0.01, 1.0], **env)
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=palm, pos=[0, 0, palm[2]], **skin)
            for k in range(4):
                y = (-0.3 + 0.2 * k) * w
                body.add_geom(
                    type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    size=[HAND_FINGER_RADIUS_M, 0.3 * w],
                    pos=[w / 2 + 0.3 * w, y, HAND_FINGER_RADIUS_M],
                    quat=[0.7071068, 0, 0.7071068, 0],
                    **skin,
                )


def build_world(
    scenario,
    description: RobotDescription = PANDA,
    config: WorldConfig = WorldConfig(),
) -> World:
    """Compile the MuJoCo world of ``scenario`` (a :class:`common.scenario.Scenario`) with the
    arm of ``description``."""
    urdf = build_urdf(description)
    spec = mujoco.MjSpec.from_string(_mujoco_urdf(description))
    spec.option.timestep = config.dt_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC

    arm_joints = description.joints
    tau_max = urdf_joint_limits(urdf, "effort", arm_joints)
    for i, name in enumerate(arm_joints):
        j = spec.joint(name)
        j.armature = description.armature_kgm2[i]
        j.damping = [description.damping_nms_per_rad[i], 0.0, 0.0]  # linear viscous term only
        act = spec.add_actuator(name=f"tau_{i + 1}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.ctrllimited = True
        act.ctrlrange = [-tau_max[i], tau_max[i]]

    for g in spec.geoms:
        g.contype, g.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
    sponge = spec.geom(SPONGE_GEOM)
    # The URDF's sponge box, rounded: an ellipsoid with the box's half-extents. Its smooth bottom
    # gives one contact patch that slides continuously, where a box against a height field or a
    # box's corners against a plane switch contact sets and chatter.
    sponge.type = mujoco.mjtGeom.mjGEOM_ELLIPSOID
    sponge.solref = list(config.sponge_solref)
    sponge.solimp = list(config.sponge_solimp)
    sponge.friction = [config.sponge_friction, 0.005, 0.0001]
    sponge.condim = 4  # sliding and torsional friction, as a flat sponge has
    sponge.rgba = [0.95, 0.85, 0.2, 1.0]
    sponge.solmix = 1000.0  # its solref/solimp govern its contacts; friction: max of the pair

    tool_body = spec.body(TOOL_BODY)
    tool_body.add_site(name="ft_site", pos=[0, 0, 0])
    spec.body(TOOL_FRAME).add_site(name="tool_site", pos=[0, 0, 0])
    spec.add_sensor(
        name="ft_force",
        type=mujoco.mjtSensor.mjSENS_FORCE,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="ft_site",
    )
    spec.add_sensor(
        name="ft_torque",
        type=mujoco.mjtSensor.mjSENS_TORQUE,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="ft_site",
    )

    geo = SurfaceGeometry.from_scenario(scenario.surface)
    _add_surface(spec, geo, scenario.surface.friction, config.surface_segment_m)
    _add_obstacles(spec, scenario.disturbances)
    spec.worldbody.add_light(pos=[0.5, 0, 2.0], dir=[0, 0, -1])

    model = spec.compile()
    data = mujoco.MjData(model)
    jid = [model.joint(n).id for n in arm_joints]
    links = {link.get("name") for link in ET.fromstring(urdf).findall("link")}
    robot_bodies = {model.body(i).id for i in range(1, model.nbody) if model.body(i).name in links}
    robot_bodies -= {model.body(TOOL_FRAME).id}  # the massless tool point has no geom
    surface_body = model.body(SURFACE_BODY).id
    obstacle_mocap = {
        model.body(i).name: int(model.body_mocapid[i])
        for i in range(model.nbody)
        if model.body(i).name.startswith("obstacle_")
    }
    return World(
        model=model,
        data=data,
        geometry=geo,
        description=description,
        qpos_adr=np.array([model.jnt_qposadr[j] for j in jid]),
        dof_adr=np.array([model.jnt_dofadr[j] for j in jid]),
        tau_max=tau_max,
        ft_force_adr=int(model.sensor_adr[model.sensor("ft_force").id]),
        ft_torque_adr=int(model.sensor_adr[model.sensor("ft_torque").id]),
        tool_body=model.body(TOOL_BODY).id,
        ft_body=model.body(FT_BODY).id,
        tool_site=model.site("tool_site").id,
        ft_site=model.site("ft_site").id,
        sponge_geom=model.geom(SPONGE_GEOM).id,
        surface_body=surface_body,
        surface_mocap=int(model.body_mocapid[surface_body]),
        surface_geoms=tuple(g for g in range(model.ngeom) if model.geom_bodyid[g] == surface_body),
        robot_geoms=frozenset(
            g for g in range(model.ngeom) if model.geom_bodyid[g] in robot_bodies
        ),
        obstacle_mocap=obstacle_mocap,
    )
