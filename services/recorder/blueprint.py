"""The default Rerun blueprint of a comply recording: the paper's Fig. 7 at a glance.

Left, top to bottom on one linked time axis: the force (measured, the models' predicted mean
with its 3σ band, the target), the scores (each model's and their sum by the sum rule), the
abnormal score with its threshold, the adaptation (stiffness scale with a marker at every mode
change), the gains (K_c and the force PID's kp), and the state tracks (controller mode,
supervisor mode, one lane per disturbance). Right: the 3-D scene (arm posed from q, sponge,
surface, planned and actual tool path, obstacles, contact force) over the event log, with tabs
for the joint signals and the task.

The panels themselves are data in ``panels.py``; ``comply plot`` draws the same ones.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from services.recorder.panels import EVENT_LOGS, PANELS, STATE_TRACKS, Panel


def _series_view(panel: Panel, axis: rrb.TimeAxis) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=panel.title,
        origin="/",
        contents=list(panel.contents),
        axis_x=axis,
        plot_legend=rrb.PlotLegend(visible=True),
    )


def blueprint() -> rrb.Blueprint:
    """The default blueprint (stored with every recording; "reset blueprint" restores it)."""
    axis = rrb.TimeAxis(link="LinkToGlobal")
    by_key = {p.key: p for p in PANELS}
    left = rrb.Vertical(
        _series_view(by_key["force"], axis),
        _series_view(by_key["scores"], axis),
        _series_view(by_key["abnormal"], axis),
        _series_view(by_key["adaptation"], axis),
        rrb.Horizontal(_series_view(by_key["stiffness"], axis), _series_view(by_key["gain"], axis)),
        rrb.StateTimelineView(
            name="Modes and disturbances", origin="/", contents=list(STATE_TRACKS), time_view=axis
        ),
        row_shares=[3, 2, 2, 2, 2, 3],
    )
    scene = rrb.Spatial3DView(name="Arm, sponge, surface, tool path", origin="/world")
    details = rrb.Tabs(
        scene,
        rrb.TimeSeriesView(name="Joint positions q [rad]", origin="/state/q", axis_x=axis),
        rrb.TimeSeriesView(
            name="Joint torques applied [N·m]", origin="/control/tau_applied", axis_x=axis
        ),
        rrb.TimeSeriesView(name="Controller compute [µs]", origin="/loop", axis_x=axis),
        rrb.TextDocumentView(name="Task", origin="/task"),
        active_tab=0,
    )
    right = rrb.Vertical(
        details,
        rrb.TextLogView(name="Events", origin="/", contents=list(EVENT_LOGS)),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
