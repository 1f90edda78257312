"""No run loses its data: the recorder killed with SIGKILL, restarted, unable to write.

The process tests start the recorder alone (``python -m services recorder``) on a router of
this process and feed it a synthetic 1 kHz episode (State + Telemetry, wall-clock stamped);
no sim, no controller.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from common.bridge_log import BridgeLog
from common.keys import Keys
from common.messages import EpisodeEvent
from common.transport import ENV_CONFIG, ENV_CONNECT, free_port, open_session, router_config
from services.recorder.layout import SEGMENTS, segment_files
from services.recorder.readback import has_blueprint, read_tracks, recording_ids, row_counts
from services.recorder.recording_id import recording_id, resolve_recording
from tests.support.paths import REPO
from tests.support.synthetic import synthetic_state, synthetic_telemetry

SCENARIO = "durable"
RUN = "durable"
START_TIMEOUT_S = 180.0  # the recorder imports rerun and loads the arm's meshes


def _rerun_verify(*paths: Path) -> subprocess.CompletedProcess:
    from services.recorder.viewer import rerun_binary

    return subprocess.run(
        [str(rerun_binary()), "rrd", "verify", *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=120,
    )


# --------------------------------------------------------------------------- the bus and feeds


class Bus:
    """A Zenoh router in this process, which the recorder joins, and a 1 kHz episode feed."""

    def __init__(self) -> None:
        self.keys = Keys()
        self.port = free_port()
        self.session = open_session(router_config(f"tcp/127.0.0.1:{self.port}"))
        self.pubs = {
            name: self.session.declare_publisher(getattr(self.keys, name))
            for name in ("episode", "state_log", "command_log", "telemetry")
        }
        # As a bridge publishes its states for the observers.
        self.log = BridgeLog(self.pubs["state_log"], self.pubs["command_log"])
        self.tick = 0
        self.sent: list[tuple[float, int]] = []  # (wall time, tick) of every state sent
        self._events = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def event(self, event: str, detail: str = "") -> EpisodeEvent:
        msg = EpisodeEvent(
            seq=self._events,
            t_sim=self.tick * 1e-3,
            t_wall=time.time(),
            event=event,
            tick=self.tick,
            scenario=SCENARIO,
            detail=detail,
        )
        self._events += 1
        self.pubs["episode"].put(msg.encode())
        return msg

    def _run(self) -> None:
        z6 = np.zeros(6)
        t_next = time.perf_counter()
        while not self._stop.is_set():
            now = time.time()
            self.log.state(synthetic_state(self.tick, now).encode(), self.tick * 1e-3)
            self.pubs["telemetry"].put(synthetic_telemetry(self.tick, z6, z6, now).encode())
            self.log.flush_due()
            self.sent.append((now, self.tick))
            self.tick += 1
            t_next += 1e-3
            pause = t_next - time.perf_counter()
            if pause > 0:
                time.sleep(pause)

    def stream(self) -> None:
        """Publish a state and a telemetry every 1 ms until :meth:`pause`."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def pause(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.log.flush()

    def tick_sent_before(self, wall: float) -> int:
        """The last tick sent at or before wall time ``wall``."""
        return max(t for w, t in self.sent if w <= wall)

    def close(self) -> None:
        self.pause()
        self.session.close()


@dataclass
class RecorderProcess:
    """``comply recorder`` as a child process; its output lines."""

    proc: subprocess.Popen
    lines: list[str] = field(default_factory=list)

    def tagged(self, tag: str) -> list[dict]:
        return [json.loads(x[len(tag) + 1 :]) for x in self.lines if x.startswith(tag + " ")]

    def stop(self, timeout_s: float = 120.0) -> int:
        """SIGINT (the launcher's stop), then wait for the exit; its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout_s)

    def text(self) -> str:
        return "\n".join(self.lines)


def start_recorder(bus: Bus, out: Path, prefix=(), preexec_fn=None) -> RecorderProcess:
    """Start the recorder into ``out`` (run folder ``RUN``); wait for its liveliness token."""
    from common.transport import wait_for_services

    env = {k: v for k, v in os.environ.items() if k not in (ENV_CONFIG, "COMPLY_ZENOH_CREDENTIALS")}
    env.update({ENV_CONNECT: f"tcp/127.0.0.1:{bus.port}", "PYTHONUNBUFFERED": "1"})
    cmd = [*prefix, sys.executable, "-m", "services", "recorder", "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--run-name", RUN],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        cwd=REPO,
        env=env,
        preexec_fn=preexec_fn,
    )
    rec = RecorderProcess(proc)

    def read() -> None:
        for line in proc.stdout:
            rec.lines.append(line.rstrip("\n"))

    threading.Thread(target=read, daemon=True).start()
    try:
        wait_for_services(bus.session, bus.keys, ["recorder"], START_TIMEOUT_S)
    except Exception:
        proc.kill()
        proc.wait()
        raise AssertionError("the recorder did not start:\n" + rec.text()) from None
    return rec


def wait_until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _summary(folder: Path) -> dict:
    try:
        return json.loads((folder / "recording.json").read_text())
    except (OSError, ValueError):
        return {}


# --------------------------------------------------------------------------- killed, restarted


@dataclass
class KilledAndRestarted:
    run: Path  # the run folder, after the restarted recorder closed it
    killed: Path  # a copy of the run folder as the SIGKILL left it
    killed_ticks: np.ndarray  # the state ticks in its segments
    rid: str
    tick_1s_before_kill: int
    tick_at_kill: int
    restarted: RecorderProcess
    exit_code: int


@pytest.fixture(scope="module")
def killed_and_restarted(tmp_path_factory) -> KilledAndRestarted:
    """Record 3 s, SIGKILL the recorder, copy what it left; start it again while the episode
    goes on, end the episode, stop it."""
    tmp = tmp_path_factory.mktemp("durable")
    out = tmp / "runs"
    bus = Bus()
    try:
        first = start_recorder(bus, out)
        start = bus.event("start")
        bus.stream()
        time.sleep(3.0)
        first.proc.send_signal(signal.SIGKILL)
        kill_wall = time.time()
        first.proc.wait(30)
        killed = tmp / "killed"
        shutil.copytree(out / RUN, killed)
        killed_ticks = read_tracks(killed / SEGMENTS)["/state/q"].tick
        # The episode goes on while the recorder is restarted.
        restarted = start_recorder(bus, out)
        wait_until(lambda: _summary(out / RUN).get("restarts") == 1, 60.0, "the restart")
        time.sleep(1.0)
        bus.pause()
        bus.event("end", "completed")
        wait_until(lambda: (out / RUN / "recording.rrd").is_file(), 120.0, "the joined file")
        code = restarted.stop()
    finally:
        bus.close()
    return KilledAndRestarted(
        run=out / RUN,
        killed=killed,
        killed_ticks=killed_ticks,
        rid=recording_id(SCENARIO, start.t_wall),
        tick_1s_before_kill=bus.tick_sent_before(kill_wall - 1.0),
        tick_at_kill=bus.tick_sent_before(kill_wall),
        restarted=restarted,
        exit_code=code,
    )


@pytest.mark.processes
def test_a_killed_recorder_leaves_segments_that_verify_up_to_1s_before_the_kill(
    killed_and_restarted,
):
    k = killed_and_restarted
    segments = segment_files(k.killed / SEGMENTS)
    assert len(segments) >= 3, list((k.killed / SEGMENTS).iterdir())
    proc = _rerun_verify(*segments)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # Readable as it is: the readers (and so comply plot / view) take the segment folder.
    assert resolve_recording(str(k.killed)) == k.killed / SEGMENTS
    ticks = read_tracks(k.killed / SEGMENTS)["/state/q"].tick
    assert ticks[0] == 0 and np.all(np.diff(ticks) == 1)  # no hole, no repeat
    assert ticks[-1] >= k.tick_1s_before_kill, (ticks[-1], k.tick_1s_before_kill, k.tick_at_kill)
    assert recording_ids(k.killed / SEGMENTS) == [("comply", k.rid)]
    assert _summary(k.killed)["end"] is None  # the checkpoint: never closed


@pytest.mark.processes
def test_comply_recover_joins_the_segments_into_a_verified_recording(killed_and_restarted):
    k = killed_and_restarted
    proc = subprocess.run(
        [sys.executable, "-m", "comply", "recover", str(k.killed)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rrd = k.killed / "recording.rrd"
    verify = _rerun_verify(rrd)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert not (k.killed / SEGMENTS).exists()
    assert read_tracks(rrd)["/state/q"].tick.tolist() == k.killed_ticks.tolist()
    assert recording_ids(rrd) == [("comply", k.rid)] and has_blueprint(rrd)
    summary = _summary(k.killed)
    assert summary["end"] == "recovered" and summary["rows"] == row_counts(rrd)


@pytest.mark.processes
def test_a_restarted_recorder_continues_the_same_recording(killed_and_restarted):
    k = killed_and_restarted
    assert k.exit_code == 0, k.restarted.text()
    rrd = k.run / "recording.rrd"
    verify = _rerun_verify(rrd)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert recording_ids(rrd) == [("comply", k.rid)]
    summary = _summary(k.run)
    assert summary["recording_id"] == k.rid and summary["restarts"] == 1
    assert summary["end"] == "completed" and summary["write_error"] is None
    ticks = read_tracks(rrd)["/state/q"].tick
    assert np.all(np.diff(ticks) > 0)  # in order, nothing twice
    assert set(k.killed_ticks.tolist()) <= set(ticks.tolist())  # what the killed one wrote
    assert ticks[-1] > k.tick_at_kill + 1000  # and the restarted one recorded on
    # The ticks nobody recorded (the recorder was down) are counted as lost before it.
    assert summary["seq_gaps"]["state"] == int(np.sum(np.diff(ticks) - 1))
    assert summary["rows"] == row_counts(rrd)
    outcome = k.restarted.tagged("RECORDER")[-1]["recordings"]
    assert outcome[0]["ok"] and outcome[0]["path"] == str(rrd)
    assert not (k.run / SEGMENTS).exists()


# --------------------------------------------------------------------------- cannot write


def _readonly_prefix(folder: Path) -> list[str]:
    """A command prefix under which ``folder`` is read-only for the recorder.

    Root ignores permission bits, so as root the folder is bind-mounted read-only in a mount
    namespace of the recorder's own (``unshare -m``: nothing to clean up); otherwise it is
    made read-only with chmod.
    """
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return []
    script = 'mount --bind -o ro "$0" "$0" && exec "$@"'
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", script, str(folder), "sh", "-c", f"! touch {folder}/x"],
        capture_output=True,
    )
    if probe.returncode != 0:
        pytest.skip(f"cannot make a read-only folder as root here: {probe.stderr[-200:]!r}")
    return ["unshare", "-m", "sh", "-c", script, str(folder)]


def _limit_file_size() -> None:
    """In the child: files larger than 64 KB cannot be written (EFBIG; Python ignores SIGXFSZ),
    as on a full disk every segment fails; the small recording.json still goes through."""
    resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))


def _record_unwritable(tmp: Path, prefix=(), preexec_fn=None) -> tuple[RecorderProcess, int, int]:
    """2 s of an episode into a recorder that cannot write; (its output, exit code, ticks)."""
    out = tmp / "runs"
    out.mkdir()
    prefix = prefix(out) if callable(prefix) else prefix
    bus = Bus()
    try:
        rec = start_recorder(bus, out, prefix, preexec_fn)
        bus.event("start")
        bus.stream()
        wait_until(lambda: rec.tagged("RECORDER_ERROR"), 30.0, "RECORDER_ERROR")
        time.sleep(1.5)
        assert rec.proc.poll() is None, rec.text()  # still running, still consuming
        bus.pause()
        bus.event("end", "completed")
        time.sleep(1.0)
        code = rec.stop()
    finally:
        bus.close()
    return rec, code, bus.tick


def _assert_reported(rec: RecorderProcess, code: int, ticks: int, *reasons: str) -> dict:
    assert code == 0, rec.text()
    errors = rec.tagged("RECORDER_ERROR")
    assert errors, rec.text()
    first = errors[0]
    assert set(first) >= {"episode", "path", "error"} and first["episode"] == SCENARIO
    assert first["path"].endswith(f"{RUN}/recording.rrd")
    assert any(r in first["error"] for r in reasons), first["error"]
    summary = rec.tagged("RECORDER")[-1]
    (outcome,) = summary["recordings"]
    assert outcome["ok"] is False and outcome["error"]
    assert outcome["path"] == first["path"]
    assert summary["decoded"] >= 2 * ticks  # it kept consuming: every state and telemetry
    return outcome


@pytest.mark.processes
def test_a_read_only_folder_is_reported_and_the_recorder_goes_on(tmp_path):
    rec, code, ticks = _record_unwritable(tmp_path, prefix=_readonly_prefix)
    outcome = _assert_reported(rec, code, ticks, "Read-only file system", "Permission denied")
    assert "cannot write" in outcome["error"]


@pytest.mark.processes
def test_a_full_disk_is_reported_and_the_recorder_goes_on(tmp_path):
    rec, code, ticks = _record_unwritable(tmp_path, preexec_fn=_limit_file_size)
    outcome = _assert_reported(rec, code, ticks, "File too large")
    assert outcome["rows_lost"] > 0 and outcome["write_failures"] >= 2
    folder = tmp_path / "runs" / RUN
    summary = _summary(folder)  # small enough to be written
    assert summary["write_error"] == outcome["error"] and summary["rows_lost"]["/state/q"] > 0


# --------------------------------------------------------------------------- in one process


def _real_recorder(tmp_path, reports: list):
    import logging

    from services.recorder.config import RecorderConfig
    from services.recorder.service import Recorder
    from services.recorder.sink import RecordingSink

    def open_sink(rid, path, name, properties, start_wall_s):
        return RecordingSink(rid, path, None, None, name, properties, start_wall_s)

    config = RecorderConfig(out_dir=tmp_path, run_name=RUN)
    report = lambda tag, payload: reports.append((tag, payload))  # noqa: E731
    return Recorder(config, open_sink, logging.getLogger("test"), report=report)


def test_a_failed_segment_is_counted_and_the_next_one_written(tmp_path, monkeypatch):
    """ENOSPC in the middle: reported once with the file, its rows counted as lost; the
    segments after it are written and joined (the file holds what was written, exactly)."""
    import services.recorder.segments as segments

    reports: list = []
    rec = _real_recorder(tmp_path, reports)
    z6 = np.zeros(6)
    rec.handle("k", EpisodeEvent(seq=0, t_sim=0, t_wall=1.0, event="start", tick=0,
                                 scenario=SCENARIO).encode(), 0.0)  # fmt: skip
    real_write = os.write

    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    for k in range(3000):
        now = k * 1e-3
        if k == 1000:
            monkeypatch.setattr(segments.os, "write", full)
        if k == 2000:
            monkeypatch.setattr(segments.os, "write", real_write)
        rec.handle("k", synthetic_state(k, 1.0).encode(), now)
        rec.handle("k", synthetic_telemetry(k, z6, z6, 1.0).encode(), now)
        rec.poll(now)
    rec.close_episode("stopped")
    errors = [p for tag, p in reports if tag == "RECORDER_ERROR"]
    assert len(errors) == 1, errors  # once when it starts failing, not at every segment
    assert "No space left on device (ENOSPC)" in errors[0]["error"]
    assert f"{SEGMENTS}/" in errors[0]["error"]  # names the file
    (outcome,) = rec.recordings
    assert outcome["ok"] is False and outcome["rows_lost"] > 0
    rrd = tmp_path / RUN / "recording.rrd"
    summary = _summary(tmp_path / RUN)
    assert summary["rows"] == row_counts(rrd)
    ticks = read_tracks(rrd)["/state/q"].tick
    assert (
        ticks[0] == 0
        and ticks[-1] == 2999
        and len(ticks) == 3000 - summary["rows_lost"]["/state/q"]
    )


def test_the_lag_sample_and_the_tool_path_stay_bounded():
    from common.samples import Reservoir
    from services.recorder.config import MappingConfig
    from services.recorder.mapping import MAPPINGS, MapContext

    r = Reservoir(10_000)
    x = np.random.default_rng(1).exponential(size=1_000_000)
    for chunk in np.split(x, 1000):
        r.add(chunk)
    assert r.sample().size == 10_000 and r.n == x.size and r.max == x.max()
    assert abs(np.percentile(r.sample(), 50) - np.percentile(x, 50)) < 0.05
    assert abs(np.percentile(r.sample(), 99) - np.percentile(x, 99)) < 0.3
    ctx = MapContext(config=MappingConfig(path_max_points=100))
    for k in range(0, 60_000, 1000):  # 60 s at 30 Hz: 1800 path points
        MAPPINGS["state"].fn([synthetic_state(t) for t in range(k, k + 1000)], ctx)
    assert 50 <= len(ctx.path) <= 100
    np.testing.assert_allclose(ctx.path[-1], synthetic_state(59_994).p_world_tool)


def test_a_new_recording_moves_an_unclosed_one_aside_and_replaces_the_old_file(tmp_path):
    folder = tmp_path / RUN
    (folder / SEGMENTS).mkdir(parents=True)
    (folder / SEGMENTS / "000000.rrd").write_bytes(b"a killed recorder's segment")
    (folder / "recording.json").write_text(json.dumps({"recording_id": "old-1", "end": None}))
    (folder / "recording.rrd").write_bytes(b"an earlier run")
    reports: list = []
    rec = _real_recorder(tmp_path, reports)
    start = EpisodeEvent(seq=0, t_sim=0, t_wall=5.0, event="start", tick=0, scenario=SCENARIO)
    rec.handle("k", start.encode(), 0.0)
    assert not (folder / "recording.rrd").exists()  # replaced from the start on
    rec.handle("k", synthetic_state(0, 5.0).encode(), 0.0)
    rec.close_episode("stopped")
    aside = folder / "interrupted" / "old-1"
    assert (aside / SEGMENTS / "000000.rrd").read_bytes() == b"a killed recorder's segment"
    assert json.loads((aside / "recording.json").read_text())["recording_id"] == "old-1"
    assert recording_ids(folder / "recording.rrd") == [("comply", recording_id(SCENARIO, 5.0))]
    assert rec.recordings[0]["ok"] and not reports
