"""The recorder's Rerun side: one recording stream per episode, written as segments, then one .rrd.

Turns :mod:`batches <services.recorder.batches>` into Rerun calls: temporal batches with
``send_columns`` on the ``sim_time`` (duration, [s]) and ``tick`` (sequence) timelines, statics
with ``log(..., static=True)``. The stream goes to a Rerun ``BinaryStream`` in memory (and to a
gRPC sink for ``--connect`` / ``--spawn``): :meth:`RecordingSink.write_segment` takes what it
holds as one complete .rrd and writes it as the next file of the segment folder
(:mod:`~services.recorder.segments`) with this process's own ``write`` calls, so a full disk or
a read-only folder is an ``OSError`` here, reported, not a log line of Rerun's writer thread.
Each read also ends Rerun's footer index, so nothing accumulates in memory over an episode.
The segments are joined into one file as they come, by a process of their own
(:class:`~services.recorder.segments.Joiner`); :meth:`RecordingSink.close` writes the last
segment and completes the file.
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import rerun as rr

from common.errors import ComplyError
from services.recorder import batches as b
from services.recorder.layout import (
    next_index,
    os_error_text,
    segment_files,
    segment_name,
    segments_dir,
    write_file,
)
from services.recorder.recording_id import APPLICATION_ID
from services.recorder.segments import Joiner, join

READ_TIMEOUT_S = 10.0
"""Longest wait for Rerun to encode what was logged, at each segment [s]."""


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
    path: the .rrd file, written by :meth:`close`; until then the recording is the complete
        segment files in ``segments_dir(path)`` (:meth:`write_segment`). Segments already
        there (a killed recorder's, of the same recording) are kept and joined with these.
    blueprint: the default blueprint stored with the recording.
    grpc_url: also stream to this viewer (``rerun+http://host:port/proxy``), or None.
    properties: recording properties (episode name, robot, ...) shown by the viewer.

    Nothing here raises on a failed write: :meth:`write_segment` returns the error's text,
    ``rows`` counts the rows in the written segments and ``rows_lost`` those of failed ones.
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
        self.segments = segments_dir(self.path)
        self.recording_id = recording_id
        self.rows: Counter[str] = Counter()  # temporal rows written, per entity
        self.rows_lost: Counter[str] = Counter()  # temporal rows of segments not written
        self._unwritten: Counter[str] = Counter()  # rows sent since the last segment
        self.written = 0  # segments written by this sink
        self.failed = 0  # segments that could not be written
        self.bytes_written = 0
        self.bytes_lost = 0
        self.error: str | None = None  # the first write error, or None
        self._next = next_index(self.segments)
        self._joiner: Joiner | None = None  # from the second segment on
        # Time columns of the batch being sent, by the identity of its arrays: the entities of
        # one message type share them, so they are built once per type and flush.
        # (Only within send_all, whose item list keeps the arrays, and so their ids, alive.)
        self._times: dict[tuple[int, int], list[rr.TimeColumn]] | None = None
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        # Rows are placed on sim_time / tick only; the wall-clock timelines of rr.log would
        # differ between machines and runs.
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        self.stream = self.rec.binary_stream()
        sinks = [self.stream]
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
        self.joined = False

    def send(self, item) -> None:
        """Log one batch or static item."""
        handler = _HANDLERS.get(type(item))
        if handler is None:
            raise TypeError(f"the recorder sink cannot log a {type(item).__name__}")
        handler(self, item)
        if isinstance(item, b.Rows):
            self._unwritten[item.entity] += len(item)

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

    def write_segment(self) -> str | None:
        """Write everything logged since the last segment as the next segment file.

        Returns None, or the text of the error (the file and the OS error) when it could not be
        written: its rows then count in ``rows_lost`` and the next segment is tried anew.
        """
        try:
            data = self.stream.read(flush=True, flush_timeout_sec=READ_TIMEOUT_S)
        except Exception as exc:  # Rerun could not encode in time: this segment is lost
            data, error = None, f"rerun did not hand over the segment for {self.path}: {exc}"
        else:
            error = None
        rows, self._unwritten = self._unwritten, Counter()
        if data:
            path = self.segments / segment_name(self._next)
            self._next += 1
            try:
                write_file(path, data)
            except OSError as exc:
                error = os_error_text(exc, path)
            else:
                self.written += 1
                self.bytes_written += len(data)
                self.rows.update(rows)
                self._join_later(path)
                return error
        if error is not None:
            self.failed += 1
            self.bytes_lost += len(data or b"")
            self.rows_lost.update(rows)
            self.error = self.error or error
        return error

    def _join_later(self, path: Path) -> None:
        """Hand a written segment to the joiner (started at the second: a short recording is
        its one segment, copied at the close)."""
        if self._joiner is not None:
            self._joiner.add(path)
            return
        files = segment_files(self.segments)  # with a killed recorder's, if any
        if len(files) >= 2:
            self._joiner = Joiner(self.path.with_name(self.path.name + ".part"), files)

    def close(self, timeout_s: float = 30.0) -> str | None:
        """Write the last segment, complete the join into ``path`` and remove the segments.

        ``joined`` then says whether ``path`` was written (with what the segments hold, also
        when some of them could not be written). Returns the text of an error of the close
        itself (the last segment, the join), else None; segments that could not be joined are
        left as they are. ``error`` keeps the first error of all.
        """
        if self.closed:
            return None
        self.closed = True
        try:
            self.rec.flush(timeout_sec=timeout_s)  # the viewer's sink too
        except Exception:  # a dead viewer must not cost the file
            pass
        error = self.write_segment()
        self.rec.disconnect()
        files = segment_files(self.segments)
        if not files:
            if self.failed:  # every segment failed: said when each did
                return error
            self.error = self.error or f"no segment of {self.path} was written"
            return self.error
        tmp = self.path.with_name(self.path.name + ".part")
        joined = None
        if self._joiner is not None:
            joined = self._joiner.finish(60.0 + self.bytes_written / 2e6)
        try:
            if joined is not None or self._joiner is None:  # none, or it failed: all anew
                join(files, tmp)
            os.replace(tmp, self.path)
        except (ComplyError, OSError) as exc:
            text = os_error_text(exc, tmp) if isinstance(exc, OSError) else str(exc)
            self.error = self.error or text
            return text
        self.joined = True
        shutil.rmtree(self.segments, ignore_errors=True)
        return error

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
