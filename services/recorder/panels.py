"""The time-series panels of a comply recording, as data (no Rerun here).

The blueprint (``blueprint.py``) lays them out in the viewer; ``comply plot`` draws them with
matplotlib. Both import this module, so every ``comply`` command can load ``plot`` without
importing rerun.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Panel:
    """One time-series panel: its file stem, title, y label and entities (glob ``/**`` ok)."""

    key: str
    title: str
    y_label: str
    contents: tuple[str, ...]


PANELS: tuple[Panel, ...] = (
    Panel(
        "force",
        "Force: measured, predicted mean ± 3σ, target",
        "force [N]",
        (
            "/control/force/target",
            "/control/force/measured",
            "/predictor/force/measured",
            "/predictor/force/mean",
            "/predictor/force/upper_3sigma",
            "/predictor/force/lower_3sigma",
            "/episode/marker",
        ),
    ),
    Panel(
        "scores",
        "Scores: per model and sum rule",
        "log-likelihood [log N⁻³]",
        ("/predictor/score/**",),
    ),
    Panel(
        "abnormal",
        "Abnormal score and threshold",
        "abnormal score",
        ("/supervisor/abnormal_score", "/supervisor/threshold"),
    ),
    Panel(
        "adaptation",
        "Adaptation: stiffness scale, mode changes",
        "scale [-]",
        ("/control/stiffness_scale", "/control/mode_marker"),
    ),
    Panel("stiffness", "Stiffness K_c", "K_c [N/m]", ("/control/k_trans",)),
    Panel("gain", "Force PID gain kp", "kp [m/s/N]", ("/control/kp_force",)),
)
"""The time-series panels of the blueprint and of ``comply plot``, top to bottom."""

STATE_TRACKS: tuple[str, ...] = ("/control/mode", "/supervisor/mode", "/episode/disturbance/**")
"""Entities of the state-track panel (modes and disturbances)."""

EVENT_LOGS: tuple[str, ...] = ("/episode/events", "/control/mode_log", "/supervisor/log")
"""Entities of the event log."""
