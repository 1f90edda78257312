"""comply results: the episodes behind docs/results.md and how their evaluations are rendered."""

from __future__ import annotations

import argparse

from comply import results
from comply.launcher.detection import NO_DETECTION


def test_each_section_runs_the_episodes_it_names(tmp_path):
    controller = results.jobs("controller", tmp_path, 1, 0)
    assert len(controller) == 5 * 2 * 3  # surfaces × constant / sine × controllers
    assert all(j.detection == NO_DETECTION for j in controller)
    shipped = results.jobs("shipped", tmp_path, 1, 0)
    assert [j.scenario for j in shipped] == results.disturbance_files()
    detectors = {j.detection.detector for j in results.jobs("baselines", tmp_path, 1, 0)}
    assert detectors == {"force_threshold", "momentum"}
    sampled = results.jobs("sampled", tmp_path, 2, 5)  # 2 normal + 2 disturbed, two model sets
    assert len(sampled) == 8
    assert {j.detection.models for j in sampled} == {"wipe,recovery", "envelope,recovery"}
    starts = results.jobs("starts", tmp_path, 1, 0)
    assert len(starts) >= 4 and all(j.scenario.stem.startswith("start_") for j in starts)


def test_the_demo_section_is_rendered_from_its_evaluation(tmp_path):
    event = {
        "kind": "collision", "at_s": 10.0, "onset_s": 10.65, "latency_ms": 9.0,
        "stiffness_drop_ms": 246.0, "resumed_s": 15.82,
    }  # fmt: skip
    demo = {
        "models": ["recovery@v6", "wipe@v7"], "events": [event], "false_alarms": 0,
        "force_rmse_n": 0.116, "path_rmse_m": 0.00101,
    }  # fmt: skip
    args = argparse.Namespace(n=10, seed=0)
    text = results.render({"demo/demo": demo}, args, tmp_path)
    assert "| collision | 10 | 9 | 246 | 15.82 |" in text
    assert "False alarms: 0." in text and "1.01 mm" in text
    assert all(len(line) <= 100 for line in text.splitlines() if not line.startswith("|"))


def test_the_starts_section_names_each_start_and_what_the_limits_did(tmp_path):
    from tests.support.paths import SCENARIOS

    evaluation = {
        "wiping_start_s": 7.539, "joint_speed_share_max": 0.2545, "false_alarms": 0,
        "force_rmse_n": 0.059, "path_rmse_m": 0.00101,
        "limit_ticks": {"position": 0, "velocity": 0, "velocity_clamp": 0, "torque": 0,
                        "torque_rate": 4},
        "_scenario_path": str(SCENARIOS / "start_left.toml"),
    }  # fmt: skip
    args = argparse.Namespace(n=10, seed=0)
    text = results.render({"starts/start_left": evaluation}, args, tmp_path)
    row = "| `start_left` | [1.2, 0.2, 0.3, -1.6, 0.4, 1.4, 0] | 7.54 | 25 | torque_rate 4 | 0 |"
    assert row in text
