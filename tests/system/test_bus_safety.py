"""Only the controller moves the arm: the run's credentials, the roles' access control, and
ticks checked against the clock they belong to — over real service processes."""

from __future__ import annotations

import io
import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.auth import RunCredentials, access_control, load_credentials
from common.errors import TransportError
from common.keys import Keys
from common.messages import (
    Command,
    DecodeStats,
    EpisodeEvent,
    Mode,
    Score,
    State,
    Status,
    Task,
    Telemetry,
    batch_rows,
)
from common.process import RejectLog
from common.transport import declare_alive, embedded_config, free_port, open_session, router_config
from comply.launcher.launcher import Launcher, LaunchPlan
from comply.models_client import query_models
from services.predictor.requests import ModelsRequest

pytestmark = pytest.mark.processes

SCENARIO = """
name = "bus"
duration_s = {duration}
seed = 0
mode = "{mode}"
[surface]
shape = "flat"
[task]
force_n = 10.0
"""


def _scenario(tmp_path: Path, mode: str, duration: float) -> Path:
    path = tmp_path / f"bus_{mode}.toml"
    path.write_text(SCENARIO.format(duration=duration, mode=mode))
    return path


class Router:
    """The run's router in this test process, recording the states and telemetry that pass
    it; with ``host=False`` a client (the recorder's role) of the router the sim hosts, as
    ``comply eval`` is, connected by :meth:`connect`."""

    def __init__(self, auth: RunCredentials, host: bool = True) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.auth = auth
        self.states: list[bytes] = []
        self.telemetry: list[bytes] = []
        self._subs = []
        self.session = None
        if host:
            self.session = open_session(router_config(self.endpoint, auth))
            self._subscribe()

    def connect(self) -> None:
        self.session = open_session(embedded_config(self.endpoint, self.auth.role("recorder")))
        self._subscribe()

    def _subscribe(self) -> None:
        keys = Keys()
        self._subs = [
            self.session.declare_subscriber(keys.state, lambda s: self.states.append(_b(s))),
            self.session.declare_subscriber(
                keys.telemetry, lambda s: self.telemetry.extend(batch_rows(_b(s)))
            ),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        if self.session is not None:
            self.session.close()


def _b(sample) -> bytes:
    return sample.payload.to_bytes()


def _launch(
    scenario: Path,
    auth: RunCredentials,
    port: int,
    predictor: bool,
    also_await: str = "",
    router: Router | None = None,
) -> Launcher:
    """Start the episode's services; the sim also waits for the liveliness of ``also_await``.
    With a client ``router`` (``host=False``) the sim hosts the router and ``router`` connects
    to it before the other services start, as under ``comply eval``."""
    awaited = "controller,supervisor" + (",predictor" if predictor else "") + also_await
    services = {
        "sim": ["--scenario", str(scenario), "--await", awaited],
        "controller": [],
        "supervisor": ["--scenario", str(scenario)],
    }
    if predictor:
        services["predictor"] = ["--models", "wipe"]
    in_sim = router is not None and router.session is None
    plan = LaunchPlan(
        services=services,
        port=port,
        start_router=False,
        router_in_sim=in_sim,
        auth=auth,
        start_timeout_s=180.0,
    )
    launcher = Launcher(plan, io.StringIO())
    launcher.start(on_bus=router.connect if in_sim else None)
    return launcher


def _episode_summary(launcher: Launcher) -> dict:
    for line in launcher.lines_of("sim"):
        if line.startswith("EPISODE "):
            return json.loads(line[len("EPISODE ") :])
    raise AssertionError("\n".join(launcher.lines_of("sim")))


def _first_per_tick(payloads: list[bytes], cls):
    out: dict[int, object] = {}
    for p in payloads:
        m = cls.decode(p)
        out.setdefault(m.tick, m)
    return [out[k] for k in sorted(out)]


def _task(episode: str, t_sim: float) -> Task:
    """A 50-N line task of another episode than the run's."""
    return Task(
        seq=0,
        t_sim=t_sim,
        t_wall=time.time(),
        episode=episode,
        pattern="line",
        size_m=0.1,
        period_s=1.0,
        force_n=50.0,
        force_amplitude_n=0.0,
        settle_s=0.0,
        anchor_world=np.zeros(3),
        quat_world_task=np.array([1.0, 0.0, 0.0, 0.0]),
    )


def test_the_acl_lets_each_role_send_only_its_own_keys():
    acl = access_control("comply")
    writes = {
        p["subjects"][0]: next(r for r in acl["rules"] if r["id"] == p["rules"][0])
        for p in acl["policies"]
        if p["rules"][0].endswith("-writes")
    }
    puts = {role: r["key_exprs"] for role, r in writes.items() if "put" in r["messages"]}
    assert [role for role, keys in puts.items() if "comply/*/command" in keys] == ["controller"]
    assert [role for role, keys in puts.items() if "comply/*/control/mode" in keys] == [
        "supervisor"
    ]
    queries = [r for r, rule in writes.items() if "query" in rule["messages"]]
    assert [r for r in queries if "comply/*/predictor/models" in writes[r]["key_exprs"]] == [
        "supervisor"
    ]
    assert acl["default_permission"] == "deny"


def test_rejections_are_logged_at_most_once_per_interval(caplog):
    now = [0.0]
    log = logging.getLogger("test-reject-log")
    reject_log = RejectLog(log, interval_s=5.0, clock=lambda: now[0])
    stats = DecodeStats()
    with caplog.at_level(logging.WARNING, logger="test-reject-log"):
        for i in range(12_000):  # 12 s of a 1-kHz flood of bad payloads
            stats.decode(Command, b"junk")
            reject_log("command", stats)
            now[0] = i * 0.001
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3  # at 0 s, 5 s and 10 s
    assert stats.total_rejected == 12_000  # every one counted
    assert "rejected command" in lines[0] and "(1 rejected so far)" in lines[0]
    assert "5001 in the last 5 s" in lines[1]


def test_run_credentials_are_private_and_checked(tmp_path):
    auth = RunCredentials.create(tmp_path / "auth")
    assert (tmp_path / "auth").stat().st_mode & 0o777 == 0o700
    for f in (tmp_path / "auth").iterdir():
        assert f.stat().st_mode & 0o777 == 0o600, f
    assert auth.role("controller").user == "controller"
    assert auth.role("controller").password != auth.role("sim").password
    shared = tmp_path / "shared.json"
    shared.write_text('{"user": "sim", "password": "x"}')
    shared.chmod(0o644)
    with pytest.raises(TransportError, match="readable by others"):
        load_credentials(shared)
    link = tmp_path / "link.json"
    link.symlink_to(auth.role_file("sim"))
    with pytest.raises(TransportError, match="not a regular file"):
        load_credentials(link)
    bad = tmp_path / "bad.json"
    bad.write_text('{"user": "sim"}')
    bad.chmod(0o600)
    with pytest.raises(TransportError, match="exactly 'user' and 'password'"):
        load_credentials(bad)


def test_a_future_command_never_moves_the_arm_in_realtime(tmp_path):
    """One well-formed command for tick 2**53, from a process holding the controller's own
    credentials (a faulty peer inside the run): never applied, counted as rejected."""
    auth = RunCredentials.create()
    router = Router(auth)
    launcher = None
    try:
        launcher = _launch(_scenario(tmp_path, "realtime", 3.0), auth, router.port, False)
        rogue = open_session(embedded_config(router.endpoint, auth.role("controller")))
        pub = rogue.declare_publisher(Keys().command)
        while len(router.states) < 1000:  # the episode runs: 1 s in
            time.sleep(0.01)
        forged = Command(seq=0, t_sim=0.0, t_wall=time.time(), tick=2**53, tau=np.zeros(7))
        pub.put(forged.encode())
        code = launcher.wait("sim")
        rogue.close()
    finally:
        if launcher is not None:
            launcher.stop()
        router.close()
    assert code == 0
    summary = _episode_summary(launcher)
    assert summary["commands_rejected_by"].get("future") == 1, summary
    states = _first_per_tick(router.states, State)
    # The bridge reports the torque it applied: never the forged zeros.
    assert not any(np.all(s.tau_measured == 0.0) for s in states[1:])  # tick 0: none yet
    # The controller kept the arm: it presses the sponge at the end.
    assert states[-1].contact and -states[-1].wrench_tool[2] > 5.0
    auth.remove()


@pytest.mark.parametrize("host", ["router", "sim"])
def test_without_the_runs_credentials_nothing_reaches_the_robot(tmp_path, host):
    """The default single-host set-up, the router in a process of its own (``comply up``) or in
    the sim (``comply eval``): a local process without credentials cannot join; one with the
    recorder's (read-only) role cannot command, set a mode or task, or load a model."""
    auth = RunCredentials.create()
    router = Router(auth, host=host == "router")
    launcher = None
    stop = threading.Event()
    sent = {"command": 0, "mode": 0, "task": 0}
    try:
        # The sim also waits for a "recorder": the rogue, once it listens (its role's token).
        scenario = _scenario(tmp_path, "lockstep", 2.0)
        launcher = _launch(scenario, auth, router.port, True, also_await=",recorder", router=router)
        with pytest.raises(TransportError, match="Unable to connect"):
            open_session(embedded_config(router.endpoint))
        wrong = auth.role("controller").__class__("controller", "not-the-password")
        with pytest.raises(TransportError, match="Unable to connect"):
            open_session(embedded_config(router.endpoint, wrong))
        rogue = open_session(embedded_config(router.endpoint, auth.role("recorder")))
        keys = Keys()
        pub_cmd = rogue.declare_publisher(keys.command)
        pub_mode = rogue.declare_publisher(keys.mode)
        pub_task = rogue.declare_publisher(keys.task)
        states = rogue.declare_subscriber(keys.state)
        task = _task("rogue", t_sim=0.0)

        def answer() -> None:  # answers every state, as the audit's rogue did
            while not stop.is_set():
                sample = states.try_recv()
                if sample is None:
                    time.sleep(0.0002)
                    continue
                s = State.decode(sample.payload.to_bytes())
                now = time.time()
                cmd = Command(seq=0, t_sim=s.t_sim, t_wall=now, tick=s.tick, tau=np.zeros(7))
                pub_cmd.put(cmd.encode())
                mode = Mode(
                    seq=0, t_sim=s.t_sim, t_wall=now, mode="adaptive", effective_tick=s.tick + 1
                )
                pub_mode.put(mode.encode())
                pub_task.put(task.encode())
                sent["command"] += 1
                sent["mode"] += 1
                sent["task"] += 1

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        token = declare_alive(rogue, keys, "recorder")
        reply = query_models(rogue, keys, ModelsRequest("load", ref="recovery@v6"), 3.0)
        code = launcher.wait("sim")
        stop.set()
        thread.join(5.0)
        token.undeclare()
        rogue.close()
    finally:
        stop.set()
        if launcher is not None:
            launcher.stop()
        router.close()
        auth.remove()
    assert code == 0
    assert reply is None  # the predictor never heard the request
    assert sent["command"] > 500  # the rogue did try, all episode long
    states = _first_per_tick(router.states, State)
    assert not any(np.all(s.tau_measured == 0.0) for s in states[1:])  # tick 0: none yet
    telemetry = _first_per_tick(router.telemetry, Telemetry)
    assert len(telemetry) == 2000
    assert {t.mode for t in telemetry} == {"normal"}  # the rogue's adaptive never applied
    assert max(t.f_target_n for t in telemetry) <= 10.0 + 1e-9  # nor its 50-N task
    assert not any("'rogue'" in line for line in launcher.lines_of("controller"))
    predictor = next(line for line in launcher.lines_of("predictor") if "PREDICTOR " in line)
    figures = json.loads(predictor.split("PREDICTOR ", 1)[1])
    assert figures["swaps"] == 0, figures


FORGED_SCENARIO = """
name = "forged"
duration_s = 4.0
seed = 0
mode = "lockstep"
[surface]
shape = "flat"
[task]
pattern = "circle"
size_m = 0.10
period_s = 4.0
force_n = 10.0
[[disturbances]]
kind = "collision"
at_s = 2.5
duration_s = 1.0
size_m = 0.04
lead_s = 0.3
"""

FAR = 2**53  # a tick from the far future (t_sim ≈ 9e12 s)


def _forged_messages() -> dict[str, list[tuple[str, bytes]]]:
    """Well-formed messages of every kind with far-future ticks, by the role that may send them."""
    now = time.time()
    t = FAR * 1e-3
    v3, v6, v7 = np.zeros(3), np.zeros(6), np.zeros(7)
    keys = Keys()
    state = State(
        seq=0,
        t_sim=t,
        t_wall=now,
        tick=FAR,
        q=v7,
        dq=v7,
        tau_measured=v7,
        p_world_tool=v3,
        quat_world_tool=np.array([1.0, 0, 0, 0]),
        v_world_tool=v6,
        wrench_tool=v6,
        contact=True,
        held=False,
    )
    telemetry = Telemetry(
        seq=0,
        t_sim=t,
        t_wall=now,
        tick=FAR,
        mode="adaptive",
        phase=0.0,
        f_target_n=50.0,
        f_measured_n=0.0,
        n_target_world=np.array([0, 0, 1.0]),
        v_tool=v6,
        wrench_tool=v6,
        p_ref_world=v3,
        p_path_world=v3,
        pose_error=v6,
        stiffness_scale=0.0,
        k_trans_n_per_m=0.0,
        kp_force=0.0,
        friction_mu=0.0,
        tau_computed=v7,
        tau_applied=v7,
        compute_us=1.0,
        q=v7,
        dq=v7,
        tau_measured=v7,
    )
    score = Score(
        seq=0,
        t_sim=t,
        t_wall=now,
        tick=FAR,
        models=["wipe@v7"],
        weights=np.ones(1),
        per_model=np.array([-1e6]),
        f_measured_tool=v3,
        f_mean_tool=v3,
        f_sigma_tool=np.ones(3),
        compute_us=1.0,
    )
    status = Status(
        seq=0,
        t_sim=t,
        t_wall=now,
        tick=FAR,
        mode="adaptive",
        score=-1e6,
        reference=-0.5,
        abnormal_score=-1e6,
        threshold=-0.01,
        detecting=False,
        failsafe=True,
        cause="forged",
    )
    mode = Mode(seq=0, t_sim=t, t_wall=now, mode="adaptive", effective_tick=FAR, cause="forged")
    task = _task("forged-task", t_sim=1e9)
    event = EpisodeEvent(
        seq=0,
        t_sim=t,
        t_wall=now,
        event="disturbance_onset",
        tick=FAR,
        scenario="forged",
        detail="collision",
        index=0,
    )
    command = Command(seq=0, t_sim=t, t_wall=now, tick=FAR, tau=v7)
    return {
        "sim": [(keys.state, state.encode()), (keys.episode, event.encode())],
        "controller": [(keys.command, command.encode()), (keys.telemetry, telemetry.encode())],
        "predictor": [(keys.score, score.encode())],
        "supervisor": [
            (keys.mode, mode.encode()),
            (keys.task, task.encode()),
            (keys.status, status.encode()),
        ],
    }


def _forge(auth: RunCredentials, port: int, stop: threading.Event, sent: list[int]) -> None:
    """Every 20 ms, one forged message of each kind, each from the role that may send it (a
    faulty peer inside the run), once the episode is past its first second of wall time."""
    endpoint = f"tcp/127.0.0.1:{port}"
    sessions = {}
    while not stop.is_set() and len(sessions) < 4:
        try:
            for role in ("sim", "controller", "predictor", "supervisor"):
                if role not in sessions:
                    sessions[role] = open_session(embedded_config(endpoint, auth.role(role)))
        except TransportError:
            time.sleep(0.1)
    forged = _forged_messages()
    pubs = [(sessions[r].declare_publisher(k), p) for r, msgs in forged.items() for k, p in msgs]
    probe = sessions["sim"].declare_subscriber(Keys().telemetry)
    while not stop.is_set() and probe.try_recv() is None:  # the episode has begun
        time.sleep(0.01)
    while not stop.is_set():
        for pub, payload in pubs:
            pub.put(payload)
        sent[0] += 1
        time.sleep(0.02)
    for s in sessions.values():
        try:
            s.close()
        except Exception:  # zenoh's own error: a close that timed out on a loaded machine
            pass


VARYING = ("loop", "realtime_factor", "rejected_messages", "predictor")
"""Evaluation keys that depend on the wall clock (compute times) or count the forgeries."""


def test_far_future_messages_change_no_lockstep_evaluation(tmp_path):
    from comply.launcher.detection import DEFAULT_DETECTION
    from comply.launcher.episode import evaluate_record, run_episode

    scenario = tmp_path / "forged.toml"
    scenario.write_text(FORGED_SCENARIO)
    results, records, forged = [], [], []
    for with_forgery in (False, True):
        auth, port = RunCredentials.create(), free_port()
        stop, sent = threading.Event(), [0]
        thread = threading.Thread(target=_forge, args=(auth, port, stop, sent), daemon=True)
        if with_forgery:
            thread.start()
        try:
            code, record = run_episode(
                str(scenario),
                out=io.StringIO(),
                detection=DEFAULT_DETECTION,
                auth=auth,
                port=port,
            )
        finally:
            stop.set()
            if with_forgery:
                thread.join(10.0)
        assert code == 0, record.incomplete_reason
        records.append(record)
        results.append(evaluate_record(record))
        forged.append(sent[0])
    clean, dirty = results
    assert forged[1] > 20, forged  # the forgery ran through the episode
    assert {k: v for k, v in clean.items() if k not in VARYING} == {
        k: v for k, v in dirty.items() if k not in VARYING
    }
    assert clean["predictor"]["scores"] == dirty["predictor"]["scores"]
    assert clean["events"][0]["detected_s"] is not None  # the collision was seen: not trivial
    # Each service counted what it refused.
    summary = records[1].summary
    assert summary["commands_rejected_by"].get("future", 0) >= forged[1] // 2, summary
    assert summary["statuses_rejected"] >= forged[1] // 2, summary
    # The decision barrier held: no time-out, and the sim waited about as often (how often a
    # decision is already there when the sim looks depends on timing; a forged far-future
    # status had made it stop waiting: 1 029 waits → 201).
    assert summary["decision_timeouts"] == 0
    assert summary["decision_waits"] >= records[0].summary["decision_waits"] // 2
    assert dirty["rejected_messages"] >= forged[1]
