"""A supervisor that starts while an episode is already running (a restart) starts compliant.

It must not publish ``normal`` before it has judged a score: it starts ``adaptive`` and goes
normal only through recovery, after judged scores. A supervisor started before the episode
(the robot bridge waits for its liveliness token before tick 0) keeps starting in normal. The
signal is the bridge's ``state`` before the supervisor's token
(``services/supervisor/service.py``, ``running_episode``; ``docs/supervisor.md``, "Start-up").
"""

from __future__ import annotations

import io
import logging
import re
import subprocess
import sys
import threading
import time

import pytest

from common.keys import Keys
from common.messages import Mode, State, Status, Telemetry, batch_rows
from common.process import die_with_parent
from common.transport import embedded_config, free_port, open_session, router_config
from comply.launcher.detection import DEFAULT_DETECTION
from comply.launcher.episode import episode_services
from comply.launcher.launcher import Launcher, LaunchPlan
from services.supervisor.abnormal import AbnormalConfig
from services.supervisor.config import SupervisorConfig
from services.supervisor.modes import ModeConfig, ModeMachine
from services.supervisor.service import Supervisor, running_episode
from tests.support.paths import REPO

ROOT = REPO
JOINED = re.compile(r"^supervisor started during a running episode \(tick (\d+)\): compliant")
DT = 0.011


def _until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# --- the mode machine ----------------------------------------------------------------------


def test_a_machine_begun_adaptive_reaches_normal_only_through_recovery() -> None:
    m = ModeMachine(ModeConfig(), AbnormalConfig(threshold=-1.0))
    m.begin("adaptive", 5.0)
    assert m.mode == "adaptive"
    t, path = 5.0, []
    for _ in range(round(0.45 / DT)):  # calm scores of the compliant controller, < hold_s
        t += DT
        assert m.step(t, 1.0, 0.0, 0.0, 10.0, "adaptive") is None
    while (tr := m.step(t := t + DT, 1.0, 0.0, 0.0, 10.0, "adaptive")) is None:
        pass
    path.append(tr.to_mode)
    assert tr.t_s - 5.0 >= ModeConfig().hold_s - 1e-9
    for _ in range(10):  # stiffness still ramping: no normal yet
        t += DT
        assert m.step(t, 1.0, 0.0, 0.5, 10.0, "recovery") is None
    while (tr := m.step(t := t + DT, 1.0, 0.0, 1.0, 10.0, "recovery")) is None:
        pass
    path.append(tr.to_mode)
    assert path == ["recovery", "normal"]
    with pytest.raises(ValueError, match="stiff"):
        m.begin("stiff", t)


def test_scores_of_the_stiff_controller_do_not_end_the_adaptive_start() -> None:
    """Until the controller applied the start's adaptive, its scores say nothing of it."""
    m = ModeMachine(ModeConfig(), AbnormalConfig(threshold=-1.0))
    m.begin("adaptive", 5.0)
    t = 5.0
    for _ in range(round(3.0 / DT)):
        t += DT
        tr = m.step(t, 1.0, 0.0, 1.0, 10.0, "normal")
        assert tr is None or tr.cause.startswith("probing")  # never calm: at most the probe
        if tr is not None:
            break
    assert m.mode in ("adaptive", "recovery")
    assert m.step(t + DT, 1.0, 0.0, 1.0, 10.0, "normal") is None  # a stale score ends nothing


# --- the probe, over a router in this process ----------------------------------------------


@pytest.fixture
def net():
    """(keys, supervisor, its session, a second session as the robot bridge), own router."""
    keys = Keys(robot="restart_probe_test")
    port = free_port()
    router = open_session(router_config(f"tcp/127.0.0.1:{port}"))
    sup_session = open_session(embedded_config(f"tcp/127.0.0.1:{port}"))
    sim_session = open_session(embedded_config(f"tcp/127.0.0.1:{port}"))
    sup = Supervisor(SupervisorConfig(), sup_session, keys, logging.getLogger("restart_test"))
    try:
        yield keys, sup, sup_session, sim_session
    finally:
        sup.close()
        for s in (sim_session, sup_session, router):
            s.close()


def _state(tick: int) -> bytes:
    z7 = [0.0] * 7
    return State(
        seq=tick,
        t_sim=tick * 1e-3,
        t_wall=time.time(),
        tick=tick,
        q=z7,
        dq=z7,
        tau_measured=z7,
        p_world_tool=[0.5, 0.0, 0.2],
        quat_world_tool=[1.0, 0.0, 0.0, 0.0],
        v_world_tool=[0.0] * 6,
        wrench_tool=[0.0] * 6,
        contact=True,
        held=False,
    ).encode()


class FakeBridge:
    """Publishes a state every millisecond from ``tick``; with ``stalled`` only after a status
    that says the supervisor is not detecting (a lockstep bridge waiting for a decision)."""

    def __init__(self, session, keys: Keys, tick: int, stalled: bool = False) -> None:
        self.pub = session.declare_publisher(keys.state)
        self.statuses: list[Status] = []
        self.released = threading.Event()
        self._sub = session.declare_subscriber(keys.status, self._on_status)
        if not stalled:
            self.released.set()
        self.tick = tick
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_status(self, sample) -> None:
        st = Status.decode(sample.payload.to_bytes())
        self.statuses.append(st)
        if not st.detecting:
            self.released.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.released.is_set():
                self.pub.put(_state(self.tick))
                self.tick += 1
            time.sleep(0.001)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._sub.undeclare()
        self.pub.undeclare()


def test_no_state_before_the_token_is_an_episode_that_has_not_started(net):
    keys, sup, sup_session, sim_session = net
    statuses: list[Status] = []
    sub = sim_session.declare_subscriber(
        keys.status, lambda s: statuses.append(Status.decode(s.payload.to_bytes()))
    )
    try:
        assert running_episode(sup_session, keys, sup, probe_s=0.3) is None
        assert sup.machine.mode == "normal" and sup.cause == "start"
        # The one status it published says it is not detecting: a bridge that did not wait
        # for decisions goes on not waiting.
        assert _until(lambda: statuses, 2.0)
        assert [(st.detecting, st.failsafe) for st in statuses] == [(False, False)]
    finally:
        sub.undeclare()


@pytest.mark.parametrize("stalled", [False, True], ids=["realtime", "lockstep-waiting"])
def test_states_before_the_token_are_an_episode_that_runs(net, stalled):
    keys, sup, sup_session, sim_session = net
    bridge = FakeBridge(sim_session, keys, 5000, stalled=stalled)
    try:
        state = running_episode(sup_session, keys, sup, probe_s=5.0)
    finally:
        bridge.close()
    assert state is not None and state.tick >= 5000
    sup.join_running_episode(state.tick, state.t_sim)
    assert sup.machine.mode == "adaptive"
    assert sup.effective_tick == state.tick + 1
    assert JOINED.match(sup.cause) and f"(tick {state.tick})" in sup.cause


# --- over real processes -------------------------------------------------------------------


class Tap:
    """A Zenoh router in this process that keeps every payload of some keys, in arrival order."""

    def __init__(self, keys: Keys, names: tuple[str, ...]) -> None:
        self.port = free_port()
        self.session = open_session(router_config(f"tcp/127.0.0.1:{self.port}"))
        self._lock = threading.Lock()
        self.payloads: dict[str, list[bytes]] = {name: [] for name in names}
        self.newest_tick = -1
        self._subs = [
            self.session.declare_subscriber(getattr(keys, name), self._adder(name))
            for name in names
        ]

    def _adder(self, name: str):
        store = self.payloads[name]

        def add(sample) -> None:
            payload = sample.payload.to_bytes()
            rows = batch_rows(payload) if name == "telemetry" else (payload,)
            with self._lock:
                store.extend(rows)
                if name == "telemetry":
                    self.newest_tick = max(self.newest_tick, Telemetry.decode(rows[-1]).tick)

        return add

    def decoded(self, name: str, cls) -> list:
        with self._lock:
            payloads = list(self.payloads[name])
        return [cls.decode(p) for p in payloads]

    def count(self, name: str) -> int:
        with self._lock:
            return len(self.payloads[name])

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


SCENARIO = """
name = "restart"
duration_s = {duration}
mode = "lockstep"
[surface]
shape = "flat"
[task]
force_n = 10.0
"""
DURATION_S = 9.0
KILL_TICK = 1500  # the old supervisor judges scores from 0.66 s (a full window): it decides


def _changes(modes: list[Mode]) -> list[Mode]:
    """The modes that change the mode in force (the periodic repeats left out)."""
    out: list[Mode] = []
    for m in modes:
        if not out or m.mode != out[-1].mode:
            out.append(m)
    return out


@pytest.mark.processes
def test_a_supervisor_restarted_mid_episode_starts_compliant_and_resumes_through_recovery(
    tmp_path,
):
    scenario = tmp_path / "restart.toml"
    scenario.write_text(SCENARIO.format(duration=DURATION_S))
    keys = Keys()
    tap = Tap(keys, ("telemetry", "mode", "status"))
    services = episode_services(str(scenario), "adaptive", DEFAULT_DETECTION)
    plan = LaunchPlan(services=services, port=tap.port, start_router=False)
    launcher = Launcher(plan, out=io.StringIO())
    log = tmp_path / "supervisor2.log"
    restarted = None
    try:
        launcher.start()
        old = next(c for c in launcher.children if c.name == "supervisor")
        sim = next(c for c in launcher.children if c.name == "sim")
        assert _until(lambda: tap.newest_tick >= KILL_TICK, 300), launcher.lines_of("sim")
        assert any(st.detecting for st in tap.decoded("status", Status)), "nothing judged"
        old.proc.kill()  # SIGKILL: no goodbye, its last status said it was detecting
        old.proc.wait()
        killed_at = tap.newest_tick
        time.sleep(0.3)  # the last of its messages in flight
        n_old_modes = tap.count("mode")
        with log.open("w") as out:
            restarted = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "services",
                    "supervisor",
                    *services["supervisor"],
                    *("--robot", plan.robot, "--prefix", plan.prefix),
                ],
                env=launcher.env,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=ROOT,
                preexec_fn=die_with_parent,
            )
            code = sim.proc.wait(timeout=600)
        assert code == 0, "\n".join(launcher.lines_of("sim")) + log.read_text()
    finally:
        if restarted is not None and restarted.poll() is None:
            restarted.terminate()
            restarted.wait(10)
        launcher.stop()
        tap.close()
    modes = tap.decoded("mode", Mode)
    old_modes, new_modes = modes[:n_old_modes], modes[n_old_modes:]
    detail = f"{[(m.mode, m.effective_tick, m.cause) for m in _changes(new_modes)]}\n"
    detail += log.read_text()
    # The supervisor started before the episode started in normal, as always.
    assert old_modes[0].mode == "normal" and old_modes[0].cause == "start"

    # The restarted one: adaptive first, effective at the tick after the state it saw.
    first = new_modes[0]
    joined = JOINED.match(first.cause)
    assert first.mode == "adaptive" and joined, detail
    tick = int(joined.group(1))
    assert tick >= killed_at and first.effective_tick == tick + 1
    # Normal only through recovery, after judged scores.
    path = [m.mode for m in _changes(new_modes)]
    assert "normal" in path, detail
    first_normal = path.index("normal")
    assert path[first_normal - 1] == "recovery", detail
    normal = _changes(new_modes)[first_normal]
    assert normal.cause == "parameters back at max, in contact"

    # The controller: compliant from the restart's adaptive until that normal, stiff after.
    telemetry = {m.tick: m for m in tap.decoded("telemetry", Telemetry)}
    after = [telemetry[k] for k in sorted(telemetry) if k > tick]
    applied = next(i for i, m in enumerate(after) if m.mode == "adaptive")
    meanwhile = [m for m in after[applied:] if m.tick < normal.effective_tick]
    assert meanwhile and all(m.mode != "normal" for m in meanwhile), detail
    assert min(m.stiffness_scale for m in meanwhile) < 0.05  # it did go compliant
    stiff = [m for m in after if m.tick >= normal.effective_tick + 5]
    assert stiff and stiff[0].mode == "normal" and stiff[0].stiffness_scale >= 0.999, detail
