"""The supervisor's typed config (TOML: ``comply supervisor --config FILE``).

Example::

    score_deadline_s = 0.5
    [detector]
    threshold = -0.0033
    score_every_ticks = 11
    reference_offset = -0.5
    horizon_s = 1.0
    [modes]
    hold_s = 0.5
    probe_s = 2.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.errors import ConfigError
from services.supervisor.abnormal import AbnormalConfig
from services.supervisor.modes import ModeConfig


@dataclass(frozen=True)
class SupervisorConfig:
    """Everything the supervisor decides with.

    detector: the abnormal score and its threshold.
    modes: timing of the mode machine.
    score_deadline_s: fail-safe when, after scores started, none came for this long (wall
        clock) [s]; also when the predictor's liveliness token vanishes.
    lockstep_score_deadline_s: the same in lockstep episodes [s]: there the robot bridge
        waits for every decision, so a slow predictor stalls the simulation instead of letting
        the robot run unsupervised, and a loaded machine must not trip the fail-safe.
    task_period_s: the task is re-published this often [s].
    mode_period_s: the mode in force is re-published this often [s] (the controller goes
        compliant on its own when modes stop: keep this well under its ``mode_timeout_s``).
    """

    detector: AbnormalConfig = field(default_factory=AbnormalConfig)
    modes: ModeConfig = field(default_factory=ModeConfig)
    score_deadline_s: float = 0.5
    lockstep_score_deadline_s: float = 30.0
    task_period_s: float = 1.0
    mode_period_s: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "score_deadline_s",
            "lockstep_score_deadline_s",
            "task_period_s",
            "mode_period_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 60):
                raise ConfigError(f"{name} = {v}: must be in (0, 60] s")
