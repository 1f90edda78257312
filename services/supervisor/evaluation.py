"""Episode metrics of DESIGN.md ("Evaluation output"), computed from recorded streams.

Pure functions over arrays: they know nothing of Zenoh. Definitions:
- normal phases: from ``warmup_s`` (settling and the first approach) on, outside every
  disturbance window extended by ``after_disturbance_s`` (the recovery), and, where telemetry
  says so, in mode ``normal``.
- force_rmse_n: RMS of (measured − target) force along the target direction (telemetry).
- path_rmse_m: RMS distance of the tool point from the pattern's path, measured in the task
  plane (the normal direction belongs to the force task); nearest point of the closed path.
- peak_contact_force_n: largest |f| of the F/T wrench over the whole episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.pattern import pattern_uv


@dataclass(frozen=True)
class EvalConfig:
    """Windows of the evaluation.

    warmup_s: time from the episode start excluded from normal phases [s].
    after_disturbance_s: time after a disturbance's end still excluded [s].
    path_samples: points on the closed path for the nearest-point distance.
    """

    warmup_s: float = 2.0
    after_disturbance_s: float = 5.0
    path_samples: int = 2000


def normal_mask(
    t_s: np.ndarray,
    disturbances,
    config: EvalConfig = EvalConfig(),
    modes: np.ndarray | None = None,
) -> np.ndarray:
    """Boolean mask (N,) of the samples at times ``t_s`` (N,) that lie in normal phases."""
    t = np.asarray(t_s, dtype=float)
    mask = t >= config.warmup_s
    for d in disturbances:
        mask &= ~((t >= d.at_s) & (t < d.end_s + config.after_disturbance_s))
    if modes is not None:
        mask &= np.asarray(modes) == "normal"
    return mask


def rms(x: np.ndarray) -> float | None:
    """Root mean square, or None for no samples."""
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def path_distance_m(
    p_world: np.ndarray,
    task,
    anchor_world: np.ndarray,
    R_world_task: np.ndarray,
    samples: int = 2000,
) -> np.ndarray:
    """In-plane distance (N,) [m] of points ``p_world`` (N, 3) from the task's closed path."""
    phase = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    uv_path = pattern_uv(task.pattern, task.size_m, phase)  # (S, 2)
    rel = np.asarray(p_world, dtype=float) - anchor_world  # (N, 3)
    uv = rel @ R_world_task[:, :2]  # (N, 2): coordinates in the task plane
    out = np.empty(len(uv))
    for i in range(0, len(uv), 2048):  # chunks keep the (n, S, 2) temporary small
        d = uv[i : i + 2048, None, :] - uv_path[None, :, :]
        out[i : i + 2048] = np.sqrt((d * d).sum(axis=-1)).min(axis=1)
    return out


def percentiles(values: np.ndarray) -> dict[str, float | None]:
    """p50 / p99 / max of ``values``."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }
