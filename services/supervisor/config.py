"""The supervisor's typed config: the ``[supervisor]`` table of ``comply.toml``.

Example::

    [supervisor]
    score_deadline_s = 0.5
    [supervisor.detector]
    threshold = -0.0033
    score_every_ticks = 11
    [supervisor.modes]
    hold_s = 0.5
    probe_s = 2.0
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.config import check, setting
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
    score_deadline_s: float = setting(0.5, gt=0, le=60, unit="s")
    lockstep_score_deadline_s: float = setting(30.0, gt=0, le=60, unit="s")
    task_period_s: float = setting(1.0, gt=0, le=60, unit="s")
    mode_period_s: float = setting(0.5, gt=0, le=60, unit="s")

    def __post_init__(self) -> None:
        check(self)
