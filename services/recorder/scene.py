"""The 3-D scene of a recording: the arm posed from q, the surface, the planned path, obstacles.

Plain geometry over numpy and Pinocchio, no Rerun. The arm's geometry is the collision geometry
of the URDF :func:`common.robot.build_urdf` builds (the Panda's STL meshes from
example-robot-data, the F/T housing, the holder and the sponge box), and its link poses come from
Pinocchio's forward kinematics of that same URDF. The surface is built from the scenario's
:class:`~common.surface.SurfaceGeometry` when the recorder knows the scenario, otherwise as a
flat patch in the task frame. Frames: everything is in the world frame (``panda_link0``), z up.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin

from common.pattern import pattern_uv
from common.robot import PANDA, RobotModel
from common.robot_description import RobotDescription, ToolSpec
from common.surface import SurfaceGeometry
from services.recorder.batches import (
    RGB,
    BoxSet,
    Cylinders,
    Mesh,
    MeshFile,
    Static,
    StaticBoxes,
    Strip,
)

ROBOT_ENTITY = "/world/robot"
LINK_COLOR: RGB = (225, 225, 228)
TOOL_COLOR: RGB = (70, 70, 75)
SPONGE_COLOR: RGB = (242, 217, 51)
SURFACE_COLOR: RGB = (191, 184, 166)
PATH_COLOR: RGB = (40, 120, 220)
COLLISION_COLOR: RGB = (217, 89, 51)
HAND_COLOR: RGB = (242, 194, 158)
PATH_LIFT_M = 0.002  # the planned path is drawn this far above the surface, to stay visible


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z), normalised first (Pinocchio's)."""
    w, x, y, z = np.asarray(q, dtype=float)
    return pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), Rerun's order, of a rotation matrix (3, 3) (Pinocchio's)."""
    return np.array(pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs())


def _floats(text: str | None, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split()) if text else (0.0,) * n


class ArmScene:
    """Geometry and forward kinematics of the arm with its tool, for the 3-D view.

    Each link that carries geometry is one entity ``/world/robot/<link>``; its pose relative to
    the world is logged per frame (:meth:`poses`) and its geometry once (:meth:`statics`).
    """

    def __init__(self, description: RobotDescription = PANDA) -> None:
        self._pin = pin
        self.robot = RobotModel(description)
        self._geometry: dict[str, list[ET.Element]] = {}
        for link in ET.fromstring(self.robot.urdf).findall("link"):
            collisions = link.findall("collision")
            if collisions:
                self._geometry[link.get("name")] = collisions
        self.links: tuple[str, ...] = tuple(self._geometry)
        self._frame_ids = [self.robot.model.getFrameId(name) for name in self.links]

    def entity(self, link: str) -> str:
        """Entity path of a link."""
        return f"{ROBOT_ENTITY}/{link}"

    def statics(self) -> list[Static]:
        """The geometry of every link in its own frame: meshes, the F/T housing, the sponge."""
        out: list[Static] = []
        for link, collisions in self._geometry.items():
            base = self.entity(link)
            for j, col in enumerate(collisions):
                origin = col.find("origin")
                xyz = np.array(_floats(origin.get("xyz") if origin is not None else None, 3))
                rpy = _floats(origin.get("rpy") if origin is not None else None, 3)
                quat = matrix_to_quat_xyzw(self._pin.rpy.rpyToMatrix(*rpy))
                geom = col.find("geometry")[0]
                name = col.get("name") or f"collision_{j}"
                if geom.tag == "mesh":
                    if np.any(xyz) or np.any(rpy):
                        raise ValueError(f"{link}: mesh collision with an origin is not drawn")
                    out.append(MeshFile(base, geom.get("filename"), LINK_COLOR))
                elif geom.tag == "box":
                    half = np.array(_floats(geom.get("size"), 3)) / 2
                    color = SPONGE_COLOR if name == "sponge" else TOOL_COLOR
                    boxes = BoxSet(xyz[None], half[None], quat[None], color)
                    out.append(StaticBoxes(f"{base}/{name}", boxes))
                elif geom.tag == "cylinder":
                    out.append(
                        Cylinders(
                            f"{base}/{name}",
                            centers=xyz[None],
                            lengths=np.array([float(geom.get("length"))]),
                            radii=np.array([float(geom.get("radius"))]),
                            color=TOOL_COLOR,
                        )
                    )
        return out

    def poses(self, q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World poses of every link for joint positions q (n, 7) [rad].

        Returns ``{link: (translation (n, 3) [m], quat_xyzw (n, 4))}``.
        """
        pin, model, data = self._pin, self.robot.model, self.robot.data
        q = np.atleast_2d(np.asarray(q, dtype=float))
        n = q.shape[0]
        trans = np.zeros((len(self.links), n, 3))
        quats = np.zeros((len(self.links), n, 4))
        for k in range(n):
            pin.framesForwardKinematics(model, data, q[k])
            for i, fid in enumerate(self._frame_ids):
                xyz_quat = pin.SE3ToXYZQUAT(data.oMf[fid])  # x, y, z, qx, qy, qz, qw
                trans[i, k] = xyz_quat[:3]
                quats[i, k] = xyz_quat[3:]
        return {link: (trans[i], quats[i]) for i, link in enumerate(self.links)}


def surface_mesh(geo: SurfaceGeometry, n_x: int = 121) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a surface: vertices (v, 3) [m] in world, triangles (t, 3).

    The profile h(x) is uniform along y, so two rows of vertices along y carry it; a vertical
    riser gets a vertical edge (two vertices at x = 0), a rounded one 16 segments.
    """
    ext_x, ext_y = geo.half_extent_x_m, geo.half_extent_m
    xs = geo.profile_x(np.linspace(-ext_x, ext_x, n_x))
    zs = geo.height(xs)
    local = np.concatenate(
        [np.stack([xs, np.full_like(xs, y), zs], axis=1) for y in (-ext_y, ext_y)]
    )  # (2 n, 3): row y = -ext first, then y = +ext
    vertices = np.asarray(geo.center_world) + local @ geo.R_world_surface.T
    n = xs.size
    i = np.arange(n - 1)
    triangles = np.concatenate(
        [np.stack([i, i + 1, n + i], axis=1), np.stack([i + 1, n + i + 1, n + i], axis=1)]
    )
    return vertices, triangles


def task_patch(anchor_world: np.ndarray, R_world_task: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A flat square patch in the task frame's tangent plane, when the surface is not known."""
    h = SurfaceGeometry.half_extent_m  # the sim's patch
    corners = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return np.asarray(anchor_world) + corners @ R_world_task.T, np.array([[0, 1, 2], [0, 2, 3]])


def planned_path(
    pattern: str,
    size_m: float,
    anchor_world: np.ndarray,
    R_world_task: np.ndarray,
    geo: SurfaceGeometry | None = None,
    n: int = 400,
) -> np.ndarray:
    """One loop of the wiping pattern (n + 1, 3) [m], on the surface if its geometry is known."""
    uv = pattern_uv(pattern, size_m, np.linspace(0.0, 2 * np.pi, n + 1))  # (n + 1, 2)
    if geo is not None:
        return geo.point_world(uv) + PATH_LIFT_M * geo.normal_world(uv)
    local = np.concatenate([uv, np.full((uv.shape[0], 1), PATH_LIFT_M)], axis=1)
    return np.asarray(anchor_world) + local @ R_world_task.T


def scene_statics(task, geo: SurfaceGeometry | None = None) -> list[Static]:
    """Surface and planned path of a task (a :class:`common.messages.Task`).

    geo: the scenario's surface; None draws a flat patch in the task frame.
    """
    R_task = quat_wxyz_to_matrix(task.quat_world_task)
    if geo is not None:
        vertices, triangles = surface_mesh(geo)
    else:
        vertices, triangles = task_patch(task.anchor_world, R_task)
    path = planned_path(task.pattern, task.size_m, task.anchor_world, R_task, geo)
    return [
        Mesh("/world/surface", vertices, triangles, SURFACE_COLOR),
        Strip("/world/task/path", path, PATH_COLOR),
    ]


def estimate_obstacle(
    dist, t_s: float, p_world_tool: np.ndarray, geo: SurfaceGeometry, task, tool: ToolSpec
) -> BoxSet:
    """Estimated pose of a collision box or a block hand appearing at sim time ``t_s`` [s].

    The sim places the obstacle (``services/sim/disturbances.py``) but publishes only the event,
    not the pose; the recorder follows the sim's rule, simplified, with the tool position it last
    saw: the first point of the path from ``t_s + lead_s`` on that is clear of the sponge by the
    two footprints' circumscribed radii plus 1 cm.

    dist: the scenario's disturbance (``kind`` "collision" or "block", ``size_m``, ``lead_s``).
    task: the scenario's task section (pattern, size_m, period_s).
    """
    uv_tool = (geo.R_world_surface.T @ (np.asarray(p_world_tool) - geo.center_world))[:2]
    sponge_r = 0.5 * float(np.hypot(tool.sponge_size_m[0], tool.sponge_size_m[1]))
    w = dist.size_m
    own_r = 0.5 * float(np.hypot(w, w)) if dist.kind == "collision" else 0.5 * w
    clear = sponge_r + own_r + 0.01
    uv = None
    for k in range(400):
        t = t_s + dist.lead_s + 0.01 * k * task.period_s
        uv = pattern_uv(task.pattern, task.size_m, 2 * np.pi * t / task.period_s)
        if np.linalg.norm(uv - uv_tool) >= clear:
            break
    n = geo.normal_world(uv)
    x = geo.R_world_surface[:, :2] @ ((uv - uv_tool) if dist.kind == "block" else np.array([1, 0]))
    x = x - n * (x @ n)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(n, x), n])
    if dist.kind == "collision":
        half, offset = np.full(3, w / 2), np.array([0.0, 0.0, w / 2])
        color = COLLISION_COLOR
    else:
        # Palm and fingers of the sim's hand as one flat box: x from -w/2 to 1.1 w.
        half, offset = np.array([0.8 * w, 0.45 * w, 0.0125]), np.array([0.3 * w, 0.0, 0.0125])
        color = HAND_COLOR
    center = geo.point_world(uv) + R @ offset
    return BoxSet(center[None], half[None], matrix_to_quat_xyzw(R)[None], color)
