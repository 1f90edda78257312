"""Scheduled disturbances of a scenario, applied to the simulated world.

Each disturbance is active on [at_s, at_s + duration_s). Obstacles (collision, block) are mocap
bodies parked below the scene that are moved onto the wiping path when they start — ahead of the
tool, where the pattern will be ``lead_s`` later, and never into the sponge itself. A drag is an
external force on the tool body with a smooth rise and fall: prescribed, or a hand's spring
pull towards a grip that walks away (``Drag.force_at``). Losing contact drops the surface at
once and raises it back smoothly before the window ends; a friction change sets the surface
geoms' sliding friction.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.pattern import pattern_uv
from services.sim.world import PARK_POS, World

# Clearance between an obstacle and the sponge footprint when the obstacle appears [m].
APPEAR_CLEARANCE_M = 0.01
# A dropped surface rises back over the last this-many seconds of its window (at most half of
# it), starting and stopping smoothly: jumping back in one tick would pass it through a tool that
# followed it down, stopping abruptly would throw the tool off.
SURFACE_RETURN_S = 0.5


@dataclass
class DragRecord:
    """One drag as it acted: where it grabbed the tool point [m] (3,), and per tick the size of
    its force [N] and the tool's distance from the grip [m]."""

    grip: np.ndarray
    force_sum_n: float = 0.0
    ticks: int = 0
    peak_force_n: float = 0.0
    max_distance_m: float = 0.0

    def add(self, force_n: float, distance_m: float) -> None:
        self.force_sum_n += force_n
        self.ticks += 1
        self.peak_force_n = max(self.peak_force_n, force_n)
        self.max_distance_m = max(self.max_distance_m, distance_m)


def min_clearance_m(world: World, dist, direction: np.ndarray) -> float:
    """Least distance [m] from the tool point to an appearing obstacle's origin along ``direction``.

    direction: unit vector (2,) in the surface frame's x-y plane, from the tool to the obstacle.
    The sponge (axes along the surface frame's) reaches a|u_x| + b|u_y| towards it; a collision
    box (axes along the surface frame's too) reaches s/2·(|u_x| + |u_y|) back towards the tool;
    a hand, turned so that its fingers point along ``direction``, reaches back only by half its
    palm. Plus APPEAR_CLEARANCE_M: farther apart along that line, the two do not overlap.
    """
    u = np.abs(np.asarray(direction, dtype=float))
    a, b = 0.5 * world.tool.sponge_size_m[0], 0.5 * world.tool.sponge_size_m[1]
    reach = 0.5 * dist.size_m * (u[0] + u[1]) if dist.kind == "collision" else 0.5 * dist.size_m
    return a * u[0] + b * u[1] + reach + APPEAR_CLEARANCE_M


class DisturbanceSchedule:
    """Starts, drives and ends the disturbances of one scenario, tick by tick.

    ``step(t_s)`` is called before each physics step; it returns the list of (event, index)
    transitions that happened at this tick: ``("disturbance_start", i)``,
    ``("disturbance_onset", i)`` or ``("disturbance_end", i)``. The onset is when the
    disturbance first acts on the robot: the first contact of an obstacle with the robot (it
    appears ahead of the tool, clear of it), and the start itself for the other kinds. Detection
    latencies are measured from the onset.
    """

    def __init__(self, world: World, scenario) -> None:
        self.world = world
        self.scenario = scenario
        self.active = [False] * len(scenario.disturbances)
        self.onset = [False] * len(scenario.disturbances)
        m = world.model
        self._obstacle_body = {
            i: m.body(f"obstacle_{i}").id
            for i, d in enumerate(scenario.disturbances)
            if d.kind in ("collision", "block")
        }
        self._surface_home = world.data.mocap_pos[world.surface_mocap].copy()
        self._drags: dict[int, DragRecord] = {}  # drag index → its grip and figures
        self._friction_home = world.model.geom_friction[list(world.surface_geoms), 0].copy()
        self.moved = False

    def step(self, t_s: float) -> list[tuple[str, int]]:
        """Apply the disturbances at sim time ``t_s`` [s]; returns the transitions. Sets
        :attr:`moved` if it changed what MuJoCo's position stage reads (a mocap body, a
        geom's friction); a force on the tool is read only by the acceleration stage."""
        self.moved = False
        events = []
        for i, dist in enumerate(self.scenario.disturbances):
            now = dist.active(t_s)
            if now and not self.active[i]:
                self._start(i, dist, t_s)
                events.append(("disturbance_start", i))
                self.onset[i] = False
                if i not in self._obstacle_body:
                    self.onset[i] = True
                    events.append(("disturbance_onset", i))
            elif now and not self.onset[i] and self._touches_robot(i):
                self.onset[i] = True
                events.append(("disturbance_onset", i))
            elif not now and self.active[i]:
                self._end(i, dist)
                events.append(("disturbance_end", i))
            self.active[i] = now
            if now and dist.kind == "drag":
                self._drag(i, dist, t_s)
            if now and dist.kind == "lose_contact":
                self._lower_surface(dist, t_s)
        return events

    def _touches_robot(self, i: int) -> bool:
        """Obstacle i is in contact with anything but the surface (the arm or the sponge)."""
        d, m = self.world.data, self.world.model
        body = self._obstacle_body[i]
        if not d.ncon:
            return False
        g = d.contact.geom[: d.ncon]  # (ncon, 2)
        b = m.geom_bodyid[g]  # (ncon, 2)
        return bool(np.any(b == body))

    # -- per kind ------------------------------------------------------------------------------

    def _start(self, i: int, dist, t_s: float) -> None:
        w = self.world
        self.moved = True
        if dist.kind in ("collision", "block"):
            pos, quat = self._placement(dist, t_s)
            mocap = w.obstacle_mocap[f"obstacle_{i}"]
            w.data.mocap_pos[mocap] = pos
            w.data.mocap_quat[mocap] = quat
        elif dist.kind == "friction":
            w.model.geom_friction[list(w.surface_geoms), 0] = dist.friction

    def _end(self, i: int, dist) -> None:
        w = self.world
        self.moved = True
        if dist.kind in ("collision", "block"):
            w.data.mocap_pos[w.obstacle_mocap[f"obstacle_{i}"]] = PARK_POS
        elif dist.kind == "lose_contact":
            w.data.mocap_pos[w.surface_mocap] = self._surface_home
        elif dist.kind == "friction":
            w.model.geom_friction[list(w.surface_geoms), 0] = self._friction_home
        elif dist.kind == "drag":
            w.data.xfrc_applied[self._drag_body(dist), :] = 0.0

    def _lower_surface(self, dist, t_s: float) -> None:
        """Surface drop_m below home along its normal, rising back smoothly at the window's end."""
        w = self.world
        self.moved = True
        rise_s = min(SURFACE_RETURN_S, 0.5 * dist.duration_s)
        x = min(1.0, (dist.end_s - t_s) / rise_s)  # 1 while down, → 0 at end_s
        depth = dist.drop_m * x * x * (3.0 - 2.0 * x)
        n = w.geometry.R_world_surface[:, 2]
        w.data.mocap_pos[w.surface_mocap] = self._surface_home - depth * n

    def _drag_body(self, dist) -> int:
        """The body a drag pulls: the tool, or the arm link it names."""
        if dist.body == "tool":
            return self.world.tool_body
        return self.world.model.body(f"panda_{dist.body}").id

    def _drag(self, i: int, dist, t_s: float) -> None:
        """Force on the tool body or a link (``Drag.force_at``, from the motion of the tool
        point or of the link's centre of mass); its size and the point's distance from the
        grip are kept for the episode summary (:meth:`drags`)."""
        w = self.world
        body = self._drag_body(dist)
        if body == w.tool_body:
            p = w.data.site_xpos[w.tool_site].copy()
        else:
            p = w.data.xipos[body].copy()
        rec = self._drags.setdefault(i, DragRecord(p))
        force = dist.force_at(t_s, rec.grip, p)
        w.data.xfrc_applied[body, :3] = force
        w.data.xfrc_applied[body, 3:] = 0.0
        rec.add(float(np.linalg.norm(force)), float(np.linalg.norm(p - rec.grip)))

    def drags(self) -> list[dict]:
        """Per drag that acted: the force it applied [N] (mean, peak over its window) and how
        far the tool went from where it was grabbed [m] (the interaction while dragged)."""
        return [
            {
                "index": i,
                "mean_force_n": round(r.force_sum_n / r.ticks, 4),
                "peak_force_n": round(r.peak_force_n, 4),
                "max_displacement_m": round(r.max_distance_m, 5),
            }
            for i, r in sorted(self._drags.items())
        ]

    def _placement(self, dist, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """World pose of an appearing obstacle: on the path ahead of the tool, clear of it."""
        w = self.world
        task = self.scenario.task
        geo = w.geometry
        tool_pos = w.data.site_xpos[w.tool_site].copy()
        uv_tool = (geo.R_world_surface.T @ (tool_pos - np.asarray(geo.center_world)))[:2]
        # Walk along the path from t + lead_s until the obstacle no longer overlaps the sponge.
        far_uv, far_margin = None, -np.inf
        for k in range(400):
            t = t_s + dist.lead_s + 0.01 * k * task.period_s
            uv = pattern_uv(task.pattern, task.size_m, 2 * np.pi * t / task.period_s)
            rel = uv - uv_tool
            d = float(np.linalg.norm(rel))
            margin = d - min_clearance_m(w, dist, rel / max(d, 1e-9))
            if margin >= 0.0:
                break
            if margin > far_margin:
                far_uv, far_margin = uv, margin
        else:
            # No path point is clear (the obstacle is about as large as the pattern): push it
            # out from the tool through the best path point until it is.
            away = far_uv - uv_tool
            u = away / max(float(np.linalg.norm(away)), 1e-9)
            uv = uv_tool + u * min_clearance_m(w, dist, u)
        p = geo.point_world(uv)
        n = geo.normal_world(uv)
        # Orientation: z along the surface normal; x along the surface frame's x for a box, for
        # a hand along the line from the tool (fingers pointing away from it).
        rel = uv - uv_tool
        x = geo.R_world_surface[:, :2] @ (rel if dist.kind == "block" else np.array([1.0, 0.0]))
        x = x - n * (x @ n)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(n, x), n])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.flatten())
        return p, quat
