"""A robot description other than the default, end to end: the Panda as a torque-controlled
Franka with a raw F/T sensor presents it (the arm adds gravity itself, the wrench holds the tool's
weight), every service its own process, the scenario naming the description."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.support.descriptions import franka_like

SCENARIO = """\
name = "franka"
duration_s = 12.0
[task]
pattern = "circle"
force_n = 10.0
[[disturbances]]
kind = "collision"
at_s = 6.0
duration_s = 2.0
size_m = 0.04
lead_s = 0.3
[robot]
description = "franka.toml"
"""


def _evaluate(folder, text: str) -> dict:
    """``comply eval`` of the scenario ``text`` written to ``folder``: its evaluation."""
    scenario, out = folder / "scenario.toml", folder / "eval.json"
    scenario.write_text(text, encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "comply", "eval", str(scenario), "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.processes
def test_an_arm_that_adds_gravity_with_a_raw_sensor_wipes_and_detects_as_the_default(tmp_path):
    franka_like(tmp_path)
    result = _evaluate(tmp_path, SCENARIO)
    assert result["force_rmse_n"] < 0.2 and result["path_rmse_m"] < 0.002
    (collision,) = result["events"]
    assert collision["latency_ms"] is not None and collision["latency_ms"] <= 70
    assert result["false_alarms"] == 0 and result["resumed"]


@pytest.mark.processes
def test_the_ur5_wipes_and_the_shipped_models_detect_a_collision_on_it(tmp_path):
    result = _evaluate(tmp_path, SCENARIO.replace('"franka.toml"', '"ur5"'))
    assert result["force_rmse_n"] < 0.2 and result["path_rmse_m"] < 0.002
    assert result["joint_speed_over_limit_ticks"] == 0
    (collision,) = result["events"]
    assert collision["latency_ms"] is not None and collision["latency_ms"] <= 70
    assert result["false_alarms"] == 0 and result["resumed"]
