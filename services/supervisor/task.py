"""The wiping task of a scenario, as the supervisor sends it to the controller."""

from __future__ import annotations

import time

import mujoco
import numpy as np

from common.messages import Task
from common.surface import SurfaceGeometry

SETTLE_S = 1.0  # pressing time before the motion starts [s]


def task_message(scenario, seq: int, t_sim: float = 0.0, settle_s: float = SETTLE_S) -> Task:
    """The ``Task`` message of ``scenario``: its pattern centred on the surface's centre."""
    geo = SurfaceGeometry.from_scenario(scenario.surface)
    task = scenario.task
    anchor, R = geo.task_frame(np.zeros(2))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.flatten())
    return Task(
        seq=seq,
        t_sim=t_sim,
        t_wall=time.time(),
        episode=scenario.name,
        pattern=task.pattern,
        size_m=task.size_m,
        period_s=task.period_s,
        force_n=task.force_n,
        force_amplitude_n=task.force_amplitude_n,
        settle_s=settle_s,
        anchor_world=anchor,
        quat_world_task=quat,
    )
