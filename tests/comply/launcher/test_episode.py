"""``comply eval`` when things go wrong: outputs refused up front, services that die, signals,
forged or partial streams, the recorder's verdict (comply/launcher/episode.py, streams.py,
outputs.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.errors import ConfigError
from common.messages import EpisodeEvent, Mode, Score, State, Status, Telemetry
from common.robot import RobotModel, build_urdf, urdf_joint_limits
from common.scenario import scenario_from_dict
from comply.launcher.episode import (
    EXIT_INCOMPLETE,
    EpisodeRecord,
    evaluate_record,
)
from comply.launcher.outputs import check_json_path, check_record_dir, recording_status
from comply.launcher.streams import EpisodeStreams
from services.supervisor.abnormal import (
    period_warning,
)
from tests.support.paths import REPO, SCENARIOS

SHORT = """
name = "short"
duration_s = {duration}
mode = "lockstep"
[surface]
shape = "flat"
"""


# --------------------------------------------------------------------------- streams


FLAT = str(SCENARIOS / "flat.toml")


def _state(
    tick: int, t_sim: float | None = None, fz: float = -10.0, dq: np.ndarray | None = None
) -> bytes:
    return State(
        seq=tick,
        t_sim=tick * 0.001 if t_sim is None else t_sim,
        t_wall=1.0,
        tick=tick,
        q=np.zeros(7),
        dq=np.zeros(7) if dq is None else dq,
        tau_measured=np.zeros(7),
        p_world_tool=np.array([0.5, 0.0, 0.2]),
        quat_world_tool=np.array([1.0, 0.0, 0.0, 0.0]),
        v_world_tool=np.zeros(6),
        wrench_tool=np.array([0.0, 0.0, fz, 0.0, 0.0, 0.0]),
        contact=True,
        held=False,
    ).encode()


def _telemetry(tick: int, mode: str = "normal", f: float = 10.0) -> bytes:
    return Telemetry(
        seq=tick,
        t_sim=tick * 0.001,
        t_wall=1.0,
        tick=tick,
        mode=mode,
        phase=0.0,
        f_target_n=10.0,
        f_measured_n=f,
        n_target_world=np.array([0.0, 0.0, 1.0]),
        v_tool=np.zeros(6),
        wrench_tool=np.zeros(6),
        p_ref_world=np.zeros(3),
        p_path_world=np.zeros(3),
        pose_error=np.zeros(6),
        stiffness_scale=1.0,
        k_trans_n_per_m=1000.0,
        kp_force=0.01,
        friction_mu=0.5,
        tau_computed=np.zeros(7),
        tau_applied=np.zeros(7),
        compute_us=100.0,
        q=np.zeros(7),
        dq=np.zeros(7),
        tau_measured=np.zeros(7),
    ).encode()


def _mode(effective_tick: int, mode: str, t_sim: float = 0.0) -> bytes:
    return Mode(
        seq=0, t_sim=t_sim, t_wall=1.0, mode=mode, effective_tick=effective_tick, cause="x"
    ).encode()


def _status(tick: int, t_sim: float) -> bytes:
    return Status(
        seq=0,
        t_sim=t_sim,
        t_wall=1.0,
        tick=tick,
        mode="normal",
        score=0.0,
        reference=0.0,
        abnormal_score=-1.0,
        threshold=-0.5,
        detecting=True,
        failsafe=False,
    ).encode()


def _score(tick: int, per_model: float = 0.0, references=()) -> bytes:
    return Score(
        seq=0,
        t_sim=tick * 0.001,
        t_wall=1.0,
        tick=tick,
        models=("wipe@v7",),
        weights=np.ones(1),
        per_model=np.array([per_model]),
        f_measured_tool=np.zeros(3),
        f_mean_tool=np.zeros(3),
        f_sigma_tool=np.ones(3),
        compute_us=50.0,
        references=np.asarray(references, dtype=float),
    ).encode()


def _onset(index: int, tick: int) -> bytes:
    return EpisodeEvent(
        seq=0,
        t_sim=tick * 0.001,
        t_wall=1.0,
        event="disturbance_onset",
        tick=tick,
        scenario="s",
        index=index,
    ).encode()


def _scenario():
    return scenario_from_dict(
        {
            "name": "s",
            "duration_s": 3.0,
            "disturbances": [{"kind": "collision", "at_s": 2.9, "duration_s": 0.1}],
        }
    )


def test_messages_beyond_the_episode_clock_are_rejected_and_never_used():
    streams = EpisodeStreams(_scenario(), dt_s=0.001)
    assert streams.last_tick == 3000
    for k in range(3000):
        streams.add("state", _state(k))
        streams.add("telemetry", _telemetry(k))
    streams.add("state", _state(5, fz=-99.0))  # a lockstep re-send: the first copy is kept
    streams.add("mode", _mode(0, "normal"))
    streams.add("mode", _mode(1500, "adaptive", t_sim=1.499))
    streams.add("episode", _onset(0, 1001))
    forged = [
        ("state", _state(3001, fz=-500.0)),  # a tick after the sim's last
        ("state", _state(7, t_sim=1e9, fz=-500.0)),  # a time after the episode's end
        ("telemetry", _telemetry(10**9, f=1e6)),
        ("mode", _mode(10**12, "recovery", t_sim=1.0)),  # the audit's t = 1e9 s transition
        ("mode", _mode(2000, "recovery", t_sim=1e9)),
        ("status", _status(10**9, 1.0)),
        ("score", _score(3001)),
        ("episode", _onset(0, 10**9)),
        ("episode", _onset(5, 1002)),  # the scenario has no disturbance 5
        ("state", b"\x93\x01garbage"),
    ]
    for name, payload in forged:
        streams.add(name, payload)
    streams.add("mode", _mode(3000, "normal", t_sim=2.999))  # the last tick itself is in
    record = EpisodeRecord.from_streams(streams, _scenario(), "adaptive")
    assert record.rejected_messages == len(forged)
    assert len(record.states) == len(record.telemetry) == 3000
    assert record.states.peak_force_n == 10.0  # neither the re-send's 99 N nor the forged 500 N
    assert record.onsets_s() == {0: 1001 * 0.001}
    assert [(t.effective_tick, t.mode) for t in record.transitions] == [
        (0, "normal"),
        (1500, "adaptive"),
        (3000, "normal"),
    ]
    result = evaluate_record(record)
    assert result["complete"] is True and result["incomplete_reason"] is None
    assert result["rejected_messages"] == len(forged)
    assert result["force_rmse_n"] == 0.0


def test_the_fastest_joint_is_measured_against_its_velocity_limit():
    limits = RobotModel().limits.dq_max
    np.testing.assert_array_equal(urdf_joint_limits(build_urdf(), "velocity"), limits)
    streams = EpisodeStreams(_scenario(), dt_s=0.001)
    for k in range(3000):
        dq = np.zeros(7)
        if k in (100, 101):  # joint 4 beyond its limit for two ticks
            dq[3] = -1.2 * limits[3]
        elif k == 200:
            dq[6] = 0.9 * limits[6]
        streams.add("state", _state(k, dq=dq))
        streams.add("telemetry", _telemetry(k))
    streams.add("state", _state(3001, dq=np.full(7, 100.0)))  # forged: after the episode
    result = evaluate_record(EpisodeRecord.from_streams(streams, _scenario(), "adaptive"))
    assert result["joint_speed_share_max"] == pytest.approx(1.2)
    assert result["joint_speed_over_limit_ticks"] == 2


def test_an_episode_with_nothing_recorded_is_still_evaluated():
    from comply.launcher.detection import Detection

    scenario = _scenario()
    streams = EpisodeStreams(scenario, dt_s=0.001)
    record = EpisodeRecord.from_streams(
        streams,
        scenario,
        "adaptive",
        detection=Detection(detector="force_threshold"),
        complete=False,
        incomplete_reason="sim exited with code -9 before the first tick",
    )
    result = evaluate_record(record)
    json.dumps(result)
    assert result["complete"] is False and "sim exited" in result["incomplete_reason"]
    assert result["samples"] == {"states": 0, "telemetry": 0, "ticks": None}
    assert result["force_rmse_n"] is None and result["peak_contact_force_n"] is None
    assert result["joint_speed_share_max"] is None and result["joint_speed_over_limit_ticks"] == 0
    assert result["predictor"]["scores"] == 0 and result["transitions"] == []
    assert result["events"][0]["detected_s"] is None


def test_a_partial_stream_is_evaluated_up_to_where_it_ran():
    scenario = _scenario()
    streams = EpisodeStreams(scenario, dt_s=0.001)
    for k in range(2500):  # the sim died at 2.5 s; the telemetry of a few ticks was lost
        streams.add("state", _state(k))
        if k % 100:
            streams.add("telemetry", _telemetry(k, f=10.5))
    for k in range(0, 2500, 11):
        streams.add("score", _score(k))
        streams.add("status", _status(k, k * 0.001))
    record = EpisodeRecord.from_streams(streams, scenario, "adaptive")
    result = evaluate_record(record)
    assert result["samples"]["states"] == 2500 and result["samples"]["telemetry"] == 2475
    assert result["force_rmse_n"] == pytest.approx(0.5)
    assert record.scores.count == 228 and record.statuses.min_abnormal_score == -1.0


def test_the_relative_scores_of_normal_wiping_are_reported():
    """How close normal wiping came to the threshold: the supervisor's relative score of the
    scores after the 2-s warm-up and outside the disturbance (2.9 s on) and its recovery."""
    scenario = _scenario()
    streams = EpisodeStreams(scenario, dt_s=0.001)
    special = {506: -11.0, 2200: -3.0, 2948: -11.0}  # warm-up, normal, the collision
    for k in range(0, 3000, 11):
        streams.add("score", _score(k, special.get(k, -0.5), references=[-1.0]))
    streams.add("score", _score(3000, -50.0))  # no references: no relative score
    from comply.launcher.detection import Detection

    record = EpisodeRecord.from_streams(streams, scenario, "adaptive", detection=Detection())
    rel = evaluate_record(record)["predictor"]["relative_score_normal"]
    normal = [k for k in range(0, 3000, 11) if 2000 <= k < 2900]
    assert rel["n"] == len(normal)
    assert rel["min"] == pytest.approx(-2.0) and rel["p50"] == pytest.approx(0.5)


# --------------------------------------------------------------------------- outputs


def test_check_json_path(tmp_path):
    check_json_path(tmp_path / "new.json")  # a new file in a folder that exists
    (tmp_path / "old.json").write_text("x")
    check_json_path(tmp_path / "old.json")
    assert (tmp_path / "old.json").read_text() == "x"  # checking does not truncate
    (tmp_path / "file").write_text("")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere" / "x.json")
    (tmp_path / "to_dir").symlink_to(tmp_path)
    for bad, why in (
        (tmp_path, "is a folder"),
        (tmp_path / "missing" / "e.json", "does not exist"),
        (tmp_path / "file" / "e.json", "not a folder"),
        (tmp_path / "dangling", "does not exist"),
        (tmp_path / "to_dir", "not a regular file"),
        (Path("/dev/null"), "not a regular file"),
    ):
        with pytest.raises(ConfigError, match=why) as info:
            check_json_path(bad)
        assert str(bad) in str(info.value)
    assert not list(tmp_path.glob(".comply-eval-probe-*"))  # the probe files are gone


def test_check_record_dir(tmp_path):
    check_record_dir(tmp_path / "runs" / "deeper", "short")  # created by the recorder later
    assert not (tmp_path / "runs").exists()
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="not a folder"):
        check_record_dir(tmp_path / "file", "short")
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "short").write_text("")  # the run folder is a file
    with pytest.raises(ConfigError, match="not a folder"):
        check_record_dir(tmp_path / "runs", "short")


def _line(prefix: str, value: dict) -> str:
    return f"{prefix} {json.dumps(value)}"


def test_recording_status_from_the_recorders_lines(tmp_path):
    rrd = str(tmp_path / "s" / "recording.rrd")
    ok = {"episode": "s", "path": rrd, "ok": True, "error": None}
    summary = _line("RECORDER", {"recordings": [ok]})
    assert recording_status(["INFO x", summary], rrd, 0) == {"ok": True, "path": rrd, "error": None}
    full = {"episode": "s", "path": rrd, "error": "No space left on device"}
    failed = recording_status([_line("RECORDER_ERROR", full), summary], rrd, 0)
    assert failed == {"ok": False, "path": rrd, "error": "No space left on device"}
    bad = {**ok, "ok": False, "error": "Read-only file system"}
    failed = recording_status([_line("RECORDER", {"recordings": [bad]})], rrd, 0)
    assert failed["ok"] is False and failed["error"] == "Read-only file system"
    killed = recording_status(["INFO recording"], rrd, -9)
    assert killed["ok"] is False and "neither RECORDER_ERROR nor RECORDER" in killed["error"]
    assert "exit code -9" in killed["error"]
    errors_only = recording_status([_line("RECORDER_ERROR", full)], rrd, -9)
    assert errors_only["ok"] is False and "No space left" in errors_only["error"]
    assert "no RECORDER summary" in errors_only["error"]
    none = recording_status([_line("RECORDER", {"recordings": []})], rrd, 0)
    assert none["ok"] is False and "no recording" in none["error"]
    # a recorder from before these lines: exit 0 and the file there
    assert recording_status([], rrd, 0)["ok"] is False
    Path(rrd).parent.mkdir()
    Path(rrd).write_bytes(b"rrd")
    assert recording_status([], rrd, 0)["ok"] is True


# --------------------------------------------------------------------------- processes


def _comply_eval(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "comply", "eval", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )


class Run:
    """A ``comply eval --verbose`` process, its output read as it comes."""

    def __init__(self, *args: str) -> None:
        self.proc = _comply_eval(*args, "--verbose")
        self.lines: list[str] = []
        self.stderr = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._err = threading.Thread(target=self._read_err, daemon=True)
        self._err.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def _read_err(self) -> None:
        self.stderr = self.proc.stderr.read()

    def wait_for(self, text: str, timeout_s: float = 180.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = next((x for x in list(self.lines) if text in x), None)
            if found is not None:
                return found
            assert self.proc.poll() is None, "\n".join(self.lines) + self.stderr
            time.sleep(0.05)
        raise AssertionError(f"no {text!r} within {timeout_s} s:\n" + "\n".join(self.lines))

    def pid_of(self, service: str) -> int:
        return int(self.wait_for(f"[launcher] {service} pid ").split(" pid ")[1])

    def finish(self, timeout_s: float = 120.0) -> tuple[int, dict]:
        code = self.proc.wait(timeout_s)
        self._reader.join(10)
        self._err.join(10)
        start = max(i for i, x in enumerate(self.lines) if x == "{")
        return code, json.loads("\n".join(self.lines[start:]))

    def service_pids(self) -> list[int]:
        return [int(x.split(" pid ")[1]) for x in self.lines if x.startswith("[launcher] ")
                and " pid " in x]  # fmt: skip


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


def _started_episode(tmp_path: Path, *extra: str) -> tuple[Run, Path]:
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT.format(duration=4.0))
    out = tmp_path / "eval.json"
    run = Run(str(scenario), "--detector", "none", "--json", str(out), *extra)
    run.wait_for("[launcher] all alive")
    run.wait_for("episode 'short'")  # the sim's first tick comes right after this line
    time.sleep(1.0)
    return run, out


@pytest.mark.processes
@pytest.mark.parametrize("service", ["sim", "controller", "recorder"])
def test_a_killed_service_still_gives_the_evaluation_marked_incomplete(tmp_path, service):
    extra = ("--record", str(tmp_path / "runs")) if service == "recorder" else ()
    run, out = _started_episode(tmp_path, *extra)
    os.kill(run.pid_of(service), signal.SIGKILL)
    code, printed = run.finish()
    assert code == EXIT_INCOMPLETE, run.stderr
    written = json.loads(out.read_text())
    assert written == printed
    assert written["complete"] is False
    reason = written["incomplete_reason"]
    assert reason.startswith(f"{service} exited with code -9 at t_sim "), reason
    assert 0 < written["samples"]["states"] < 4000  # what ran, not the whole episode
    assert f"incomplete episode: {reason}" in run.stderr
    if service == "recorder":
        rec = written["recording"]
        assert rec["ok"] is False and "exit code -9" in rec["error"], rec
    assert all(_gone(pid) for pid in run.service_pids())


@pytest.mark.processes
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_comply_eval_still_gives_the_evaluation(tmp_path, sig):
    run, out = _started_episode(tmp_path)
    run.proc.send_signal(sig)
    code, printed = run.finish()
    assert code == 128 + sig, run.stderr
    written = json.loads(out.read_text())
    assert written == printed and written["complete"] is False
    assert written["incomplete_reason"].startswith(f"interrupted by {sig.name} at t_sim ")
    assert 0 < written["samples"]["states"] < 4000
    assert all(_gone(pid) for pid in run.service_pids())


@pytest.mark.processes
@pytest.mark.parametrize(
    ("where", "why"),
    [
        ("{tmp}", "is a folder"),
        ("{tmp}/missing/eval.json", "does not exist"),
        ("{tmp}/file/eval.json", "not a folder"),
        ("{tmp}/ro/eval.json", "cannot write"),
    ],
)
def test_an_unwritable_json_is_refused_before_any_service_starts(tmp_path, where, why):
    if "ro" in where:
        if os.geteuid() == 0:
            pytest.skip("root writes into a read-only folder")
        (tmp_path / "ro").mkdir(mode=0o555)
    (tmp_path / "file").write_text("")
    path = where.replace("{tmp}", str(tmp_path))
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT.format(duration=600.0))  # it would run for half an hour
    t0 = time.monotonic()
    proc = _comply_eval(str(scenario), "--detector", "none", "--json", path, "--verbose")
    stdout, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 10.0
    assert proc.returncode == 2, stderr
    assert f"--json {path}" in stderr and why in stderr, stderr
    assert "[launcher]" not in stdout  # nothing was started


@pytest.mark.processes
def test_an_unwritable_record_folder_is_refused_before_any_service_starts(tmp_path):
    (tmp_path / "file").write_text("")
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT.format(duration=600.0))
    t0 = time.monotonic()
    proc = _comply_eval(str(scenario), "--detector", "none", "--record", str(tmp_path / "file"))
    stdout, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 10.0
    assert proc.returncode == 2 and f"--record {tmp_path / 'file'}" in stderr, stderr
    assert stdout == ""


def test_an_episode_passes_its_config_file_to_every_service() -> None:
    from comply.launcher.detection import Detection
    from comply.launcher.episode import episode_services

    plain = episode_services(FLAT, "adaptive", Detection())
    assert all("--config" not in args for args in plain.values())
    panda = str(REPO / "deploy" / "robots" / "panda.toml")  # the scenario's arm, for the models
    for name in ("controller", "predictor"):
        assert plain[name][plain[name].index("--description") + 1] == panda
    given = episode_services(FLAT, "adaptive", Detection(), config_file="comply.toml")
    assert set(given) == {"sim", "controller", "supervisor", "predictor"}
    for args in given.values():
        i = args.index("--config")
        assert args[i + 1] == str(Path("comply.toml").resolve())  # the services' cwd may differ
    i = plain["predictor"].index("--score-samples")
    assert plain["predictor"][i + 1] == "1" and "--reference-offset" not in plain["supervisor"]
    # The force_threshold baseline: |F − F_d| over its threshold, no tolerance beyond it.
    base = episode_services(FLAT, "adaptive", Detection(detector="force_threshold"))
    i = base["supervisor"].index("--reference-offset")
    assert float(base["supervisor"][i + 1]) == 0.0


def test_a_threshold_given_with_a_rate_is_taken_as_calibrated_for_it() -> None:
    import argparse

    from comply.launcher.detection import Detection
    from comply.launcher.episode import episode_services
    from services.supervisor.service import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    # The schedule alone: the default θ, calibrated for every 11 ticks, and a warning of it.
    rate_only = episode_services(FLAT, "adaptive", Detection(score_every_ticks=33))
    assert "--score-every-ticks" not in rate_only["supervisor"]
    args = parser.parse_args(rate_only["supervisor"])
    assert "every 33 ticks" in period_warning(33, config_from_args(args).detector)
    # Schedule and threshold: the threshold is for that schedule, so no warning.
    both = episode_services(FLAT, "adaptive", Detection(score_every_ticks=33, threshold=-0.01))
    detector = config_from_args(parser.parse_args(both["supervisor"])).detector
    assert detector.threshold == -0.01
    assert detector.score_every_ticks == 33
    assert period_warning(33, detector) == ""
