"""The reference bridge of ``docs/bridge.md`` (``tests/support/reference_bridge.py``: Pinocchio
forward dynamics with a penalty table, not the sim) runs the project's controller and supervisor,
each its own process over a router, in lockstep and in realtime."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from common.transport import free_port
from tests.support.paths import REPO
from tests.support.processes import end, start

SCENARIO = REPO / "deploy/scenarios/flat.toml"
SECONDS = 8.0


def _episode(mode: str, robot: str, delay: int = 0) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, COMPLY_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    env.pop("ZENOH_CONFIG", None)
    common = ["--robot", robot]
    procs = [start(["router", "--listen", endpoint], env)]
    try:
        procs.append(start(["controller", *common], env))
        procs.append(start(["supervisor", "--scenario", str(SCENARIO), *common], env))
        bridge = start(
            ["--scenario", str(SCENARIO), "--mode", mode,
             "--robot", robot, "--connect", endpoint, "--seconds", str(SECONDS),
             "--delay", str(delay)],
            env,
            module="tests.support.reference_bridge",
        )  # fmt: skip
        out, _ = bridge.communicate(timeout=300)
        assert bridge.returncode == 0, out[-3000:]
        (line,) = [x for x in out.splitlines() if x.startswith("RESULT ")]
        return json.loads(line[len("RESULT ") :])
    finally:
        for proc in reversed(procs):
            end(proc, timeout_s=20.0)


def _pressing(result: dict) -> np.ndarray:
    """The contact force over the last 3 s [N]."""
    return np.asarray(result["force_n"][-3000:])


@pytest.mark.processes
def test_the_reference_bridge_runs_the_services_in_lockstep():
    r = _episode("lockstep", "refbridge_lockstep")
    assert r["ticks"] == round(SECONDS * 1000) and r["rejected"] == 0
    assert r["held"] == 0 and r["late"] == 0  # every tick its own command
    force = _pressing(r)
    assert np.all(force > 0.0)  # in contact throughout
    assert abs(float(np.mean(force)) - r["target_n"]) < 0.5
    assert float(np.sqrt(np.mean((force - r["target_n"]) ** 2))) < 1.0


@pytest.mark.processes
def test_the_reference_bridge_runs_the_services_in_realtime():
    r = _episode("realtime", "refbridge_realtime")
    assert r["ticks"] == round(SECONDS * 1000) and r["rejected"] == 0
    assert r["held"] < 0.2 * r["ticks"]  # a loaded machine may hold some ticks, not most
    force = _pressing(r)
    assert float(np.median(force)) == pytest.approx(r["target_n"], abs=1.5)


@pytest.mark.processes
def test_on_the_stiff_penalty_table_commands_5_ticks_late_track_and_8_bounce():
    # docs/bridge.md, "Timing": the latency the law tolerates depends on the contact's stiffness.
    on_time = _pressing(_episode("lockstep", "refbridge_delay5", delay=5))
    assert float(np.sqrt(np.mean((on_time - 10.0) ** 2))) < 0.1
    bouncing = _pressing(_episode("lockstep", "refbridge_delay8", delay=8))
    assert float(np.min(bouncing)) == 0.0  # the tool leaves the table
    assert float(np.sqrt(np.mean((bouncing - 10.0) ** 2))) > 2.0
