"""services.common_loop: the CPUs of the 1 kHz path and of the other services ($COMPLY_RT_CPUS,
$COMPLY_CPUS, --cpus), and what a launcher's children inherit of its CPUs and priority."""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import textwrap

import pytest

from common.errors import ConfigError
from services.common_loop import (
    ENV_CPUS,
    ENV_RT_CPUS,
    INHERITED_CPUS,
    add_common_arguments,
    cpus_from_env,
    parse_cpus,
)
from services.launcher import launcher as launcher_module
from services.launcher.launcher import Launcher, LaunchPlan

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
        cpus_from_env(realtime_path=True)


def test_a_cpu_this_process_cannot_run_on_is_refused_naming_it(monkeypatch):
    missing = max(ALL) + 1
    monkeypatch.setenv(ENV_CPUS, str(missing))
    with pytest.raises(ConfigError, match=f"{ENV_CPUS} = '{missing}' names CPU.s. {missing}"):
        cpus_from_env(realtime_path=False)


def test_the_1khz_path_takes_its_own_cpus_else_everyones(monkeypatch):
    monkeypatch.setenv(ENV_RT_CPUS, str(ALL[-1]))
    monkeypatch.setenv(ENV_CPUS, str(ALL[0]))
    assert cpus_from_env(realtime_path=True) == {ALL[-1]}
    assert cpus_from_env(realtime_path=False) == {ALL[0]}
    monkeypatch.setenv(ENV_RT_CPUS, " ")
    assert cpus_from_env(realtime_path=True) == {ALL[0]}  # every service's
    monkeypatch.delenv(ENV_CPUS)
    assert cpus_from_env(realtime_path=True) is None
    assert cpus_from_env(realtime_path=False) is None
    monkeypatch.setenv(ENV_RT_CPUS, str(ALL[-1]))
    assert cpus_from_env(realtime_path=False) is None  # only the 1 kHz path's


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
        from services.common_loop import set_cpus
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
    """The launcher of ``comply eval`` hosts the router: it takes the 1 kHz path's CPUs (and
    priority, if it may); a service it starts inherits neither, and takes its own."""
    code = textwrap.dedent(
        f"""
        import os, subprocess, sys
        from services.launcher.launcher import _child_setup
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
