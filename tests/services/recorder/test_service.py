"""The recorder: mapping and recording ids as plain functions; a real episode recorded by the
recorder as its own process, read back from the .rrd file."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.keys import Keys
from common.messages import EpisodeEvent, Mode, Reason, Score, State, Status, Telemetry, batch_rows
from common.robot import Q_READY
from common.transport import free_port
from comply.launcher.episode import Tap
from comply.launcher.launcher import LaunchPlan, run
from services.recorder.mapping import (
    JOINTS,
    MAPPINGS,
    STATE_VECTORS,
    TELEMETRY_SCALARS,
    TELEMETRY_VECTORS,
    MapContext,
    keep_new,
    map_generic,
)
from services.recorder.readback import has_blueprint, read_tracks, recording_ids, row_counts
from services.recorder.recording_id import recording_id, resolve_recording, wall_stamp
from tests.support.paths import REPO

DT = 0.001

SCENARIO = """
name = "recorded"
duration_s = {duration}
seed = 0
mode = "lockstep"
[surface]
shape = "flat"
[task]
force_n = 10.0
[[disturbances]]
kind = "collision"
at_s = {at}
duration_s = 0.4
size_m = 0.04
lead_s = 0.3
"""

JUNK_KEY = "comply/panda/test/junk"


# --------------------------------------------------------------------------- plain functions


def _state(tick: int) -> State:
    z = np.zeros(7)
    return State(
        seq=tick,
        t_sim=tick * DT,
        t_wall=1.0,
        tick=tick,
        q=Q_READY,
        dq=z,
        tau_measured=z,
        p_world_tool=[0.5, 0.0, 0.2],
        quat_world_tool=[0.0, 1.0, 0.0, 0.0],
        v_world_tool=np.zeros(6),
        wrench_tool=[0.0, 0.0, -10.0, 0.0, 0.0, 0.0],
        contact=True,
        held=False,
    )


def _telemetry(tick: int, mode: str) -> Telemetry:
    z3, z6, z7 = np.zeros(3), np.zeros(6), np.zeros(7)
    return Telemetry(
        seq=tick,
        t_sim=tick * DT,
        t_wall=1.0,
        tick=tick,
        mode=mode,
        phase=0.0,
        f_target_n=10.0,
        f_measured_n=9.0,
        n_target_world=[0.0, 0.0, 1.0],
        v_tool=z6,
        wrench_tool=z6,
        p_ref_world=z3,
        p_path_world=z3,
        pose_error=z6,
        stiffness_scale=0.5,
        k_trans_n_per_m=1000.0,
        kp_force=0.03,
        friction_mu=0.5,
        tau_computed=z7,
        tau_applied=z7,
        compute_us=100.0,
        q=z7,
        dq=z7,
        tau_measured=z7,
    )


def _by_entity(batches) -> dict:
    return {b.entity: b for b in batches if hasattr(b, "t_s")}


def test_repeated_states_are_dropped_and_counted():
    ctx = MapContext()
    msgs = [_state(0), _state(0), _state(1), _state(1), _state(2)]
    kept = keep_new(MAPPINGS["state"], msgs, ctx)
    assert [m.tick for m in kept] == [0, 1, 2]
    assert ctx.repeats["state"] == 2
    assert keep_new(MAPPINGS["state"], [_state(2), _state(3)], ctx)[0].tick == 3


def test_state_mapping_logs_every_field_on_both_timelines():
    ctx = MapContext()
    out = _by_entity(MAPPINGS["state"].fn([_state(k) for k in range(66)], ctx))
    for entity, _, names in STATE_VECTORS:
        width = 7 if names is JOINTS else len(names)  # the Panda's joints of the names
        assert out[entity].values.shape == (66, width)
        np.testing.assert_array_equal(out[entity].tick, np.arange(66))
        np.testing.assert_allclose(out[entity].t_s, np.arange(66) * DT)
    assert out["/state/contact"].values.tolist() == [1.0] * 66
    # The scene is decimated: 30 Hz at 1 kHz is every 33rd tick.
    assert out["/world/tool/force"].tick.tolist() == [0, 33]
    np.testing.assert_allclose(out["/world/tool/force"].vectors[0], [0.0, 0.0, 0.1], atol=1e-12)


def test_mode_transitions_become_a_state_track_with_markers():
    ctx = MapContext()
    msgs = [_telemetry(k, "normal" if k < 3 else "adaptive") for k in range(6)]
    out = _by_entity(MAPPINGS["telemetry"].fn(msgs, ctx))
    assert out["/control/mode"].states == ("normal", "adaptive")
    assert out["/control/mode"].tick.tolist() == [0, 3]
    assert out["/control/mode_marker"].values.tolist() == [0.5, 0.5]
    for entity, _ in TELEMETRY_SCALARS:
        assert len(out[entity]) == 6
    for entity, _, names in TELEMETRY_VECTORS:
        width = 7 if names is JOINTS else len(names)
        assert out[entity].values.shape == (6, width)
    more = _by_entity(MAPPINGS["telemetry"].fn([_telemetry(6, "adaptive")], ctx))
    assert "/control/mode" not in more  # no transition, no row


def test_score_maps_per_model_and_the_fig7_force_band():
    score = Score(
        seq=0,
        t_sim=1.0,
        t_wall=1.0,
        tick=1000,
        models=("normal@1", "recovery@2"),
        weights=[0.25, 0.75],
        per_model=[-10.0, -30.0],
        f_measured_tool=[0.0, 0.0, -10.0],
        f_mean_tool=[0.0, 0.0, -9.0],
        f_sigma_tool=[0.1, 0.1, 0.5],
        compute_us=5.0,
        references=[-9.0, -28.0],
    )
    out = _by_entity(MAPPINGS["score"].fn([score], MapContext()))
    assert out["/predictor/score/normal_1"].values.tolist() == [-10.0]
    assert out["/predictor/score/recovery_2"].values.tolist() == [-30.0]
    assert out["/predictor/weight/recovery_2"].values.tolist() == [0.75]
    # The sum rule the supervisor decides on: log Σ (w / max w) exp(ℓ − r), and NaN for a
    # score whose models carry no reference.
    relative = math.log(math.exp(-10.0 + 9.0) / 3 + math.exp(-30.0 + 28.0))
    assert out["/predictor/score/relative"].values.tolist() == pytest.approx([relative])
    bare = dataclasses.replace(score, references=np.zeros(0))
    out_bare = _by_entity(MAPPINGS["score"].fn([bare], MapContext()))
    assert math.isnan(out_bare["/predictor/score/relative"].values[0])
    # The pressing force along the tool's z: −f_z, and the band mean ± 3σ.
    assert out["/predictor/force/measured"].values.tolist() == [10.0]
    assert out["/predictor/force/mean"].values.tolist() == [9.0]
    assert out["/predictor/force/upper_3sigma"].values.tolist() == [10.5]
    assert out["/predictor/force/lower_3sigma"].values.tolist() == [7.5]


def test_status_reference_is_a_gap_while_not_detecting_and_repeats_are_dropped():
    def status(tick, detecting, cause):
        return Status(
            seq=tick,
            t_sim=tick * DT,
            t_wall=1.0,
            tick=tick,
            mode="normal",
            score=-3.0,
            reference=-5.0,
            abnormal_score=-1.0,
            threshold=-100.0,
            detecting=detecting,
            failsafe=False,
            cause=cause,
        )

    ctx = MapContext()
    sent = [status(1, False, "a"), status(1, False, "a"), status(2, True, "b")]
    msgs = keep_new(MAPPINGS["status"], sent, ctx)
    assert len(msgs) == 2 and ctx.repeats["status"] == 1
    out = _by_entity(MAPPINGS["status"].fn(msgs, ctx))
    reference = out["/supervisor/reference"].values
    assert math.isnan(reference[0]) and reference[1] == -5.0
    assert out["/supervisor/score"].values.tolist() == [-3.0, -3.0]
    assert out["/supervisor/threshold"].values.tolist() == [-100.0, -100.0]
    assert len(out["/supervisor/log"]) == 2  # one line per cause change


def test_supervisor_mode_sits_at_its_effective_tick():
    m = Mode(seq=0, t_sim=0.5, t_wall=1.0, mode="adaptive", effective_tick=1234, cause="x")
    out = _by_entity(MAPPINGS["mode"].fn([m], MapContext()))
    assert out["/supervisor/mode"].states == ("adaptive",)
    assert out["/supervisor/mode"].tick.tolist() == [1234]
    assert out["/supervisor/mode"].t_s.tolist() == [pytest.approx(1.234)]


def test_a_type_without_mapping_is_logged_field_by_field():
    m = Mode(seq=0, t_sim=0.25, t_wall=1.0, mode="adaptive", effective_tick=3, cause="x")
    out = _by_entity(map_generic([m], MapContext()))
    assert out["/mode/effective_tick"].values.tolist() == [3.0]
    assert out["/mode/mode"].texts == ("mode: adaptive",)
    assert out["/mode/mode"].tick.tolist() == [250]  # no tick field: round(t_sim / dt)


def test_recording_id_is_the_same_for_the_same_start_event():
    t = 1797091749.0660381
    assert recording_id("demo", t) == recording_id("demo", t) == "demo-20261212T160909.066Z"
    assert recording_id("a b/c", t).startswith("a_b_c-")
    assert wall_stamp(t + 0.001) != wall_stamp(t)


def test_resolve_recording_names_what_it_looked_for(tmp_path):
    from common.errors import ConfigError

    (tmp_path / "r1").mkdir()
    (tmp_path / "r1" / "recording.rrd").write_bytes(b"")
    assert resolve_recording("r1", tmp_path) == tmp_path / "r1" / "recording.rrd"
    with pytest.raises(ConfigError, match="nope"):
        resolve_recording("nope", tmp_path)


# --------------------------------------------------------------------------- a real episode


@dataclass
class Recorded:
    """One episode run with the recorder as a process, and what the test saw on the wire."""

    rrd: Path
    summary: dict
    start: EpisodeEvent
    state_ticks: set[int]
    telemetry_ticks: set[int]
    junk_sent: int
    n_ticks: int


def _junk_payloads() -> list[bytes]:
    good = _state(0).encode()
    return [b"\x93\x01garbage", good[:-5], good.replace(b"\xa1v\x01", b"\xa1v\x02", 1)]


def record_episode(tmp: Path, duration_s: float = 2.0, at_s: float = 1.2) -> Recorded:
    """Run a lockstep episode with sim, controller, supervisor and recorder as processes."""
    scenario = tmp / "recorded.toml"
    scenario.write_text(SCENARIO.format(duration=duration_s, at=at_s))
    runs = tmp / "runs"
    tap = Tap(Keys())  # the router the services connect to, recording what they publish
    junk_pub = tap.session.declare_publisher(JUNK_KEY)
    plan = LaunchPlan(
        port=tap.port,
        services={
            "sim": ["--scenario", str(scenario), "--await", "controller,supervisor,recorder"],
            "controller": [],
            "supervisor": ["--scenario", str(scenario)],
            "recorder": ["--out", str(runs), "--scenario", str(scenario)],
        },
        start_router=False,
        auth=tap.auth,
        start_timeout_s=180.0,  # every service imports torch & co.: slow on a loaded machine
    )
    stop = threading.Event()
    sent = [0]

    def publish_junk() -> None:
        payloads = _junk_payloads()
        while not stop.wait(0.05):
            junk_pub.put(payloads[sent[0] % len(payloads)])
            sent[0] += 1

    junk = threading.Thread(target=publish_junk, daemon=True)
    junk.start()
    try:
        code, launcher = run(plan, out=io.StringIO())
        assert code == 0, "\n".join(launcher.lines_of("sim") + launcher.lines_of("recorder"))
    finally:
        stop.set()
        junk.join()
        tap.close()
    log = "\n".join(launcher.lines_of("recorder"))
    rrd = runs / "recorded" / "recording.rrd"
    assert rrd.is_file(), log
    summary = json.loads((rrd.parent / "recording.json").read_text())
    starts = [e for p in tap.payloads["episode"] if (e := EpisodeEvent.decode(p)).event == "start"]
    return Recorded(
        rrd=rrd,
        summary=summary,
        start=starts[0],
        state_ticks={State.decode(p).tick for p in tap.payloads["state"]},
        telemetry_ticks={
            Telemetry.decode(p).tick for b in tap.payloads["telemetry"] for p in batch_rows(b)
        },
        junk_sent=sent[0],
        n_ticks=round(duration_s / DT),
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    return record_episode(tmp_path_factory.mktemp("recorder"))


@pytest.mark.processes
def test_rerun_verifies_the_file(recorded):
    from services.recorder.viewer import rerun_binary

    proc = subprocess.run(
        [str(rerun_binary()), "rrd", "verify", str(recorded.rrd)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not (recorded.rrd.parent / "recording.rrd.part").exists()


@pytest.mark.processes
def test_every_state_and_telemetry_signal_has_every_tick(recorded):
    n = recorded.n_ticks
    assert recorded.state_ticks == set(range(n))  # what the sim published
    tracks = read_tracks(recorded.rrd)
    state_entities = [e for e, _, _ in STATE_VECTORS] + ["/state/contact", "/state/held"]
    telemetry_entities = [e for e, _ in TELEMETRY_SCALARS] + [e for e, _, _ in TELEMETRY_VECTORS]
    for entity in [*state_entities, "/command/tau"]:
        t = tracks[entity]
        assert t.tick.tolist() == list(range(n)), entity  # no drop, no repeat, in order
        np.testing.assert_allclose(t.t_s, np.arange(n) * DT, atol=1e-9)
    for entity in telemetry_entities:
        assert set(tracks[entity].tick.tolist()) == recorded.telemetry_ticks, entity
        assert len(tracks[entity]) == len(recorded.telemetry_ticks), entity
    assert len(recorded.telemetry_ticks) >= n - 1  # the controller answered (nearly) every tick
    assert recorded.summary["messages"]["state"] == n
    assert recorded.summary["seq_gaps"] == {}
    assert recorded.summary["mapping_errors"] == {}


@pytest.mark.processes
def test_the_file_holds_every_row_the_recorder_sent(recorded):
    counts = row_counts(recorded.rrd)
    assert counts == recorded.summary["rows"]
    every = 33  # 30 Hz scene at 1 kHz
    n_frames = len(range(0, recorded.n_ticks, every))
    for link in (*(f"panda_link{i}" for i in range(8)), "ft_body", "tool_body"):
        assert counts[f"/world/robot/{link}"] == n_frames, link
    assert counts["/world/tool/force"] == n_frames


@pytest.mark.processes
def test_episode_events_modes_and_the_obstacle_are_recorded(recorded):
    tracks = read_tracks(recorded.rrd)
    events = tracks["/episode/events#text"].values
    assert events[0] == "start"
    assert any(e.startswith("disturbance_start collision") for e in events)
    assert any(e.startswith("disturbance_end collision") for e in events)
    assert events[-1] == "end completed"
    lane = tracks["/episode/disturbance/0#state"]
    assert lane.values[0] == "collision" and lane.values[-1] == ""
    assert abs(lane.tick[0] - round(1.2 / DT)) <= 1  # the sim stamps the tick after its step
    assert tracks["/control/mode#state"].values[0] == "normal"
    assert tracks["/supervisor/mode#state"].values[0] == "normal"
    counts = row_counts(recorded.rrd)
    assert counts["/world/obstacles/0"] == 2  # appears, is cleared


@pytest.mark.processes
def test_one_recording_id_derived_from_the_start_and_a_blueprint(recorded):
    expected = recording_id(recorded.start.scenario, recorded.start.t_wall)
    assert recording_ids(recorded.rrd) == [("comply", expected)]
    assert recorded.summary["recording_id"] == expected
    assert has_blueprint(recorded.rrd)


@pytest.mark.processes
def test_malformed_payloads_are_counted_and_recording_goes_on(recorded):
    rejected = recorded.summary["rejected_by_key"].get(JUNK_KEY, 0)
    assert recorded.junk_sent > 0
    assert 1 <= rejected <= recorded.junk_sent
    reasons = recorded.summary["decode"]["rejected"]
    assert set(reasons) <= {"malformed", "truncated", "version", "trailing"}
    assert recorded.summary["end"] == "completed"


@pytest.mark.processes
def test_comply_plot_writes_the_panels(recorded, tmp_path):
    from argparse import Namespace

    from comply.plot import main

    args = Namespace(
        run=[str(recorded.rrd)], runs="runs", out=str(tmp_path), compare=None, labels=None
    )
    assert main(args) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"force.png", "adaptation.png", "stiffness.png", "modes.png", "overview.png"} <= names
    assert (tmp_path / "overview.png").stat().st_size > 10_000


def test_recorder_cli_lists_its_options():
    proc = subprocess.run(
        [sys.executable, "-m", "services", "recorder", "--help"],
        capture_output=True,
        text=True,
        timeout=300,  # the comply parser imports every service (torch & co.): slow when busy
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    for option in ("--out", "--recording-id", "--connect", "--spawn", "--scenario"):
        assert option in proc.stdout


def test_recordings_from_two_processes_merge_into_one(tmp_path):
    """Two sinks (two machines) with the id of the same start event merge into one recording."""
    from services.recorder.batches import Scalars
    from services.recorder.sink import RecordingSink
    from services.recorder.viewer import rerun_binary

    rid = recording_id("demo", 1797091749.066)
    for name in ("a", "b"):
        sink = RecordingSink(rid, tmp_path / f"{name}.rrd")
        t = np.arange(5) * DT
        sink.send(Scalars(f"/{name}/x", t, np.arange(5), np.ones(5)))
        sink.close()
    merged = tmp_path / "merged.rrd"
    proc = subprocess.run(
        [
            str(rerun_binary()),
            "rrd",
            "merge",
            "-o",
            str(merged),
            *(str(tmp_path / f"{n}.rrd") for n in "ab"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert recording_ids(merged) == [("comply", rid)]
    assert {"/a/x", "/b/x"} <= set(read_tracks(merged))


@pytest.mark.processes
def test_the_web_viewer_copy_keeps_every_row_and_the_blueprint(recorded, tmp_path):
    from services.recorder.viewer import optimize_rrd

    served = optimize_rrd(recorded.rrd, tmp_path / "served.rrd")
    assert row_counts(served) == row_counts(recorded.rrd)
    assert has_blueprint(served)
    assert recording_ids(served) == recording_ids(recorded.rrd)
    assert served.stat().st_size < recorded.rrd.stat().st_size


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server's saved stream
def test_connect_streams_the_same_rows_to_a_viewer(tmp_path):
    """``--connect URL``: a gRPC sink beside the file; a headless rerun server saves what comes."""
    from services.recorder.batches import Scalars, Texts
    from services.recorder.sink import RecordingSink
    from services.recorder.viewer import rerun_binary, stop_server, wait_listening

    port = free_port()
    saved = tmp_path / "received.rrd"
    cmd = [str(rerun_binary()), "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)]
    server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_listening(port, server, 30.0, "the rerun server")
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        sink = RecordingSink("connect-test", tmp_path / "file.rrd", grpc_url=url)
        t, k = np.arange(50) * DT, np.arange(50)
        sink.send_all([Scalars("/x", t, k, np.ones(50)), Texts("/log", t[:2], k[:2], ("a", "b"))])
        sink.close()
        time.sleep(0.5)
    finally:
        stop_server(server)
    assert row_counts(saved) == row_counts(tmp_path / "file.rrd") == {"/x": 50, "/log": 2}
    assert recording_ids(saved) == [("comply", "connect-test")]


class FakeSink:
    """Stands in for the Rerun sink: keeps what it is sent, writes an empty file on close."""

    def __init__(self, rid, path, name, properties, start_wall_s) -> None:
        self.recording_id, self.path, self.items = rid, Path(path), []
        self.rows: dict[str, int] = {}

    def send_all(self, items) -> None:
        for item in items:
            self.items.append(item)
            if hasattr(item, "t_s"):
                self.rows[item.entity] = self.rows.get(item.entity, 0) + len(item)

    def close(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_bytes(b"")


def _recorder(tmp_path, **kw):
    import logging

    from services.recorder.config import RecorderConfig
    from services.recorder.service import Recorder

    sinks: list[FakeSink] = []

    def open_sink(*args):
        sinks.append(FakeSink(*args))
        return sinks[-1]

    config = RecorderConfig(out_dir=tmp_path, late_start_s=1.0, **kw)
    return Recorder(config, open_sink, logging.getLogger("test")), sinks


def _event(event: str, tick: int, t_wall: float = 100.0) -> bytes:
    return EpisodeEvent(
        seq=tick, t_sim=tick * DT, t_wall=t_wall, event=event, tick=tick, scenario="ep"
    ).encode()


def test_an_episode_opens_at_start_and_closes_after_the_end(tmp_path):
    rec, sinks = _recorder(tmp_path)
    rec.handle("k", _state(0).encode(), 0.0)  # before the start: kept, recorded with it
    rec.handle("k", _event("start", 0), 0.0)
    assert sinks[0].recording_id == recording_id("ep", 100.0)
    for k in range(1, 5):
        rec.handle("k", _state(k).encode(), 0.01 * k)
    rec.handle("k", b"\x00junk", 0.05)
    rec.handle("k", _event("end", 5), 0.06)
    rec.poll(0.1)
    assert rec.episode is not None  # lingers for late samples
    rec.handle("k", _state(5).encode(), 0.2)
    rec.poll(0.7)
    assert rec.episode is None
    summary = json.loads((tmp_path / "ep" / "recording.json").read_text())
    assert summary["messages"]["state"] == 6 and summary["end"] == "end"  # (no detail given)
    assert summary["rejected_by_key"] == {"k": 1}
    assert sinks[0].rows["/state/q"] == 6
    assert (tmp_path / "ep" / "recording.rrd").is_file()
    assert not (tmp_path / "ep" / "recording.rrd.part").exists()


def test_a_far_future_tick_never_lands_on_the_timeline(tmp_path):
    rec, sinks = _recorder(tmp_path)
    rec.handle("k", _event("start", 0), 0.0)
    for k in range(1, 4):
        rec.handle("k", _state(k).encode(), 0.01 * k)
    forged = Mode(seq=0, t_sim=0.0, t_wall=0.0, mode="adaptive", effective_tick=2**53)
    rec.handle("m", forged.encode(), 0.05)
    rec.handle("s", _state(2**53).encode(), 0.05)
    rec.handle("k", _state(4).encode(), 0.06)  # the bridge's own clock goes on
    assert rec.stats.rejected[Reason.FUTURE] == 2
    rec.handle("k", _event("end", 5), 0.07)
    rec.poll(1.0)
    summary = json.loads((tmp_path / "ep" / "recording.json").read_text())
    assert summary["messages"]["state"] == 4 and "mode" not in summary["messages"]
    assert sinks[0].rows["/state/q"] == 4


def test_a_late_recorder_records_without_a_start(tmp_path):
    rec, sinks = _recorder(tmp_path)
    for k in range(100, 103):
        rec.handle("k", _state(k).encode(), 0.5 * (k - 100))
        rec.poll(0.5 * (k - 100))
    assert len(sinks) == 1 and sinks[0].recording_id.startswith("late-")
    rec.close_episode("stopped")
    assert sinks[0].rows["/state/q"] == 3
