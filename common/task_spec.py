"""The wiping task as a controller uses it, from a ``Task`` message: shared by the controller
and the evaluation, which measures the path in the same task frame."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class TaskSpec:
    """The wiping task as the controller uses it (from a ``Task`` message).

    anchor_world: (3,) pattern centre on the surface [m]; R_world_task: (3, 3) tangent plane
    axes x, y and outward normal z.
    """

    pattern: str
    size_m: float
    period_s: float
    force_n: float
    force_amplitude_n: float
    settle_s: float
    anchor_world: np.ndarray
    R_world_task: np.ndarray

    def target_force_n(self, phase: float) -> float:
        """F_d at pattern phase ``phase`` [loops]: force_n − amplitude·sin(2π·phase)."""
        return self.force_n - self.force_amplitude_n * math.sin(_TWO_PI * phase)


def task_spec_from_message(msg) -> TaskSpec:
    """The controller's view of a ``Task`` message."""
    quat = np.asarray(msg.quat_world_task, dtype=float)
    R = pin.Quaternion(quat[0], quat[1], quat[2], quat[3]).normalized().toRotationMatrix()
    return TaskSpec(
        pattern=msg.pattern,
        size_m=msg.size_m,
        period_s=msg.period_s,
        force_n=msg.force_n,
        force_amplitude_n=msg.force_amplitude_n,
        settle_s=msg.settle_s,
        anchor_world=np.asarray(msg.anchor_world, dtype=float).copy(),
        R_world_task=R,
    )
