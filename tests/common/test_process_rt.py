"""common.process: the SCHED_FIFO priority of the 1 kHz path ($COMPLY_RT_PRIORITY,
--rt-priority)."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys

import pytest

from common.errors import ConfigError
from common.process import (
    ENV_RT_PRIORITY,
    add_common_arguments,
    rt_priority_from_env,
    set_rt_priority,
)


@pytest.mark.parametrize("raw", ["x", "100", "-1", "1.5"])
def test_a_bad_priority_in_the_environment_is_refused_naming_it(monkeypatch, raw):
    monkeypatch.setenv(ENV_RT_PRIORITY, raw)
    with pytest.raises(ConfigError, match=ENV_RT_PRIORITY):
        rt_priority_from_env()


def test_unset_or_empty_is_the_normal_scheduler(monkeypatch):
    monkeypatch.delenv(ENV_RT_PRIORITY, raising=False)
    assert rt_priority_from_env() == 0
    monkeypatch.setenv(ENV_RT_PRIORITY, " ")
    assert rt_priority_from_env() == 0
    monkeypatch.setenv(ENV_RT_PRIORITY, "42")
    assert rt_priority_from_env() == 42
    assert set_rt_priority(0) is False  # 0: nothing changes


def test_only_the_1khz_services_take_the_option():
    rt, other = argparse.ArgumentParser(), argparse.ArgumentParser()
    add_common_arguments(rt, realtime_path=True)
    add_common_arguments(other)
    assert rt.parse_args(["--rt-priority", "80"]).rt_priority == 80
    assert rt.parse_args([]).rt_priority is None  # then $COMPLY_RT_PRIORITY decides
    with pytest.raises(SystemExit):
        rt.parse_args(["--rt-priority", "100"])
    assert not hasattr(other.parse_args([]), "rt_priority")


def test_without_the_right_it_warns_and_goes_on(monkeypatch, caplog):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING):
        assert set_rt_priority(10, logging.getLogger("t")) is False
    assert "SCHED_FIFO priority 10" in caplog.text and "normal scheduler" in caplog.text


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE here")
def test_the_process_and_its_later_threads_run_under_sched_fifo():
    code = (
        "import os, threading\n"
        "from common.process import set_rt_priority\n"
        "assert set_rt_priority(3)\n"
        "seen = []\n"
        "t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))\n"
        "t.start(); t.join()\n"
        "print(os.sched_getscheduler(0) == os.SCHED_FIFO, seen[0] == os.SCHED_FIFO,"
        " os.sched_getparam(0).sched_priority)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.split() == ["True", "True", "3"]


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE here")
def test_the_evaluations_callbacks_leave_the_routers_priority():
    """comply eval hosts the router at $COMPLY_RT_PRIORITY; the threads Zenoh makes for its
    subscribers' callbacks (the evaluation's decoding) run at the normal scheduler, and the
    router's own threads keep the priority."""
    code = (
        "import os, threading\n"
        "from common.keys import Keys\n"
        "from common.auth import RunCredentials\n"
        "from common.process import set_rt_priority\n"
        "from comply.launcher.episode import Tap\n"
        "from common.transport import free_port\n"
        "assert set_rt_priority(3)\n"
        "tap = Tap(Keys(), port=free_port(), auth=None)\n"
        "seen = []\n"
        "import comply.launcher.episode as e\n"
        "def watch(sample):\n"
        "    seen.append(os.sched_getscheduler(0))\n"
        "sub = tap.session.declare_subscriber(Keys().state_log,"
        " e.off_the_1khz_path(watch))\n"
        "import time\n"
        "def policies(python):\n"
        "    return [os.sched_getscheduler(int(t)) for t in os.listdir('/proc/self/task')\n"
        "            if (open(f'/proc/self/task/{t}/comm').read().strip() == 'python') == python\n"
        "            and int(t) != threading.get_native_id()]\n"
        "normal_before = policies(True).count(os.SCHED_OTHER)\n"
        "tap.session.put(Keys().state_log, b'x')\n"
        "deadline = time.monotonic() + 10\n"
        "while (not seen or not tap.payloads.get('state')) and time.monotonic() < deadline:\n"
        "    time.sleep(0.01)\n"
        "print(seen == [os.SCHED_OTHER], set(policies(False)) == {os.SCHED_FIFO},"
        " os.sched_getscheduler(0) == os.SCHED_FIFO,"
        " policies(True).count(os.SCHED_OTHER) - normal_before == 2)\n"
        "sub.undeclare(); tap.close()\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    # the watch's callback and the Tap's own state callback left FIFO; Zenoh's threads did not
    assert out.stdout.split() == ["True", "True", "True", "True"], out.stderr[-2000:]
