"""A recording as complete segment files while it is written; ``comply recover RUN``.

While an episode is recorded, its run folder holds ``recording.segments/``: every
``segment_s`` (0.5 s) of wall time the recorder writes what it logged since the last one as a
new, complete .rrd file (header, data, footer: Rerun's ``BinaryStream.read`` ends a stream at
each read), ``000000.rrd``, ``000001.rrd``, ... (written as ``.part`` and renamed, so a
``*.rrd`` segment is never half written). All segments carry the same recording id: the viewer
opens them together as one recording (``rerun recording.segments/*.rrd``), and every one passes
``rerun rrd verify``. A process of the recorder's own (:class:`Joiner`) appends each segment
to ``recording.rrd.part`` as it comes; when the episode closes it writes the footer after the
last one, the file is renamed ``recording.rrd`` and the segments are removed.

A recorder killed with SIGKILL leaves the segments: the recording up to the last one (at most
``segment_s`` plus one flush before the kill) is there, readable as it is (``comply view`` /
``comply plot`` / ``readback`` read a segment folder), and ``comply recover RUN`` joins it into
``recording.rrd``.

A restarted recorder that continues the same recording writes its segments after the ones
there (:func:`next_index`): nothing is overwritten.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

import rerun as rr
from rerun.chunk import RrdReader

from common.errors import ComplyError, ConfigError
from common.process import die_with_parent
from services.recorder.blueprint import blueprint
from services.recorder.layout import (
    LIVE_S,
    RECORDING,
    SEGMENTS,
    SUMMARY,
    segment_files,
)
from services.recorder.readback import row_counts
from services.recorder.recording_id import APPLICATION_ID

REPO = Path(__file__).resolve().parents[2]


def _join_command(dst: Path, files: list[Path], follow: bool) -> tuple[list[str], dict]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    cmd = [sys.executable, "-m", "services.recorder.segments", str(dst), *map(str, files)]
    return cmd + (["--follow"] if follow else []), env


def _join_error(dst: Path, stderr: str, code: int) -> str:
    lines = [_ANSI.sub("", x) for x in stderr.splitlines()]
    why = [x for x in lines if "Failed to write" in x] or [x for x in lines if x.strip()]
    return f"joining the segments into {dst} failed: " + (
        why[0].strip()[-300:] if why else f"exit code {code}"
    )


def join(files: list[Path], dst: Path, timeout_s: float | None = None) -> None:
    """Join segments into one complete .rrd ``dst`` (written as ``dst`` directly; the caller
    renames). One segment is copied; several are streamed into one in a Python process of its
    own (:func:`join_here`), so that what the join holds (Rerun's footer index of the whole
    file) is not the recorder's memory.

    Raises ComplyError with the child's error (the file and the OS error when writing failed),
    or OSError.
    """
    if not files:
        raise ComplyError(f"no segment to join into {dst}")
    if len(files) == 1:
        shutil.copyfile(files[0], dst)
        return
    size = sum(f.stat().st_size for f in files)
    timeout_s = timeout_s or 60.0 + size / 2e6
    cmd, env = _join_command(dst, files, follow=False)
    try:
        proc = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            stdin=subprocess.DEVNULL,
            env=env,
            preexec_fn=die_with_parent,
        )
    except subprocess.TimeoutExpired:
        raise ComplyError(f"joining the segments into {dst}: over {timeout_s:.0f} s") from None
    if proc.returncode != 0:
        raise ComplyError(_join_error(dst, proc.stderr, proc.returncode))


class Joiner:
    """The join as the segments come: a process of its own (:func:`join_here`) appends every
    segment it is handed to ``dst`` while the episode runs, and writes the footer when
    :meth:`finish` says that none will follow; the close then waits for the last segment only.

    It dies with the recorder (a killed recorder leaves ``dst`` without a footer: the segments
    are the recording, ``comply recover`` joins them anew).
    """

    def __init__(self, dst: Path, files: list[Path]) -> None:
        self.dst = dst
        self.failed = False
        self._stderr = tempfile.TemporaryFile()
        cmd, env = _join_command(dst, files, follow=True)
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=self._stderr,
            text=True,
            env=env,
            preexec_fn=die_with_parent,
        )

    def add(self, path: Path) -> None:
        """Hand one more segment over (a failed joiner is noted, not raised)."""
        if self.failed:
            return
        try:
            self.proc.stdin.write(f"{path}\n")
            self.proc.stdin.flush()
        except OSError:  # it exited: finish says why
            self.failed = True

    def finish(self, timeout_s: float) -> str | None:
        """No more segments: wait for the file to be complete; None, or the error's text."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return f"joining the segments into {self.dst}: over {timeout_s:.0f} s"
        if code == 0:
            return None
        self._stderr.seek(0)
        return _join_error(self.dst, self._stderr.read().decode(errors="replace"), code)


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def join_here(dst: Path, files: Iterable[Path]) -> None:
    """Stream the recording of every segment into one file ``dst`` with the default blueprint.

    Chunks go through unchanged (their rows, timelines, recording properties), one segment at
    a time: what this holds is Rerun's footer index of ``dst`` and one segment. ``files`` may
    be an iterator that waits for the next segment. Raises RuntimeError when Rerun cannot
    write (it logs the OS error on stderr).
    """

    rec = None
    for f in files:
        reader = RrdReader(str(f))
        for store in reader.recordings():
            if rec is None:
                rec = rr.RecordingStream(
                    APPLICATION_ID, recording_id=store.recording_id, send_properties=False
                )  # the properties are those of the segments
                rec.set_sinks(rr.FileSink(str(dst)), default_blueprint=blueprint())
            rr.send_chunks(reader.stream(store=store), recording=rec)
        if rec is not None:
            rec.flush()
    if rec is None:
        raise ComplyError(f"no recording in the segments for {dst}")
    rec.disconnect()


# --------------------------------------------------------------------------- comply recover


def find_run(run: str, runs_dir: str | Path = "runs") -> Path:
    """The run folder meant by ``run`` (a folder, or a run name under ``runs_dir``)."""
    for c in (Path(run), Path(runs_dir) / run):
        if (c / SEGMENTS).is_dir() or (c / RECORDING).is_file():
            return c
    raise ConfigError(f"no run folder with a recording for {run!r} (nor under {runs_dir})")


def recover(folder: Path, force: bool = False) -> Path:
    """Join the segments a killed recorder left in run ``folder`` into ``recording.rrd``.

    ``recording.json`` gets ``end`` "recovered" (if the episode never closed) and ``rows`` as
    the joined file holds them. Refuses (ConfigError) a recording still being written (its
    ``recording.json`` changed less than :data:`LIVE_S` ago) unless ``force``. Returns the file.
    """
    segs = segment_files(folder / SEGMENTS)
    final = folder / RECORDING
    if not segs:
        if final.is_file():
            return final  # nothing to recover: complete already
        raise ConfigError(f"{folder}: no segments to recover")
    summary_path = folder / SUMMARY
    try:
        summary = json.loads(summary_path.read_text())
        age_s = time.time() - summary_path.stat().st_mtime
    except (OSError, ValueError):
        summary, age_s = {}, float("inf")
    if summary.get("end") is None and age_s < LIVE_S and not force:
        raise ConfigError(
            f"{folder}: a recorder wrote it {age_s:.1f} s ago and may still be recording "
            "(stop it, or --force)"
        )
    tmp = folder / (RECORDING + ".part")
    join(segs, tmp)
    os.replace(tmp, final)
    if summary:
        summary["end"] = summary.get("end") or "recovered"
        summary["rows"] = dict(sorted(row_counts(final).items()))
        summary["file"] = RECORDING
        summary.pop("checkpoint", None)
        part = folder / (SUMMARY + ".part")
        part.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(part, summary_path)
    shutil.rmtree(folder / SEGMENTS, ignore_errors=True)
    return final


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply recover``."""
    parser.add_argument("run", help="run name (runs/RUN) or run folder")
    parser.add_argument("--runs", default="runs", help="runs folder (default runs)")
    parser.add_argument(
        "--force", action="store_true", help="also a recording that may still be written"
    )


def main(args: argparse.Namespace) -> int:
    """``comply recover``: exit 0 with the file written, 2 naming what is wrong."""
    try:
        final = recover(find_run(args.run, args.runs), force=args.force)
    except (ComplyError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"recording {final} (rerun rrd verify {final})")
    return 0


if __name__ == "__main__":
    # The join's own process: python -m services.recorder.segments DST SEG... [--follow]
    # (--follow: then one more segment path per line of stdin, until it closes). Ctrl-C in a
    # terminal reaches the whole process group: the recorder stops on it and closes the
    # join; the join itself goes on (it dies with the recorder: PR_SET_PDEATHSIG).
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    args = sys.argv[1:]
    paths = [Path(a) for a in args[1:] if a != "--follow"]
    more = (Path(line.rstrip("\n")) for line in sys.stdin) if "--follow" in args else ()
    try:
        join_here(Path(args[0]), itertools.chain(paths, more))
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
