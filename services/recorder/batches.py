"""What the recorder logs, before it is Rerun: columns of rows on the two timelines, and statics.

The mapping (``mapping.py``) turns decoded messages into these plain numpy records; the sink
(``sink.py``) is the only code that turns them into Rerun calls. Every temporal batch has
``t_s`` (sim time [s], shape (n,)) and ``tick`` (control tick, shape (n,)): its rows on the
``sim_time`` and ``tick`` timelines. Entity paths start with ``/``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Rows:
    """Base of the temporal batches: one row per entry of ``t_s`` / ``tick``."""

    entity: str
    t_s: np.ndarray  # (n,) sim time [s]
    tick: np.ndarray  # (n,) control tick

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class Scalars(Rows):
    """A time series: one value per row (n,), or k instances per row (n, k)."""

    values: np.ndarray


@dataclass(frozen=True)
class Texts(Rows):
    """Text log lines, one per row, all of one level (``INFO``, ``WARN``, ...)."""

    texts: tuple[str, ...]
    level: str = "INFO"


@dataclass(frozen=True)
class States(Rows):
    """A state track: the state entered at each row; ``""`` ends the state (a gap)."""

    states: tuple[str, ...]


@dataclass(frozen=True)
class Poses(Rows):
    """Rigid transforms of an entity relative to its parent, one per row.

    translation: (n, 3) [m]; quat_xyzw: (n, 4) unit quaternions (x, y, z, w), Rerun's order.
    """

    translation: np.ndarray
    quat_xyzw: np.ndarray


@dataclass(frozen=True)
class Points(Rows):
    """One 3-D point per row, (n, 3) [m]."""

    points: np.ndarray
    color: RGB = (255, 255, 255)
    radius_m: float = 0.004


@dataclass(frozen=True)
class Arrows(Rows):
    """One 3-D arrow per row: origins (n, 3) [m], vectors (n, 3) [m]."""

    origins: np.ndarray
    vectors: np.ndarray
    color: RGB = (255, 255, 255)


@dataclass(frozen=True)
class Strips(Rows):
    """One line strip per row, each (k_i, 3) [m] (e.g. the tool's path so far)."""

    strips: tuple[np.ndarray, ...]
    color: RGB = (255, 255, 255)
    radius_m: float = 0.002


@dataclass(frozen=True)
class BoxSet:
    """Oriented boxes: centers (k, 3) [m], half_sizes (k, 3) [m], quat_xyzw (k, 4)."""

    centers: np.ndarray
    half_sizes: np.ndarray
    quat_xyzw: np.ndarray
    color: RGB = (255, 255, 255)


@dataclass(frozen=True)
class Boxes(Rows):
    """Boxes that appear and vanish: per row a :class:`BoxSet`, or None to clear the entity."""

    boxes: tuple[BoxSet | None, ...]


# --------------------------------------------------------------------------- statics


@dataclass(frozen=True)
class SeriesStyle:
    """Names and colours of a time series' instances; ``points`` draws markers, not lines."""

    entity: str
    names: tuple[str, ...]
    colors: tuple[RGB, ...] | None = None
    points: bool = False
    width: float = 1.5


@dataclass(frozen=True)
class StateStyle:
    """Colours of the values of a state track."""

    entity: str
    values: tuple[str, ...]
    colors: tuple[RGB, ...]


@dataclass(frozen=True)
class MeshFile:
    """A mesh file (STL, OBJ, glTF) drawn at the entity's frame."""

    entity: str
    path: str
    color: RGB


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: vertices (v, 3) [m], triangles (t, 3) vertex indices."""

    entity: str
    vertices: np.ndarray
    triangles: np.ndarray
    color: RGB


@dataclass(frozen=True)
class StaticBoxes:
    """Boxes fixed in the entity's frame."""

    entity: str
    boxes: BoxSet


@dataclass(frozen=True)
class Cylinders:
    """Cylinders along the entity frame's z: centers (k, 3), lengths (k,), radii (k,) [m]."""

    entity: str
    centers: np.ndarray
    lengths: np.ndarray
    radii: np.ndarray
    color: RGB


@dataclass(frozen=True)
class Strip:
    """A fixed line strip (k, 3) [m], e.g. the planned wiping path."""

    entity: str
    points: np.ndarray
    color: RGB
    radius_m: float = 0.0015


@dataclass(frozen=True)
class Document:
    """A markdown text document."""

    entity: str
    markdown: str


Static = SeriesStyle | StateStyle | MeshFile | Mesh | StaticBoxes | Cylinders | Strip | Document
