"""``comply eval``'s outputs: checked before any service starts, and the recorder's verdict.

- :func:`check_outputs`: the ``--json`` file and the ``--record`` folder can be written, or a
  :class:`~common.errors.ConfigError` naming the path (``comply eval`` exits with 2 then,
  before it starts anything, instead of losing the evaluation at the episode's end).
- :func:`recording_status`: whether the recorder wrote the episode, from the lines it prints
  (``RECORDER_ERROR {json}`` when it cannot write, ``RECORDER {json}`` with its
  ``recordings`` when it exits).
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
from pathlib import Path

from common.errors import ConfigError
from services.recorder.recording_id import run_dir

RECORDER_ERROR = "RECORDER_ERROR "
RECORDER_SUMMARY = "RECORDER "


def _probe_folder(folder: Path, what: str) -> None:
    """Create and remove a file in ``folder``: the real test (root ignores permission bits, a
    read-only mount does not)."""
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".comply-eval-probe-")
    except OSError as exc:
        raise ConfigError(f"{what}: cannot write into folder {folder}: {exc.strerror}") from None
    os.close(fd)
    os.unlink(name)


def check_json_path(path: str | Path) -> None:
    """Refuse a ``--json`` path that could not be written: a folder, a device or other
    non-regular file, a dangling symbolic link or one to a non-regular file, a missing or
    unwritable folder, a file that cannot be opened for writing."""
    p = Path(path)
    what = f"--json {path}"
    if p.is_symlink():
        target = p.resolve()
        if not target.exists():
            raise ConfigError(f"{what}: a symbolic link to {target}, which does not exist")
        if not target.is_file():
            raise ConfigError(f"{what}: a symbolic link to {target}, which is not a regular file")
        p = target
    if p.exists():
        mode = p.stat().st_mode
        if stat.S_ISDIR(mode):
            raise ConfigError(f"{what}: is a folder, not a file")
        if not stat.S_ISREG(mode):
            raise ConfigError(f"{what}: is not a regular file")
        try:
            with open(p, "a"):  # neither truncates nor changes the file
                pass
        except OSError as exc:
            raise ConfigError(f"{what}: cannot be written: {exc.strerror}") from None
        return
    folder = p.parent
    if not folder.exists():
        raise ConfigError(f"{what}: folder {folder} does not exist")
    if not folder.is_dir():
        raise ConfigError(f"{what}: {folder} is not a folder")
    _probe_folder(folder, what)


def check_record_dir(record_dir: str | Path, run_name: str) -> None:
    """Refuse a ``--record`` folder whose run folder ``<record_dir>/<run_name>`` could not be
    created or written: the nearest existing folder on its way must be a writable folder."""
    what = f"--record {record_dir}"
    run = run_dir(record_dir, run_name)
    for p in (run, *run.parents):
        if p.exists() or p.is_symlink():
            break
    if not p.is_dir():
        raise ConfigError(f"{what}: {p} is not a folder")
    _probe_folder(p, what)


def check_outputs(json_path: str | None, record_dir: str | None, run_name: str) -> None:
    """:func:`check_json_path` and :func:`check_record_dir` of what is given."""
    if json_path is not None:
        check_json_path(json_path)
    if record_dir is not None:
        check_record_dir(record_dir, run_name)


def _parse(line: str, prefix: str) -> dict:
    try:
        value = json.loads(line[len(prefix) :])
    except ValueError:
        value = None
    return value if isinstance(value, dict) else {"error": f"unreadable line: {line[:200]}"}


def recording_status(lines: list[str], expected_path: str, exit_code: int | None) -> dict:
    """``{"ok", "path", "error"}`` of the recording, from the recorder's printed ``lines``.

    ok only if its ``RECORDER`` summary lists recordings, every one ok, and it printed no
    ``RECORDER_ERROR``. Without a summary: not ok, saying whether it printed errors or
    nothing at all (and its exit code: killed?). One exception, for a recorder that predates
    these lines: exit code 0, no line at all and ``expected_path`` on disk count as ok.
    """
    errors = [_parse(x, RECORDER_ERROR) for x in lines if x.startswith(RECORDER_ERROR)]
    summaries = [_parse(x, RECORDER_SUMMARY) for x in lines if x.startswith(RECORDER_SUMMARY)]
    summary = summaries[-1] if summaries else None
    listed = summary.get("recordings") if summary else None
    recordings = [r for r in listed if isinstance(r, dict)] if isinstance(listed, list) else []
    path = next(
        (str(r["path"]) for r in (*recordings, *errors) if r.get("path")), str(expected_path)
    )
    first_error = next((str(e.get("error")) for e in errors if e.get("error")), None)
    code = "still running" if exit_code is None else f"exit code {exit_code}"
    if summary is None:
        if not errors:
            if exit_code == 0 and Path(expected_path).is_file():
                return {"ok": True, "path": path, "error": None}
            why = "killed?" if exit_code is not None and exit_code < 0 else "crashed?"
            error = f"the recorder printed neither RECORDER_ERROR nor RECORDER ({code}: {why})"
        else:
            error = f"{first_error} (and the recorder printed no RECORDER summary, {code})"
        return {"ok": False, "path": path, "error": error}
    bad = [r for r in recordings if r.get("ok") is not True]
    if "error" in summary and not recordings:  # an unreadable summary line
        return {"ok": False, "path": path, "error": str(summary["error"])}
    if not recordings:
        return {"ok": False, "path": path, "error": "the recorder reported no recording"}
    if bad:
        r = bad[0]
        error = r.get("error") or first_error or "the recorder reported the recording not ok"
        return {"ok": False, "path": str(r.get("path") or path), "error": str(error)}
    if first_error is not None:
        return {"ok": False, "path": path, "error": first_error}
    return {"ok": True, "path": path, "error": None}
