"""Episode metrics (comply/evaluation.py) and `comply eval` over real processes."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from common.pattern import pattern_uv
from common.scenario import scenario_from_dict
from comply.evaluation import EvalConfig, normal_mask, path_distance_m, rms
from comply.launcher.episode import run_eval


def _scenario(disturbances=(), duration_s=10.0):
    return scenario_from_dict(
        {"name": "e", "duration_s": duration_s, "disturbances": list(disturbances)}
    )


def test_normal_mask_excludes_warmup_disturbances_and_their_recovery():
    sc = _scenario([{"kind": "drag", "at_s": 4.0, "duration_s": 1.0}])
    t = np.arange(0.0, 10.0, 0.5)
    mask = normal_mask(t, sc.disturbances, EvalConfig(warmup_s=2.0, after_disturbance_s=3.0))
    expected = (t >= 2.0) & ~((t >= 4.0) & (t < 8.0))
    np.testing.assert_array_equal(mask, expected)


def test_normal_mask_also_follows_the_mode():
    t = np.array([3.0, 4.0, 5.0])
    modes = np.array(["normal", "adaptive", "normal"])
    np.testing.assert_array_equal(normal_mask(t, (), EvalConfig(), modes), [True, False, True])


def test_path_distance_is_the_in_plane_distance_to_the_circle():
    sc = _scenario()
    anchor, R = np.array([0.5, 0.0, 0.2]), np.eye(3)
    r = 0.5 * sc.task.size_m
    # On the circle, 1 cm outside it, 2 cm inside it, and 5 cm above a path point (the normal
    # direction belongs to the force task, so it does not count).
    on = anchor + np.r_[pattern_uv("circle", sc.task.size_m, 0.7), 0.0]
    out = anchor + np.array([r + 0.01, 0.0, 0.0])
    inside = anchor + np.array([0.0, r - 0.02, 0.0])
    above = on + np.array([0.0, 0.0, 0.05])
    d = path_distance_m(np.stack([on, out, inside, above]), sc.task, anchor, R, samples=20000)
    np.testing.assert_allclose(d, [0.0, 0.01, 0.02, 0.0], atol=2e-5)


def test_rms():
    assert rms(np.array([3.0, -4.0])) == pytest.approx(np.sqrt(12.5))
    assert rms(np.array([])) is None


@pytest.mark.processes
def test_comply_eval_over_processes(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text('name = "short"\nduration_s = 3.0\n')
    code, result = run_eval(str(path), "adaptive", out=io.StringIO())
    assert code == 0
    json.dumps(result)  # plain types only
    for key in (
        "scenario",
        "seed",
        "mode",
        "duration_s",
        "force_rmse_n",
        "path_rmse_m",
        "peak_contact_force_n",
        "false_alarms",
        "events",
        "stiffness_drop_ms",
        "resumed",
        "loop",
        "realtime_factor",
        "models",
    ):
        assert key in result
    assert result["samples"]["states"] == result["samples"]["telemetry"] == 3000
    # One second of wiping after the warm-up: pressing at 10 N on the path.
    assert result["force_rmse_n"] < 0.5
    assert result["path_rmse_m"] < 0.005
    assert 5.0 < result["peak_contact_force_n"] < 40.0


def _timeline(segments, dt=0.001):
    """Telemetry arrays from (duration_s, mode, scale_start, scale_end) segments."""
    t, modes, scale = [], [], []
    t0 = 0.0
    for dur, mode, s0, s1 in segments:
        n = round(dur / dt)
        t.extend(t0 + dt * np.arange(n))
        modes.extend([mode] * n)
        scale.extend(np.linspace(s0, s1, n))
        t0 += n * dt
    return np.array(t), np.array(modes), np.array(scale)


def _events(duration_s, disturbances, segments, onsets_s=None) -> dict:
    """``disturbance_events`` of a scenario with ``disturbances`` and a ``_timeline``."""
    from common.scenario import scenario_from_dict
    from comply.evaluation import disturbance_events

    sc = scenario_from_dict({"name": "x", "duration_s": duration_s, "disturbances": disturbances})
    return disturbance_events(sc.disturbances, onsets_s or {}, *_timeline(segments))


def test_disturbance_events_from_a_timeline() -> None:
    out = _events(
        30.0,
        [
            {"kind": "collision", "at_s": 10.0, "duration_s": 2.0},
            {"kind": "drag", "at_s": 20.0, "duration_s": 2.0},
        ],
        [
            (5.0, "normal", 1, 1),
            (0.2, "adaptive", 1, 0.2),  # false alarm at 5.0 s
            (4.98, "normal", 1, 1),
            # collision: onset 10.10 s, detected 10.18 s, compliant 0.25 s later
            (0.25, "adaptive", 1.0, 0.0),
            (1.77, "adaptive", 0.0, 0.0),
            (3.0, "recovery", 0.0, 1.0),
            (4.8, "normal", 1, 1),
            (0.25, "adaptive", 1.0, 0.0),  # the drag, from 20.0 s: never recovered
            (3.75, "adaptive", 0.0, 0.0),
        ],
        {0: 10.10},
    )
    e0, e1 = out["events"]
    assert e0["detected_s"] == pytest.approx(10.18, abs=1e-9)
    assert e0["latency_ms"] == pytest.approx(80.0, abs=0.01)
    # linspace(1, 0, 250): the first sample ≤ 0.02 is number 245 (1 − 245/249 = 0.016).
    assert e0["compliant_s"] == pytest.approx(10.18 + 0.245, abs=1e-9)
    assert e0["resumed_s"] == pytest.approx(15.2, abs=2e-3)
    assert e1["detected_s"] == pytest.approx(20.0, abs=1e-9)
    assert e1["latency_ms"] == pytest.approx(0.0, abs=0.01)  # no onset given: from at_s
    assert e1["resumed_s"] is None
    assert out["false_alarms"] == 1 and out["false_alarm_s"] == [5.0]
    assert out["resumed"] is False
    assert out["stiffness_drop_ms"] == pytest.approx(245.0, abs=0.05)


def test_resuming_only_after_the_next_disturbance_does_not_count_for_the_first() -> None:
    first, second = _events(
        30.0,
        [
            {"kind": "collision", "at_s": 10.0, "duration_s": 2.0},
            {"kind": "block", "at_s": 20.0, "duration_s": 2.0},
        ],
        [
            (10.1, "normal", 1, 1),
            (14.9, "adaptive", 0.0, 0.0),  # compliant from the collision through the block
            (5.0, "normal", 1, 1),  # back at 25 s
        ],
    )["events"]
    assert first["resumed_s"] is None
    assert second["resumed_s"] == pytest.approx(25.0, abs=2e-3)


def test_a_stiff_robot_off_the_surface_has_not_resumed() -> None:
    from common.scenario import scenario_from_dict
    from comply.evaluation import disturbance_events

    sc = scenario_from_dict(
        {"name": "x", "duration_s": 20.0, "disturbances": [{"kind": "drag", "at_s": 5.0}]}
    )
    t, modes, scale = _timeline(
        [(5.0, "normal", 1, 1), (5.0, "adaptive", 0.0, 0.0), (10.0, "normal", 1, 1)]
    )
    contact = t < 5.0  # thrown off the table: back at full stiffness from 10 s, in the air
    assert disturbance_events(sc.disturbances, {}, t, modes, scale)["events"][0][
        "resumed_s"
    ] == pytest.approx(10.0, abs=2e-3)  # contact not known: not required
    off = disturbance_events(sc.disturbances, {}, t, modes, scale, contact=contact)
    assert off["events"][0]["resumed_s"] is None
    contact |= t >= 13.5  # it lands at 13.5 s
    on = disturbance_events(sc.disturbances, {}, t, modes, scale, contact=contact)
    assert on["events"][0]["resumed_s"] == pytest.approx(13.5, abs=2e-3)
    with pytest.raises(ValueError, match="contact has"):
        disturbance_events(sc.disturbances, {}, t, modes, scale, contact=contact[:-1])


def test_a_missed_disturbance_has_no_detection() -> None:
    out = _events(10.0, [{"kind": "block", "at_s": 3.0}], [(10.0, "normal", 1, 1)])
    assert out["events"][0]["detected_s"] is None and out["events"][0]["latency_ms"] is None
    assert out["false_alarms"] == 0 and out["resumed"] is True


def test_decision_false_alarms_are_the_supervisor_switches_outside_disturbances():
    from comply.evaluation import ModeSwitch, decision_false_alarms

    sc = _scenario([{"kind": "block", "at_s": 4.0, "duration_s": 1.0}], duration_s=20.0)
    switches = [
        ModeSwitch(1.0, "adaptive"),  # before the block: false
        ModeSwitch(2.0, "recovery"),
        ModeSwitch(4.2, "adaptive"),  # the block's detection
        ModeSwitch(6.0, "normal"),
        ModeSwitch(9.9, "adaptive"),  # within the block's recovery (5 + 5 s): not false
        ModeSwitch(10.0, "adaptive"),  # after it: false
    ]
    assert decision_false_alarms(switches, sc.disturbances) == [1.0, 10.0]
    assert decision_false_alarms(
        switches, sc.disturbances, EvalConfig(after_disturbance_s=4.0)
    ) == [
        1.0,
        9.9,
        10.0,
    ]


def test_each_false_alarm_names_the_mode_it_stopped():
    from comply.evaluation import (
        ModeSwitch,
        decision_false_alarms,
        false_alarm_origins,
    )

    sc = _scenario([{"kind": "block", "at_s": 8.0, "duration_s": 1.0}], duration_s=30.0)
    switches = [
        ModeSwitch(1.0, "adaptive"),  # stiff wiping stopped: from normal
        ModeSwitch(2.0, "recovery"),
        ModeSwitch(3.0, "adaptive"),  # a recovery interrupted
        ModeSwitch(3.5, "recovery"),
        ModeSwitch(5.0, "normal"),
        ModeSwitch(8.1, "adaptive"),  # the block: not false, not listed
        ModeSwitch(9.0, "recovery"),
        ModeSwitch(16.0, "normal"),
        ModeSwitch(20.0, "adaptive"),  # from normal again
    ]
    assert decision_false_alarms(switches, sc.disturbances) == [1.0, 3.0, 20.0]
    assert false_alarm_origins(switches, sc.disturbances) == ["normal", "recovery", "normal"]
    assert false_alarm_origins([], sc.disturbances) == []


def test_compliant_without_cause_counts_soft_time_outside_the_windows():
    from comply.evaluation import compliant_without_cause_s

    sc = _scenario([{"kind": "drag", "at_s": 4.0, "duration_s": 1.0}], duration_s=20.0)
    t = np.arange(0.0, 20.0, 0.001)
    scale = np.ones_like(t)
    scale[(t >= 1.0) & (t < 3.0)] = 0.5  # soft from 1 s; warm-up (2 s) left out: 1 s counts
    scale[(t >= 4.5) & (t < 12.0)] = 0.01  # the drag and its recovery (to 10 s) left out: 2 s
    cfg = EvalConfig(warmup_s=2.0, after_disturbance_s=5.0)
    assert compliant_without_cause_s(t, scale, sc.disturbances, cfg) == pytest.approx(3.0, abs=2e-3)
    assert compliant_without_cause_s(t, np.ones_like(t), sc.disturbances, cfg) == 0.0
    assert compliant_without_cause_s(t[:1], scale[:1], sc.disturbances, cfg) == 0.0


ALWAYS_ALARMED = """
name = "always_alarmed"
duration_s = 8.0
"""


@pytest.mark.processes
@pytest.mark.parametrize("controller", ["fixed_stiff", "adaptive"])
def test_false_alarms_count_the_detector_whatever_the_controller_applies(tmp_path, controller):
    """A force-threshold detector at 0.01 N calls every normal tick abnormal. A fixed-gain
    controller applies none of its switches: they are false alarms all the same, and the
    robot was never compliant; the adaptive controller applies each and goes soft."""
    from comply.launcher.detection import Detection

    path = tmp_path / "always_alarmed.toml"
    path.write_text(ALWAYS_ALARMED)
    detection = Detection(detector="force_threshold", force_threshold_n=0.01)
    code, result = run_eval(str(path), controller, out=io.StringIO(), detection=detection)
    assert code == 0, result
    assert result["false_alarms"] >= 1, result["transitions"]
    assert len(result["false_alarm_s"]) == result["false_alarms"]
    if controller == "fixed_stiff":
        assert result["applied_false_alarms"] == 0
        assert result["compliant_without_cause_s"] == 0.0
    else:
        assert result["applied_false_alarms"] == result["false_alarms"]  # lockstep: each applied
        assert result["compliant_without_cause_s"] > 0.5
