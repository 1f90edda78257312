"""Synthetic telemetry and states for benches and tests that feed the predictor or the recorder
without a sim or a controller."""

from __future__ import annotations

import numpy as np

from common.messages import State, Telemetry
from common.robot import Q_READY


def synthetic_telemetry(
    tick: int,
    v_tool: np.ndarray,
    wrench_tool: np.ndarray,
    t_wall: float = 0.0,
    dt_s: float = 0.001,
) -> Telemetry:
    """A ``Telemetry`` message of control tick ``tick`` carrying the given tool twist and wrench.

    v_tool: tool-frame twist (6,) [m/s, rad/s]; wrench_tool: tool-frame wrench (6,) [N, N·m]:
    the two fields the predictor reads. ``seq = tick``, ``t_sim = tick · dt_s`` [s],
    ``f_measured_n = −wrench_tool[2]`` [N]; the rest is a controller in normal mode holding
    10 N with zero pose error and zero torques. ``t_wall`` [s] is the publisher's wall clock
    (0 when nothing reads it).
    """
    z3, z7 = np.zeros(3), np.zeros(7)
    return Telemetry(
        seq=tick,
        t_sim=tick * dt_s,
        t_wall=t_wall,
        tick=tick,
        mode="normal",
        phase=0.0,
        f_target_n=10.0,
        f_measured_n=-float(wrench_tool[2]),
        n_target_world=np.array([0.0, 0.0, 1.0]),
        v_tool=np.asarray(v_tool, dtype=float),
        wrench_tool=np.asarray(wrench_tool, dtype=float),
        p_ref_world=z3,
        p_path_world=z3,
        pose_error=np.zeros(6),
        stiffness_scale=1.0,
        k_trans_n_per_m=1000.0,
        kp_force=0.03,
        friction_mu=0.5,
        tau_computed=z7,
        tau_applied=z7,
        compute_us=1.0,
        q=Q_READY.copy(),
        dq=z7,
        tau_measured=z7,
    )


def synthetic_state(tick: int, t_wall: float = 0.0, dt_s: float = 0.001) -> State:
    """A ``State`` of control tick ``tick``: the arm at ``Q_READY``, at rest, pressing 10 N.

    ``seq = tick``, ``t_sim = tick · dt_s`` [s]; the tool point moves slowly along x (1 cm/s),
    so the recorder's 3-D path grows. ``t_wall`` [s]: the publisher's wall clock.
    """
    z7 = np.zeros(7)
    return State(
        seq=tick,
        t_sim=tick * dt_s,
        t_wall=t_wall,
        tick=tick,
        q=Q_READY,
        dq=z7,
        tau_measured=z7,
        p_world_tool=np.array([0.4 + 0.01 * tick * dt_s, 0.0, 0.2]),
        quat_world_tool=np.array([0.0, 1.0, 0.0, 0.0]),
        v_world_tool=np.zeros(6),
        wrench_tool=np.array([0.0, 0.0, -10.0, 0.0, 0.0, 0.0]),
        contact=True,
        held=False,
    )
