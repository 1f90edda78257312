"""The closed loop over real processes: a disturbance detected, compliance, recovery, resumption.

(The fail-safe over processes — a link to the predictor cut — is in
``tests/system/test_multihost.py``.)

The test runs a short lockstep episode with every service as its own process (router, sim,
controller, predictor with the shipped models, supervisor) through ``comply eval``'s code path
and checks the evaluation DESIGN.md defines. Lockstep: the figures do not depend on the
machine's speed, only the run time does.
"""

from __future__ import annotations

import io

import pytest

from comply.launcher.detection import Detection
from comply.launcher.episode import run_eval
from tests.support.paths import MODELS as MODELS_DIR

pytestmark = pytest.mark.processes

MODELS = str(MODELS_DIR)

# The defaults of docs/scenarios.md: lockstep, seed 0, flat table, a 10-cm circle every 4 s at
# 10 N, a 4-cm box placed 0.3 s ahead of the tool.
COLLISION = """
name = "closed_loop"
duration_s = 14.0
[[disturbances]]
kind = "collision"
at_s = 5.0
duration_s = 1.5
"""


@pytest.fixture(scope="module")
def collision_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("closed_loop") / "closed_loop.toml"
    path.write_text(COLLISION)
    detection = Detection(detector="bigru", models_dir=MODELS)  # the shipped set
    code, result = run_eval(str(path), "adaptive", out=io.StringIO(), detection=detection)
    assert code == 0, result
    return result


def test_a_collision_is_detected_and_the_robot_goes_compliant(collision_run):
    result = collision_run
    (event,) = result["events"]
    assert event["kind"] == "collision" and event["onset_s"] is not None
    assert event["detected_s"] is not None, result["transitions"]
    assert 0.0 <= event["latency_ms"] <= 70.0
    assert event["stiffness_drop_ms"] is not None and event["stiffness_drop_ms"] <= 300.0
    assert result["failsafe_decisions"] == 0
    modes = [t["mode"] for t in result["transitions"]]
    assert modes[:2] == ["normal", "adaptive"]
    assert "recovery" in modes  # it tried to come back


def test_after_the_collision_the_task_resumes_at_full_stiffness(collision_run):
    result = collision_run
    (event,) = result["events"]
    assert event["resumed_s"] is not None, result["transitions"]
    assert result["resumed"] is True
    assert result["false_alarms"] == 0, result["transitions"]
    assert [t["mode"] for t in result["transitions"]][-1] == "normal"
