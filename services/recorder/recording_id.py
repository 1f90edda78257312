"""Recording ids and run folders: the same episode gets the same id in every process.

A Rerun recording is identified by (application id, recording id). Every comply process that
logs one episode — this recorder, a recorder on another machine, a camera logger — derives the
recording id from the episode's ``EpisodeEvent`` "start" (scenario name and the start's wall
time, which every subscriber receives identically), so their .rrd files merge into one
recording (``rerun rrd merge``, or opening them together in the viewer).
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path

from common.errors import ConfigError
from services.recorder.layout import SEGMENTS, segment_files

APPLICATION_ID = "comply"
"""Rerun application id of every comply recording (one viewer groups them)."""

_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def safe_name(name: str) -> str:
    """``name`` with every character but letters, digits, ``_ . -`` replaced by ``_``."""
    out = _UNSAFE.sub("_", name).strip(".")
    return out or "_"


def wall_stamp(t_wall_s: float) -> str:
    """UTC time of a Unix time [s] to the millisecond, e.g. ``20261212T154419.123Z``."""
    t = datetime.fromtimestamp(t_wall_s, tz=UTC)
    return t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond // 1000:03d}Z"


def recording_id(scenario: str, start_wall_s: float) -> str:
    """The recording id of an episode: ``<scenario>-<UTC start time>``.

    scenario: ``EpisodeEvent.scenario`` of the start event.
    start_wall_s: ``EpisodeEvent.t_wall`` of the start event (Unix time [s]).
    """
    return f"{safe_name(scenario)}-{wall_stamp(start_wall_s)}"


def run_dir(out_dir: str | Path, name: str) -> Path:
    """The folder of one run: ``<out_dir>/<name>`` (name made safe for a path)."""
    return Path(out_dir) / safe_name(name)


def resolve_recording(run: str, runs_dir: str | Path = "runs") -> Path:
    """The .rrd file meant by ``run``: a file path, a run folder, or a run name under runs/.

    Without a ``recording.rrd`` (a killed recorder's run, not yet ``comply recover``-ed) its
    segment folder ``recording.segments``, which the readers and the viewer take as well.
    Raises ConfigError naming what was looked for when there is none.
    """
    p = Path(run)
    candidates = [p, p / "recording.rrd", Path(runs_dir) / run / "recording.rrd"]
    for c in candidates:
        if c.is_file():
            return c
    folders = [p, p / SEGMENTS, Path(runs_dir) / run / SEGMENTS]
    for c in folders:
        if c.name.endswith(".segments") and segment_files(c):
            return c
    tried = ", ".join(str(c) for c in candidates)
    raise ConfigError(f"no recording for {run!r}: none of {tried} exists")
