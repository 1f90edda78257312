"""The deployed form: services as real OS processes over Zenoh, started by the launcher."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.keys import Keys
from common.messages import State
from common.transport import free_port, open_session, router_config
from comply.launcher.detection import NO_DETECTION
from comply.launcher.episode import cut_scenario, run_eval
from comply.launcher.launcher import Launcher, LaunchPlan, run
from tests.support.paths import REPO

ROOT = REPO

pytestmark = pytest.mark.processes

SHORT = """
name = "short"
duration_s = {duration}
seed = {seed}
mode = "{mode}"
[surface]
shape = "flat"
[task]
force_n = 10.0
"""


def _scenario(tmp_path: Path, duration: float = 1.0, seed: int = 0, mode: str = "lockstep"):
    path = tmp_path / f"short_{seed}_{mode}.toml"
    path.write_text(SHORT.format(duration=duration, seed=seed, mode=mode))
    return path


class StateTap:
    """A Zenoh router in this test process that also records every state payload."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session = open_session(router_config(f"tcp/127.0.0.1:{self.port}"))
        self.payloads: list[bytes] = []
        self._sub = self.session.declare_subscriber(
            Keys().state, lambda s: self.payloads.append(s.payload.to_bytes())
        )

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _plan(scenario: Path, port: int, **kw) -> LaunchPlan:
    return LaunchPlan(
        services={
            "sim": ["--scenario", str(scenario), "--await", "controller,supervisor"],
            "controller": [],
            "supervisor": ["--scenario", str(scenario)],
        },
        port=port,
        start_router=False,
        **kw,
    )


def _record(scenario: Path) -> list[State]:
    tap = StateTap()
    try:
        code, launcher = run(_plan(scenario, tap.port), out=io.StringIO())
        assert code == 0, "\n".join(launcher.lines_of("sim") + launcher.lines_of("controller"))
        time.sleep(0.2)
    finally:
        tap.close()
    states = [State.decode(p) for p in tap.payloads]
    # The lockstep bridge re-publishes a state until its command comes (tick 0 waits for the
    # controller to get its task); a repeat is the same message, so keep the first of each tick.
    first: dict[int, State] = {}
    for s in states:
        if s.tick in first:
            assert _fields(s) == _fields(first[s.tick])
        else:
            first[s.tick] = s
    return list(first.values())


ARRAYS = (
    "q",
    "dq",
    "tau_measured",
    "p_world_tool",
    "quat_world_tool",
    "v_world_tool",
    "wrench_tool",
)


def _fields(s: State) -> tuple:
    """Everything of a state but its wall-clock stamp."""
    return (s.seq, s.t_sim, s.tick, s.contact, s.held, *(getattr(s, f).tobytes() for f in ARRAYS))


def test_lockstep_runs_are_bit_identical(tmp_path):
    scenario = _scenario(tmp_path, duration=1.0, seed=3)
    a, b = _record(scenario), _record(scenario)
    assert len(a) == len(b) == 1000  # one state per tick, none lost
    assert [s.tick for s in a] == list(range(1000))
    assert [_fields(s) for s in a] == [_fields(s) for s in b]
    # The controller pressed the sponge: the stream is not trivially constant.
    assert a[-1].contact and -a[-1].wrench_tool[2] > 5.0


def test_a_different_seed_changes_the_stream(tmp_path):
    a = _record(_scenario(tmp_path, duration=0.3, seed=1))
    b = _record(_scenario(tmp_path, duration=0.3, seed=2))
    assert len(a) == len(b) == 300
    assert not np.array_equal(a[-1].wrench_tool, b[-1].wrench_tool)


def test_realtime_bridge_holds_without_commands(tmp_path):
    """No controller at all: every tick is held and the arm does not fall."""
    scenario = _scenario(tmp_path, duration=1.0, mode="realtime")
    tap = StateTap()
    try:
        env = dict(os.environ, COMPLY_ZENOH_CONNECT=f"tcp/127.0.0.1:{tap.port}")
        proc = subprocess.run(
            [sys.executable, "-m", "services", "sim", "--scenario", str(scenario), "--await", ""],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr
        time.sleep(0.2)
    finally:
        tap.close()
    states = [State.decode(p) for p in tap.payloads]
    # Realtime states are published best-effort (a late sample is worth nothing); a loaded
    # machine can drop a few to this test's Python callback, which is not what is tested here.
    assert len(states) >= 900 and states[-1].tick == 999
    assert all(s.held for s in states if s.tick > 0)  # tick 0 comes before any command
    drop = states[0].p_world_tool[2] - min(s.p_world_tool[2] for s in states)
    assert drop < 0.005, f"the held arm sank {drop * 1e3:.1f} mm"


def _pids(launcher: Launcher) -> list[int]:
    return [c.proc.pid for c in launcher.children]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # A zombie still answers kill(0); it has exited all the same.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


def test_a_crashing_service_stops_everything(tmp_path):
    scenario = _scenario(tmp_path, duration=120.0)
    plan = LaunchPlan(services={"sim": ["--scenario", str(scenario)], "controller": []})
    launcher = Launcher(plan, out=io.StringIO())
    try:
        launcher.start()
        controller = next(c for c in launcher.children if c.name == "controller")
        time.sleep(0.5)
        controller.proc.send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        code = launcher.wait()
        assert code != 0
        assert time.monotonic() - t0 < 2.0
    finally:
        launcher.stop()
    assert all(_gone(pid) for pid in _pids(launcher))


def test_killing_the_launcher_leaves_no_orphans(tmp_path):
    scenario = _scenario(tmp_path, duration=120.0)
    proc = subprocess.Popen(
        [sys.executable, "-m", "comply", "up", "--scenario", str(scenario)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    pids: list[int] = []
    lines: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "] " in line and " pid " in line and line.startswith("[launcher]"):
                pids.append(int(line.split(" pid ")[1].split()[0]))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + 60
    while not any("all alive" in line for line in lines):
        assert time.monotonic() < deadline, "".join(lines)
        assert proc.poll() is None, "".join(lines)
        time.sleep(0.05)
    assert len(pids) == 4  # router, sim, controller, supervisor
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while not all(_gone(pid) for pid in pids):
        assert time.monotonic() < deadline, "orphans left:\n" + "\n".join(
            _describe(p) for p in pids if not _gone(p)
        )
        time.sleep(0.05)


def _describe(pid: int) -> str:
    """A live process for a failure message: its command line, state and where each of its
    threads waits in the kernel (what a hung shutdown would need to be found)."""
    proc = Path(f"/proc/{pid}")
    try:
        cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        state = (proc / "stat").read_text().split()[2]
        waits = sorted(
            f"{(t / 'comm').read_text().strip()}:{(t / 'wchan').read_text().strip() or '-'}"
            for t in (proc / "task").iterdir()
        )
    except OSError as exc:
        return f"pid {pid}: {exc}"
    return f"pid {pid} [{state}] {cmd.strip()}; threads {', '.join(waits)}"


_HUNG_SHUTDOWN = """
import time
from common.process import StopFlag
stop = StopFlag()
print("ready", flush=True)
while not stop:
    time.sleep(0.01)
print("stopping", flush=True)
time.sleep(60)  # a shutdown that hangs
"""


def test_sigterm_bounds_a_hung_shutdown():
    # What the kernel sends a service when the launcher dies (PR_SET_PDEATHSIG); nobody
    # escalates after it, so the service must end by itself even if its shutdown hangs.
    from common.process import TERM_EXIT_S

    proc = subprocess.Popen(
        [sys.executable, "-c", _HUNG_SHUTDOWN], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    assert proc.stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.stdout.readline().strip() == "stopping"
    code = proc.wait(timeout=TERM_EXIT_S + 5)
    assert code == -signal.SIGALRM
    assert TERM_EXIT_S - 0.5 < time.monotonic() - t0 < TERM_EXIT_S + 2


def test_comply_validate_cli(tmp_path):
    good = REPO / "deploy" / "scenarios" / "flat.toml"
    bad = tmp_path / "bad.toml"
    bad.write_text('[surface]\nshape = "cube"\n')
    ok = subprocess.run(
        [sys.executable, "-m", "comply", "validate", str(good)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    fail = subprocess.run(
        [sys.executable, "-m", "comply", "validate", str(good), str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert fail.returncode == 1
    assert "[surface].shape" in fail.stderr + fail.stdout
    assert "half_circle" in fail.stderr + fail.stdout  # the allowed values are listed


def _comply(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    """``comply ARGS`` as a process from the repository's root, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "comply", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=ROOT,
    )


def _refused(bad: Path, text: str, *args: str) -> str:
    """Write ``text`` to ``bad``, run ``comply ARGS`` (``{bad}`` in them: its path), expect exit 2
    (a usage error, nothing started); its stderr."""
    bad.write_text(text)
    proc = _comply(*(a.replace("{bad}", str(bad)) for a in args), timeout_s=120)
    assert proc.returncode == 2, proc.stderr
    assert "pid" not in proc.stdout  # no service was started
    return proc.stderr


def test_comply_up_rejects_a_bad_scenario_before_starting_anything(tmp_path):
    stderr = _refused(tmp_path / "bad.toml", "duration_s = -1.0\n", "up", "--scenario", "{bad}")
    assert "duration_s" in stderr


@pytest.mark.parametrize(
    "command",
    [
        ["eval", "deploy/scenarios/flat.toml"],
        ["collect", "deploy/scenarios/flat.toml", "--out", "{tmp}/data"],
        ["demo", "--no-record"],
        ["up", "--scenario", "deploy/scenarios/flat.toml"],
    ],
)
def test_a_bad_config_file_is_named_before_any_service_starts(tmp_path, command):
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    text = "[controller]\nfeedforward_inertia = 1.0\nkp_forse = 0.03\n"
    stderr = _refused(tmp_path / "c.toml", text, *args, "--config", "{bad}")
    assert "unknown key controller.kp_forse" in stderr
    assert "kp_force" in stderr  # the allowed keys are listed
    assert not (tmp_path / "data").exists()
    text = "[recorder]\nflush_s = 0\n"  # a table of a service the command may not even start
    stderr = _refused(tmp_path / "c.toml", text, *args, "--config", "{bad}")
    assert "recorder.flush_s = 0.0: expected a finite number in [0.005, 5] s" in stderr


@pytest.mark.parametrize("service", ["sim", "controller", "predictor", "supervisor", "recorder"])
def test_every_service_refuses_a_bad_config_file(tmp_path, service):
    text = "[controller]\nfeedforward_friction = 2.0\n[sim]\nwatchdog_ticks = 0\n"
    text += "[predictor]\nscore_every_ticks = 0\n[supervisor.modes]\nhold_s = -1\n"
    text += "[recorder.mapping]\nscene_hz = 0\n"
    scenario = ["--scenario", str(ROOT / "deploy/scenarios/flat.toml")]
    args = [service, *(scenario if service in ("sim", "supervisor") else [])]
    stderr = _refused(tmp_path / "c.toml", text, *args, "--config", "{bad}")
    expected = {
        "sim": "sim.watchdog_ticks = 0: expected an integer in [1, 1000]",
        "controller": "controller.feedforward_friction = 2.0: expected a finite number in [0, 1]",
        "predictor": "predictor.score_every_ticks = 0: expected an integer in [1, 100000]",
        "supervisor": "supervisor.modes.hold_s = -1.0: expected a finite number ≥ 0 s",
        "recorder": "recorder.mapping.scene_hz = 0.0: expected a finite number in [1, 1000] Hz",
    }
    assert f"c.toml: {expected[service]}" in stderr


def test_comply_up_passes_the_config_file_to_every_service(tmp_path, monkeypatch):
    import comply.launcher.up as up_module
    from comply import cli

    (tmp_path / "c.toml").write_text("[controller]\nfeedforward_inertia = 1.0\n")
    plans = []

    class NoLauncher:
        def lines_of(self, name):
            return []

    def run(plan):  # what would be started, without starting it
        plans.append(plan)
        return 0, NoLauncher()

    monkeypatch.setattr(up_module, "run", run)
    monkeypatch.chdir(tmp_path)  # a relative path is made absolute: services may run elsewhere
    scenario = str(ROOT / "deploy/scenarios/flat.toml")
    assert cli.main(["up", "--scenario", scenario, "--config", "c.toml"]) == 0
    for argv in plans[0].services.values():
        assert argv[-2:] == ["--config", str(tmp_path.resolve() / "c.toml")]
    assert cli.main(["up", "--scenario", scenario]) == 0
    assert all("--config" not in argv for argv in plans[1].services.values())
    assert "--decision-every" not in plans[1].services["sim"]  # no predictor: no barrier


def test_comply_up_with_a_predictor_sets_the_decision_barrier_as_eval_does(tmp_path, monkeypatch):
    import comply.launcher.up as up_module
    from comply import cli

    plans = []

    class NoLauncher:
        def lines_of(self, name):
            return []

    monkeypatch.setattr(up_module, "run", lambda plan: (plans.append(plan), (0, NoLauncher()))[1])
    scenario = str(ROOT / "deploy/scenarios/flat.toml")
    services = ["--services", "sim,controller,supervisor,predictor"]
    assert cli.main(["up", "--scenario", scenario, *services]) == 0
    sim, controller = plans[0].services["sim"], plans[0].services["controller"]
    assert sim[sim.index("--decision-every") + 1] == "11"
    assert controller[controller.index("--telemetry-every") + 1] == "11"
    (tmp_path / "c.toml").write_text("[predictor]\nscore_every_ticks = 33\n")
    assert (
        cli.main(["up", "--scenario", scenario, *services, "--config", str(tmp_path / "c.toml")])
        == 0
    )
    sim, controller = plans[1].services["sim"], plans[1].services["controller"]
    assert sim[sim.index("--decision-every") + 1] == "33"
    assert controller[controller.index("--telemetry-every") + 1] == "33"


@pytest.mark.processes
def test_a_command_delay_applies_at_each_tick_the_command_of_that_many_ticks_before(tmp_path):
    scenario = cut_scenario(ROOT / "deploy/scenarios/flat.toml", 3.0, tmp_path)
    config = tmp_path / "delay.toml"
    config.write_text("[sim]\ncommand_delay_ticks = 4\n")
    runs = {}
    for name, file in (("delayed", config), ("prompt", None)):
        code, runs[name] = run_eval(
            str(scenario),
            out=io.StringIO(),
            detection=NO_DETECTION,
            config_file=None if file is None else str(file),
        )
        assert code == 0 and runs[name]["complete"]
    ages = runs["delayed"]["loop"]["command_age"]
    assert ages["by_age"]["none"] == 4  # held until the first command is 4 ticks old
    assert ages["by_age"]["3-5"] == ages["ticks"] - 4 and ages["max_ticks"] == 4
    assert runs["prompt"]["loop"]["command_age"]["by_age"]["0"] == ages["ticks"]
    # The same law on a lagging robot moves otherwise: the peak force of the landing differs.
    assert runs["delayed"]["peak_contact_force_n"] != runs["prompt"]["peak_contact_force_n"]
