"""Reading a recording back: every time series, state track and text log of an .rrd file.

Uses rerun-sdk 0.41's chunk reader (``rerun.chunk.RrdReader``), so ``comply plot`` and the tests
read exactly what the viewer shows, with no parallel file. Rows are returned sorted by tick.
``path`` is an .rrd file or a segment folder (``recording.segments/``, what a killed recorder
leaves: all its segments are read, as the viewer opens them together).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

from services.recorder.layout import segment_files

SCALARS = "Scalars:scalars"
STATE = "StateChange:state"
TEXT = "TextLog:text"
_COMPONENTS = (SCALARS, STATE, TEXT)
_SUFFIX = {STATE: "state", TEXT: "text"}


@dataclass(frozen=True)
class Track:
    """One entity's temporal rows of one component.

    t_s: sim time of each row (n,) [s]; tick: (n,).
    values: (n,) or (n, k) floats for scalars; a tuple of n strings for states and texts.
    """

    entity: str
    component: str
    t_s: np.ndarray
    tick: np.ndarray
    values: np.ndarray | tuple[str, ...]

    def __len__(self) -> int:
        return int(self.tick.shape[0])


def recording_files(path: str | Path) -> list[Path]:
    """The .rrd files of a recording: ``path`` itself, or the segments of a segment folder."""
    p = Path(path)
    if p.is_dir():
        files = segment_files(p)
        if not files:
            raise FileNotFoundError(f"{p}: no .rrd segment in this folder")
        return files
    return [p]


def _chunks(path: str | Path):
    for f in recording_files(path):
        yield from RrdReader(str(f)).stream()


def _column_values(col, component: str):
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if component == SCALARS:
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(float)
        lengths = np.diff(col.offsets.to_numpy())
        if lengths.size and np.all(lengths == lengths[0]) and lengths[0] != 1:
            return flat.reshape(len(col), int(lengths[0]))
        if np.all(lengths == 1):
            return flat
        raise ValueError("scalar rows of varying length")
    return tuple(v[0] if v else "" for v in col.to_pylist())


def read_tracks(path: str | Path) -> dict[str, Track]:
    """Every (entity, component) of scalars / state changes / text logs in ``path``.

    Keyed ``"<entity>"`` for scalars and ``"<entity>#state"`` / ``"<entity>#text"`` for the
    others (an entity can hold both, e.g. a marker series and its text).
    """
    parts: dict[tuple[str, str], list] = {}
    for chunk in _chunks(path):
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if "tick" not in names or "sim_time" not in names:
            continue
        tick = rb.column("tick").to_numpy(zero_copy_only=False).astype(np.int64)
        t_ns = rb.column("sim_time").cast("int64").to_numpy(zero_copy_only=False)
        for component in _COMPONENTS:
            if component in names:
                values = _column_values(rb.column(component), component)
                parts.setdefault((chunk.entity_path, component), []).append((t_ns, tick, values))
    tracks: dict[str, Track] = {}
    for (entity, component), rows in parts.items():
        t_ns = np.concatenate([r[0] for r in rows])
        tick = np.concatenate([r[1] for r in rows])
        order = np.lexsort((t_ns, tick))
        if component == SCALARS:
            values = np.concatenate([r[2] for r in rows])[order]
        else:
            flat = [v for r in rows for v in r[2]]
            values = tuple(flat[i] for i in order)
        key = entity if component == SCALARS else f"{entity}#{_SUFFIX[component]}"
        tracks[key] = Track(entity, component, t_ns[order] / 1e9, tick[order], values)
    return tracks


def row_counts(path: str | Path) -> dict[str, int]:
    """Temporal rows per entity, whatever their components (transforms, points, ...)."""
    counts: dict[str, int] = {}
    for chunk in _chunks(path):
        if not chunk.is_static and "tick" in chunk.timeline_names:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def recording_ids(path: str | Path) -> list[tuple[str, str]]:
    """(application id, recording id) of every recording store in the file (or segments)."""
    ids = [
        (s.application_id, s.recording_id)
        for f in recording_files(path)
        for s in RrdReader(str(f)).recordings()
    ]
    return list(dict.fromkeys(ids))


def has_blueprint(path: str | Path) -> bool:
    """The file (or a segment) carries a blueprint store (the recorder's default layout)."""
    return any(RrdReader(str(f)).blueprints() for f in recording_files(path))
