"""common.process: the CPUs of the 1 kHz path and of the other services ($COMPLY_RT_CPUS,
$COMPLY_CPUS, --cpus), and what a launcher's children inherit of its CPUs and priority."""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import textwrap

import pytest

from common.errors import ConfigError
from common.process import (
    CPU_SERVICES,
    ENV_CPUS,
    ENV_RT_CPUS,
    INHERITED_CPUS,
    add_common_arguments,
    check_cpus_env,
    cpus_from_env,
    lockstep_cpus_env,
    parse_cpus,
    service_cpus_var,
)
from comply.launcher import launcher as launcher_module
from comply.launcher.launcher import Launcher, LaunchPlan
from tests.support.paths import REPO

ALL = sorted(INHERITED_CPUS)


def test_a_cpu_list_is_read_as_linux_writes_it():
    first = ALL[0]
    assert parse_cpus(str(first), "X") == {first}
    assert parse_cpus(f" {first} ", "X") == {first}
    assert parse_cpus(f"{ALL[0]}-{ALL[-1]}", "X") == set(range(ALL[0], ALL[-1] + 1))
    assert parse_cpus(",".join(map(str, ALL)), "X") == INHERITED_CPUS


@pytest.mark.parametrize("raw", ["x", "1-", "-1", "2-1", "0,,1", "1.5", ","])
def test_a_bad_cpu_list_is_refused_naming_the_variable(monkeypatch, raw):
    monkeypatch.setenv(ENV_RT_CPUS, raw)
    with pytest.raises(ConfigError, match=f"{ENV_RT_CPUS} = .* is not a CPU list"):
        cpus_from_env("sim")
    with pytest.raises(ConfigError, match=ENV_RT_CPUS):
        check_cpus_env()


def test_a_cpu_this_process_cannot_run_on_is_refused_naming_it(monkeypatch):
    missing = max(ALL) + 1
    monkeypatch.setenv("COMPLY_RECORDER_CPUS", str(missing))
    with pytest.raises(ConfigError, match=f"COMPLY_RECORDER_CPUS = '{missing}' names CPU.s. "):
        cpus_from_env("recorder")
    with pytest.raises(ConfigError, match="COMPLY_RECORDER_CPUS"):
        check_cpus_env()


def test_a_service_takes_its_own_cpus_then_its_groups_then_everyones(monkeypatch):
    for name in ("COMPLY_SIM_CPUS", "COMPLY_PREDICTOR_CPUS", ENV_RT_CPUS, ENV_CPUS):
        monkeypatch.delenv(name, raising=False)
    assert all(cpus_from_env(s) is None for s in CPU_SERVICES)
    monkeypatch.setenv(ENV_CPUS, str(ALL[0]))
    assert all(cpus_from_env(s) == {ALL[0]} for s in CPU_SERVICES)
    monkeypatch.setenv(ENV_RT_CPUS, str(ALL[-1]))
    assert {s: cpus_from_env(s) for s in CPU_SERVICES} == {
        "sim": {ALL[-1]},
        "controller": {ALL[-1]},
        "router": {ALL[-1]},
        "predictor": {ALL[0]},
        "supervisor": {ALL[0]},
        "recorder": {ALL[0]},
    }
    monkeypatch.setenv("COMPLY_SIM_CPUS", str(ALL[0]))
    monkeypatch.setenv("COMPLY_PREDICTOR_CPUS", str(ALL[-1]))
    assert cpus_from_env("sim") == {ALL[0]} and cpus_from_env("controller") == {ALL[-1]}
    assert cpus_from_env("predictor") == {ALL[-1]} and cpus_from_env("recorder") == {ALL[0]}
    monkeypatch.setenv(ENV_RT_CPUS, " ")  # empty: as if unset
    assert cpus_from_env("controller") == {ALL[0]}


def test_every_service_takes_cpus_and_a_tool_does_not():
    service, tool = argparse.ArgumentParser(), argparse.ArgumentParser()
    add_common_arguments(service)
    add_common_arguments(tool, service=False)
    assert service.parse_args(["--cpus", str(ALL[0])]).cpus == {ALL[0]}
    assert service.parse_args([]).cpus is None  # then the environment decides
    with pytest.raises(SystemExit):
        service.parse_args(["--cpus", "nope"])
    assert not hasattr(tool.parse_args([]), "cpus")


def test_the_process_and_its_later_threads_run_on_the_cpus():
    code = textwrap.dedent(
        f"""
        import os, threading
        from common.process import set_cpus
        before = threading.Thread(target=lambda: __import__("time").sleep(0.5))
        before.start()
        set_cpus(frozenset({{{ALL[-1]}}}))
        seen = []
        t = threading.Thread(target=lambda: seen.append(sorted(os.sched_getaffinity(0))))
        t.start(); t.join()
        tasks = {{sorted(os.sched_getaffinity(int(x)))[0] for x in os.listdir("/proc/self/task")}}
        print(sorted(os.sched_getaffinity(0)), seen[0], sorted(tasks))
        before.join()
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    last = ALL[-1]
    assert out.stdout.split() == [f"[{last}]", f"[{last}]", f"[{last}]"]


def test_a_launcher_starts_each_service_with_the_reset(monkeypatch):
    seen = {}

    class Proc:
        pid, stdout = 0, iter(())

    def popen(cmd, **kwargs):
        seen.update(kwargs)
        return Proc()

    monkeypatch.setattr(launcher_module.subprocess, "Popen", popen)
    Launcher(LaunchPlan(services={}, start_router=False), io.StringIO())._start("sim", [])
    assert seen["preexec_fn"] is launcher_module._child_setup


def test_a_launchers_children_get_back_what_it_could_use():
    """A launcher that runs on the 1 kHz path's CPUs (and priority, if it may): a service it
    starts inherits neither, and takes its own."""
    code = textwrap.dedent(
        f"""
        import os, subprocess, sys
        from comply.launcher.launcher import _child_setup
        os.sched_setaffinity(0, {{{ALL[-1]}}})
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))
        except PermissionError:
            pass
        child = (
            "import os; print(sorted(os.sched_getaffinity(0)),"
            " os.sched_getscheduler(0) == os.SCHED_OTHER)"
        )
        out = subprocess.run(
            [sys.executable, "-c", child], preexec_fn=_child_setup, capture_output=True,
            text=True, check=True,
        )
        print(out.stdout.strip())
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.strip() == f"{ALL} True"


def test_a_lockstep_episode_gets_the_chain_on_one_cpu_and_the_rest_apart():
    two = frozenset({0, 1})
    assert lockstep_cpus_env({}, two) == {ENV_RT_CPUS: "1", ENV_CPUS: "0"}
    assert lockstep_cpus_env({}, frozenset({0, 1, 2, 3})) == {ENV_RT_CPUS: "3", ENV_CPUS: "0,1,2"}
    assert lockstep_cpus_env({}, frozenset({2})) == {}  # one CPU: nothing to split
    # Whoever chose CPUs keeps their choice, whichever variable they set.
    for name in (ENV_CPUS, ENV_RT_CPUS, "COMPLY_RECORDER_CPUS", "COMPLY_SIM_CPUS"):
        assert lockstep_cpus_env({name: "0"}, two) == {}
    assert lockstep_cpus_env({ENV_CPUS: "  "}, two) != {}  # blank is unset, as cpus_from_env


@pytest.mark.processes
@pytest.mark.skipif(len(ALL) < 2, reason="needs 2 CPUs")
def test_a_lockstep_eval_runs_sim_and_controller_on_one_cpu_and_the_others_apart(
    tmp_path, monkeypatch
):
    from comply.launcher.detection import NO_DETECTION
    from comply.launcher.episode import cut_scenario, run_eval

    for name in (ENV_CPUS, ENV_RT_CPUS, *(service_cpus_var(s) for s in CPU_SERVICES)):
        monkeypatch.delenv(name, raising=False)
    path = cut_scenario(REPO / "deploy" / "scenarios" / "flat.toml", 0.5, tmp_path)
    out = io.StringIO()
    code, result = run_eval(str(path), "adaptive", out=out, detection=NO_DETECTION)
    assert code == 0 and result["complete"], out.getvalue()[-3000:]
    text = out.getvalue()
    chain, rest = str(ALL[-1]), ",".join(map(str, ALL[:-1]))
    assert f"on CPU {chain}, the other services on CPU {rest}" in text
    lines = text.splitlines()
    for service, cpus in (("sim", chain), ("controller", chain), ("supervisor", rest)):
        assert any(
            line.startswith(f"[{service}") and line.endswith(f"running on CPU {cpus}")
            for line in lines
        ), service
