"""The files of a recording in a run folder: ``recording.rrd`` when complete, and while it is
written the segment folder ``recording.segments/`` of complete ``NNNNNN.rrd`` files
(:mod:`~services.recorder.segments` joins them; :mod:`~services.recorder.sink` writes them).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

SEGMENTS = "recording.segments"
"""The segment folder in a run folder."""

RECORDING = "recording.rrd"
SUMMARY = "recording.json"
LIVE_S = 5.0
"""A ``recording.json`` updated less than this long ago [s] is a recording still being written."""


def segments_dir(path: Path) -> Path:
    """The segment folder of the recording file ``path`` (``…/recording.rrd[.part]`` →
    ``…/recording.segments``)."""
    name = path.name.removesuffix(".part").removesuffix(".rrd")
    return path.parent / f"{name}.segments"


def segment_files(folder: Path) -> list[Path]:
    """The complete segments in ``folder``, in the order written ([] if there is none)."""
    try:
        return sorted(p for p in folder.iterdir() if p.suffix == ".rrd" and p.is_file())
    except OSError:
        return []


def next_index(folder: Path) -> int:
    """Index of the next segment: after every segment already in ``folder``, complete or not."""
    indexes = []
    try:
        for p in folder.iterdir():
            stem = p.name.split(".", 1)[0]
            if stem.isdigit():
                indexes.append(int(stem))
    except OSError:
        pass
    return max(indexes, default=-1) + 1


def segment_name(index: int) -> str:
    """File name of segment ``index``."""
    return f"{index:06d}.rrd"


def os_error_text(exc: OSError, path: Path) -> str:
    """``cannot write <file>: <OS error> (<ERRNO>)``, naming the file even when the OS error
    does not (a ``write`` that fails has no file name)."""
    target = exc.filename or path
    code = errno.errorcode.get(exc.errno, "") if exc.errno else ""
    reason = exc.strerror or str(exc)
    return f"cannot write {target}: {reason}" + (f" ({code})" if code else "")


def write_file(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` completely or raise OSError: into ``<path>.part``, renamed.

    Loops over short writes (a write that reaches a full disk or the file size limit writes
    part and fails on the next call). A failed ``.part`` is removed (it takes space).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
