"""``comply plot RUN``: the blueprint's panels as PNG figures, read back from the .rrd file.

Writes ``runs/RUN/plots/<panel>.png`` for every panel of
:data:`~services.recorder.panels.PANELS` that has data, ``modes.png`` (the state tracks) and
``overview.png`` (all of them stacked on one time axis, the paper's Fig. 7 layout, disturbances
shaded). The data come from the recording itself
(:func:`~services.recorder.readback.read_tracks`), so a figure shows what the viewer shows.
"""

from __future__ import annotations

import argparse
import fnmatch
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from common.errors import ComplyError
from services.recorder.batches import SeriesStyle
from services.recorder.mapping import MODE_COLORS, styles
from services.recorder.panels import PANELS, STATE_TRACKS, Panel
from services.recorder.readback import Track, read_tracks
from services.recorder.recording_id import resolve_recording

_STYLES = {s.entity: s for s in styles() if isinstance(s, SeriesStyle)}
"""The recorder's names and colours of the series (what the viewer shows), by entity."""


def _matches(entity: str, pattern: str) -> bool:
    if pattern.endswith("/**"):
        return entity.startswith(pattern[:-2])
    return fnmatch.fnmatchcase(entity, pattern)


def panel_tracks(panel: Panel, tracks: dict[str, Track]) -> list[Track]:
    """The scalar tracks of a panel, in the panel's order."""
    out = []
    for pattern in panel.contents:
        out += [
            t
            for key, t in sorted(tracks.items())
            if "#" not in key and _matches(t.entity, pattern) and t not in out
        ]
    return out


def _label(t: Track) -> str:
    style = _STYLES.get(t.entity)
    if style is not None and len(style.names) == 1:
        return style.names[0]
    return t.entity.rsplit("/", 1)[-1]


def _rgb(color) -> tuple[float, float, float]:
    return tuple(c / 255 for c in color)


def _color(t: Track):
    """The series' colour in the recording, or None (matplotlib's next one)."""
    style = _STYLES.get(t.entity)
    return _rgb(style.colors[0]) if style is not None and style.colors else None


def _draw_panel(ax, panel: Panel, tracks: dict[str, Track]) -> bool:
    series = panel_tracks(panel, tracks)
    band = {t.entity.rsplit("/", 1)[-1]: t for t in series if "3sigma" in t.entity}
    if {"upper_3sigma", "lower_3sigma"} <= band.keys():
        up, lo = band["upper_3sigma"], band["lower_3sigma"]
        ax.fill_between(up.t_s, lo.values, up.values, color=_color(up), alpha=0.5, lw=0,
                        label="predicted ± 3σ")  # fmt: skip
    for t in series:
        if "3sigma" in t.entity:
            continue
        values = np.asarray(t.values, dtype=float)
        style = _STYLES.get(t.entity)
        if style is not None and style.points:
            ax.plot(t.t_s, values, "D", ms=5, color=_color(t), label=_label(t))
            continue
        ax.plot(t.t_s, values, lw=1.0, color=_color(t), label=_label(t))
    ax.set_title(panel.title, fontsize=10, loc="left")
    ax.set_ylabel(panel.y_label, fontsize=9)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=7, loc="upper right", ncols=2)
    return bool(series)


def _spans(track: Track, t_end: float) -> list[tuple[float, float, str]]:
    """(start, end, state) of each state of a state track; "" states are gaps."""
    out = []
    starts = [*track.t_s.tolist(), t_end]
    for i, state in enumerate(track.values):
        if state:
            out.append((float(starts[i]), float(starts[i + 1]), state))
    return out


def _draw_states(ax, tracks: dict[str, Track], t_end: float) -> bool:
    lanes = [
        t
        for key, t in sorted(tracks.items())
        if key.endswith("#state") and any(_matches(t.entity, p) for p in STATE_TRACKS)
    ]
    for row, lane in enumerate(lanes):
        for t0, t1, state in _spans(lane, t_end):
            mode = state if state in MODE_COLORS else None
            color = _rgb(MODE_COLORS[mode]) if mode else (0.55, 0.55, 0.55)
            ax.barh(row, t1 - t0, left=t0, height=0.8, color=color, edgecolor="white", lw=0.5)
            if t1 - t0 > 0.04 * t_end:  # no label on a sliver (it would overlap the next)
                ax.text(t0, row, f" {state}", va="center", fontsize=7)
    ax.set_yticks(range(len(lanes)), [lane.entity for lane in lanes], fontsize=7)
    ax.set_title("Modes and disturbances", fontsize=10, loc="left")
    ax.set_xlabel("sim time [s]")
    return bool(lanes)


def plot_run(rrd: Path, out_dir: Path | None = None) -> list[Path]:
    """Write the PNG figures of one recording; returns their paths."""
    tracks = read_tracks(rrd)
    out_dir = out_dir or rrd.parent / "plots"
    out_dir.mkdir(parents=True, exist_ok=True)
    t_end = max((float(t.t_s[-1]) for t in tracks.values() if len(t)), default=0.0)
    written = []
    for panel in PANELS:
        fig = Figure(figsize=(10, 3))
        ax = fig.subplots()
        if _draw_panel(ax, panel, tracks):
            ax.set_xlabel("sim time [s]")
            fig.tight_layout()
            written.append(out_dir / f"{panel.key}.png")
            fig.savefig(written[-1], dpi=120)
    fig = Figure(figsize=(10, 2.2))
    ax = fig.subplots()
    if _draw_states(ax, tracks, t_end):
        fig.tight_layout()
        written.append(out_dir / "modes.png")
        fig.savefig(written[-1], dpi=120)

    shown = [p for p in PANELS if panel_tracks(p, tracks)]
    heights = [3 if p.key == "force" else 2 for p in shown] + [1.5]
    fig = Figure(figsize=(11, sum(heights) * 1.1))
    axes = fig.subplots(len(shown) + 1, 1, sharex=True, gridspec_kw={"height_ratios": heights})
    disturbances = [
        span
        for key, t in tracks.items()
        if key.startswith("/episode/disturbance/") and key.endswith("#state")
        for span in _spans(t, t_end)
    ]
    for ax, panel in zip(axes, shown, strict=False):
        _draw_panel(ax, panel, tracks)
        for t0, t1, _ in disturbances:
            ax.axvspan(t0, t1, color="0.5", alpha=0.12, lw=0)
    _draw_states(axes[-1], tracks, t_end)
    fig.suptitle(f"{rrd.parent.name}: {rrd.name}", fontsize=11)
    fig.tight_layout()
    written.append(out_dir / "overview.png")
    fig.savefig(written[-1], dpi=120)
    return written


COMPARE_PANELS = ("abnormal", "adaptation")
"""What ``comply plot A B --compare`` stacks per run (the paper's Fig. 5: does it resume?)."""


def plot_compare(rrds: list[Path], labels: list[str], out: Path) -> Path:
    """One figure of several runs on one time axis: per run, the abnormal score, the
    stiffness scale and the mode lanes (disturbances shaded); returns ``out``."""
    panels = [p for p in PANELS if p.key in COMPARE_PANELS]
    rows = len(panels) + 1
    fig = Figure(figsize=(11, 1.9 * rows * len(rrds)))
    axes = fig.subplots(rows * len(rrds), 1, sharex=True, squeeze=False)
    for k, (rrd, label) in enumerate(zip(rrds, labels, strict=True)):
        tracks = read_tracks(rrd)
        t_end = max((float(t.t_s[-1]) for t in tracks.values() if len(t)), default=0.0)
        shaded = [
            span
            for key, t in tracks.items()
            if key.startswith("/episode/disturbance/") and key.endswith("#state")
            for span in _spans(t, t_end)
        ]
        for j, panel in enumerate(panels):
            ax = axes[k * rows + j, 0]
            _draw_panel(ax, panel, tracks)
            ax.set_title(f"{label} — {panel.title}", fontsize=10, loc="left")
            for t0, t1, _ in shaded:
                ax.axvspan(t0, t1, color="0.5", alpha=0.12, lw=0)
        ax = axes[k * rows + rows - 1, 0]
        _draw_states(ax, tracks, t_end)
        ax.set_title(f"{label} — modes and disturbances", fontsize=10, loc="left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply plot``."""
    parser.add_argument(
        "run", nargs="+", help="run name (runs/RUN/recording.rrd), run folder or .rrd file"
    )
    parser.add_argument("--runs", default="runs", help="runs folder (default runs)")
    parser.add_argument("--out", default=None, help="figure folder (default: RUN/plots)")
    parser.add_argument(
        "--compare",
        default=None,
        metavar="PNG",
        help="one figure of every RUN stacked (abnormal score, stiffness scale, modes)",
    )
    parser.add_argument("--labels", default=None, help="comma-separated labels for --compare")


def main(args: argparse.Namespace) -> int:
    """``comply plot``."""
    try:
        rrds = [resolve_recording(r, args.runs) for r in args.run]
        if args.compare:
            labels = args.labels.split(",") if args.labels else [r.parent.name for r in rrds]
            if len(labels) != len(rrds):
                raise ComplyError(f"--labels: {len(labels)} labels for {len(rrds)} runs")
            paths = [plot_compare(rrds, labels, Path(args.compare))]
        else:
            if len(rrds) != 1:
                raise ComplyError("give one RUN, or several with --compare PNG")
            paths = plot_run(rrds[0], Path(args.out) if args.out else None)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0
