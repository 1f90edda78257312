"""The recorder's Rerun side: one recording stream per episode, written to an .rrd file.

Turns :mod:`batches <services.recorder.batches>` into Rerun calls: temporal batches with
``send_columns`` on the ``sim_time`` (duration, [s]) and ``tick`` (sequence) timelines, statics
with ``log(..., static=True)``. The file sink writes the footer when the stream is closed
(:meth:`RecordingSink.close`), so a closed file is complete; a gRPC sink (``--connect`` /
``--spawn``) streams the same data to a viewer as it comes.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import rerun as rr

from services.recorder import batches as b

APPLICATION_ID = "comply"
"""Rerun application id of every comply recording (one viewer groups them)."""


def _indexes(batch: b.Rows) -> list[rr.TimeColumn]:
    return [
        rr.TimeColumn("sim_time", duration=np.asarray(batch.t_s, dtype=np.float64)),
        rr.TimeColumn("tick", sequence=np.asarray(batch.tick, dtype=np.int64)),
    ]


def _rgb(colors) -> list[list[int]] | None:
    return None if colors is None else [list(c) for c in colors]


class RecordingSink:
    """One Rerun recording: an application id, a recording id, a file, optionally a viewer.

    recording_id: shared by every process that logs this episode (see ``recording_id.py``).
    path: the .rrd file; written while the episode runs, complete after :meth:`close`.
    blueprint: the default blueprint stored with the recording.
    grpc_url: also stream to this viewer (``rerun+http://host:port/proxy``), or None.
    properties: recording properties (episode name, robot, ...) shown by the viewer.
    """

    def __init__(
        self,
        recording_id: str,
        path: Path,
        blueprint=None,
        grpc_url: str | None = None,
        name: str | None = None,
        properties: dict[str, str] | None = None,
        start_wall_s: float | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recording_id = recording_id
        self.rows: Counter[str] = Counter()  # temporal rows sent per entity
        # Time columns of the batch being sent, by the identity of its arrays: the entities of
        # one message type share them, so they are built once per type and flush.
        # (Only within send_all, whose item list keeps the arrays, and so their ids, alive.)
        self._times: dict[tuple[int, int], list[rr.TimeColumn]] | None = None
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        # Rows are placed on sim_time / tick only; the wall-clock timelines of rr.log would
        # differ between machines and runs.
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        sinks = [rr.FileSink(str(self.path))]
        if grpc_url:
            sinks.append(rr.GrpcSink(grpc_url))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        if name:
            self.rec.send_recording_name(name)
        if start_wall_s is not None:
            self.rec.send_recording_start_time_nanos(int(start_wall_s * 1e9))
        if properties:
            self.rec.send_property("comply", rr.AnyValues(**properties))
        self.closed = False

    def send(self, item) -> None:
        """Log one batch or static item."""
        handler = _HANDLERS.get(type(item))
        if handler is None:
            raise TypeError(f"the recorder sink cannot log a {type(item).__name__}")
        handler(self, item)
        if isinstance(item, b.Rows):
            self.rows[item.entity] += len(item)

    def send_all(self, items) -> None:
        """Log every batch of an iterable."""
        items = list(items)
        self._times = {}
        try:
            for item in items:
                self.send(item)
        finally:
            self._times = None

    def _indexes(self, batch: b.Rows) -> list[rr.TimeColumn]:
        if self._times is None:
            return _indexes(batch)
        key = (id(batch.t_s), id(batch.tick))
        cols = self._times.get(key)
        if cols is None:
            cols = self._times[key] = _indexes(batch)
        return cols

    def close(self, timeout_s: float = 30.0) -> None:
        """Flush everything to the file (and viewer) and close it; the file is then complete."""
        if self.closed:
            return
        self.closed = True
        self.rec.flush(timeout_sec=timeout_s)
        self.rec.disconnect()

    # -- temporal ------------------------------------------------------------------------------

    def _scalars(self, x: b.Scalars) -> None:
        self.rec.send_columns(
            x.entity, indexes=self._indexes(x), columns=rr.Scalars.columns(scalars=x.values)
        )

    def _texts(self, x: b.Texts) -> None:
        cols = rr.TextLog.columns(text=list(x.texts), level=[x.level] * len(x))
        self.rec.send_columns(x.entity, indexes=self._indexes(x), columns=cols)

    def _states(self, x: b.States) -> None:
        cols = rr.StateChange.columns(state=list(x.states))
        self.rec.send_columns(x.entity, indexes=self._indexes(x), columns=cols)

    def _poses(self, x: b.Poses) -> None:
        cols = rr.Transform3D.columns(translation=x.translation, quaternion=x.quat_xyzw)
        self.rec.send_columns(x.entity, indexes=self._indexes(x), columns=cols)

    def _points(self, x: b.Points) -> None:
        n = len(x)
        cols = rr.Points3D.columns(
            positions=x.points, colors=[list(x.color)] * n, radii=[x.radius_m] * n
        )
        self.rec.send_columns(x.entity, indexes=self._indexes(x), columns=cols)

    def _arrows(self, x: b.Arrows) -> None:
        cols = rr.Arrows3D.columns(
            origins=x.origins, vectors=x.vectors, colors=[list(x.color)] * len(x)
        )
        self.rec.send_columns(x.entity, indexes=self._indexes(x), columns=cols)

    def _strips(self, x: b.Strips) -> None:
        for i, strip in enumerate(x.strips):
            self._at(x, i)
            self.rec.log(
                x.entity, rr.LineStrips3D([strip], colors=[list(x.color)], radii=[x.radius_m])
            )

    def _boxes(self, x: b.Boxes) -> None:
        for i, box in enumerate(x.boxes):
            self._at(x, i)
            if box is None:
                self.rec.log(x.entity, rr.Clear(recursive=False))
            else:
                self.rec.log(x.entity, _boxes3d(box))

    def _at(self, x: b.Rows, i: int) -> None:
        self.rec.set_time("sim_time", duration=float(x.t_s[i]))
        self.rec.set_time("tick", sequence=int(x.tick[i]))

    # -- static --------------------------------------------------------------------------------

    def _static(self, entity: str, archetype) -> None:
        self.rec.log(entity, archetype, static=True)

    def _series_style(self, x: b.SeriesStyle) -> None:
        if x.points:
            arch = rr.SeriesPoints(
                names=list(x.names), colors=_rgb(x.colors), markers="diamond", marker_sizes=6.0
            )
        else:
            arch = rr.SeriesLines(names=list(x.names), colors=_rgb(x.colors), widths=x.width)
        self._static(x.entity, arch)

    def _state_style(self, x: b.StateStyle) -> None:
        self._static(x.entity, rr.StateConfiguration(values=list(x.values), colors=_rgb(x.colors)))

    def _mesh_file(self, x: b.MeshFile) -> None:
        self._static(x.entity, rr.Asset3D(path=x.path, albedo_factor=[*x.color, 255]))

    def _mesh(self, x: b.Mesh) -> None:
        self._static(
            x.entity,
            rr.Mesh3D(
                vertex_positions=x.vertices,
                triangle_indices=x.triangles,
                albedo_factor=[*x.color, 255],
            ),
        )

    def _static_boxes(self, x: b.StaticBoxes) -> None:
        self._static(x.entity, _boxes3d(x.boxes))

    def _cylinders(self, x: b.Cylinders) -> None:
        self._static(
            x.entity,
            rr.Cylinders3D(
                centers=x.centers,
                lengths=x.lengths,
                radii=x.radii,
                colors=[list(x.color)],
                fill_mode="solid",
            ),
        )

    def _strip(self, x: b.Strip) -> None:
        self._static(
            x.entity, rr.LineStrips3D([x.points], colors=[list(x.color)], radii=[x.radius_m])
        )

    def _document(self, x: b.Document) -> None:
        self._static(x.entity, rr.TextDocument(x.markdown, media_type=rr.MediaType.MARKDOWN))


def _boxes3d(box: b.BoxSet) -> rr.Boxes3D:
    return rr.Boxes3D(
        centers=box.centers,
        half_sizes=box.half_sizes,
        quaternions=box.quat_xyzw,
        colors=[list(box.color)] * len(box.centers),
        fill_mode="solid",
    )


_HANDLERS = {
    b.Scalars: RecordingSink._scalars,
    b.Texts: RecordingSink._texts,
    b.States: RecordingSink._states,
    b.Poses: RecordingSink._poses,
    b.Points: RecordingSink._points,
    b.Arrows: RecordingSink._arrows,
    b.Strips: RecordingSink._strips,
    b.Boxes: RecordingSink._boxes,
    b.SeriesStyle: RecordingSink._series_style,
    b.StateStyle: RecordingSink._state_style,
    b.MeshFile: RecordingSink._mesh_file,
    b.Mesh: RecordingSink._mesh,
    b.StaticBoxes: RecordingSink._static_boxes,
    b.Cylinders: RecordingSink._cylinders,
    b.Strip: RecordingSink._strip,
    b.Document: RecordingSink._document,
}
