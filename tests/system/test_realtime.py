"""Realtime as a mode of its own: the sim's command ages, ``comply eval --mode realtime`` and
``comply demo --realtime`` over real processes. Nothing here asserts timing: on a loaded
machine the ages and latencies change, their bookkeeping does not."""

from __future__ import annotations

import io
import json

import pytest

from common.errors import ConfigError
from common.scenario import load_scenario
from comply.cli import build_parser
from comply.launcher.detection import Detection
from comply.launcher.episode import run_eval, scenario_in_mode
from services.sim.config import SimServiceConfig
from services.sim.service import AGE_BUCKETS, FRESH_TICKS, CommandAges
from tests.support.paths import MODELS

MODELS = str(MODELS)

SCENARIO = """\
name = "rt_short"
duration_s = 3.0
seed = 0
mode = "lockstep"

[surface]
shape = "flat"

[task]
pattern = "circle"
size_m = 0.10
period_s = 4.0
force_n = 10.0
force_amplitude_n = 0.0

[[disturbances]]
kind = "collision"
at_s = 1.2
duration_s = 1.0
size_m = 0.04
lead_s = 0.3
"""


def test_command_ages_fold_into_buckets_that_sum_to_the_ticks():
    ages = CommandAges()
    for _ in range(3):
        ages.count_none()  # the start: no command yet
    for age in [0] * 5 + [1] * 80 + [2] * 6 + [4] * 3 + [7, 15, 21, 1500]:
        ages.count(age)
    s = ages.summary()
    assert s["ticks"] == 3 + 98 == sum(s["by_age"].values())
    assert s["by_age"] == {
        "0": 5,
        "1": 80,
        "2": 6,
        "3-5": 3,
        "6-10": 1,
        "11-20": 1,
        ">20": 2,
        "none": 3,
    }
    assert list(s["by_age"])[: len(AGE_BUCKETS)] == ["0", "1", "2", "3-5", "6-10", "11-20"]
    assert (s["p50_ticks"], s["max_ticks"]) == (1, 1500)
    assert s["p99_ticks"] == 1500  # nearest rank: the 98th of the 98 ages in order, exact
    assert s["fresh_max_age"] == FRESH_TICKS == 1
    assert s["no_fresh_share"] == pytest.approx((101 - 85) / 101, abs=1e-6)
    assert s["no_fresh_share_after_first"] == pytest.approx((98 - 85) / 98, abs=1e-6)


@pytest.mark.parametrize("window_s", [-1e-6, 0.00091, 0.002])
def test_a_command_window_beyond_the_period_is_refused(window_s):
    with pytest.raises(ConfigError, match=r"command_window_s = .*: expected .* \[0, 0\.0009\] s"):
        SimServiceConfig(command_window_s=window_s)
    assert SimServiceConfig(command_window_s=0.0).command_window_s == 0.0  # the window off


def test_command_ages_without_any_command():
    ages = CommandAges()
    assert ages.summary()["ticks"] == 0
    assert ages.summary()["no_fresh_share"] is None
    ages.count_none()
    s = ages.summary()
    assert (s["p50_ticks"], s["p99_ticks"], s["max_ticks"]) == (None, None, None)
    assert s["no_fresh_share"] == 1.0 and s["no_fresh_share_after_first"] is None
    json.dumps(s)  # strict JSON for the EPISODE line


def test_scenario_in_mode_is_the_same_scenario_but_for_its_mode(tmp_path):
    src = tmp_path / "src.toml"
    src.write_text(SCENARIO)
    out = tmp_path / "copies"
    out.mkdir()
    copy = load_scenario(scenario_in_mode(load_scenario(src), "realtime", out))
    original = load_scenario(src)
    assert copy.mode == "realtime" and original.mode == "lockstep"
    assert copy.name == original.name == "rt_short"  # the run's folder is the same
    assert copy.disturbances == original.disturbances and copy.task == original.task


def test_the_command_line_asks_for_realtime():
    assert build_parser("demo").parse_args(["demo", "--realtime"]).realtime
    assert not build_parser("demo").parse_args(["demo"]).realtime
    parser = build_parser("eval")
    assert parser.parse_args(["eval", "x.toml", "--mode", "realtime"]).mode == "realtime"
    assert parser.parse_args(["eval", "x.toml"]).mode is None


def test_comply_demo_realtime_runs_the_demo_in_realtime(monkeypatch, tmp_path, capsys):
    import comply.launcher.demo as demo

    seen = {}

    def fake_run_eval(path, controller, **kw):
        seen.update(kw, path=path)
        return 0, {"complete": True, "incomplete_reason": None}

    monkeypatch.setattr(demo, "run_eval", fake_run_eval)
    monkeypatch.setattr(demo, "print_evaluation", lambda result: None)
    monkeypatch.setattr(demo, "check_record_dir", lambda *a: None)
    runs = tmp_path / "repo"
    monkeypatch.setattr(demo, "REPO", runs)
    monkeypatch.setattr(demo, "RUNS_DIR", runs / "runs")
    monkeypatch.setattr(demo, "DEMO_SCENARIO", runs / "deploy" / "scenarios" / "demo.toml")
    args = build_parser("demo").parse_args(["demo", "--realtime", "--detector", "none"])
    assert demo.main(args) == 0
    assert seen["mode"] == "realtime"
    assert seen["path"].endswith("demo.toml")
    assert "in realtime" in capsys.readouterr().out
    args = build_parser("demo").parse_args(["demo", "--detector", "none"])
    demo.main(args)
    assert seen["mode"] is None  # the demo's own mode (lockstep)


@pytest.mark.processes
def test_a_realtime_eval_counts_every_tick_by_the_age_of_its_command(tmp_path):
    path = tmp_path / "rt_short.toml"
    path.write_text(SCENARIO)  # lockstep on file: run in realtime by the mode override
    detection = Detection(detector="bigru", models_dir=MODELS)  # the shipped set
    code, result = run_eval(
        str(path), "adaptive", out=io.StringIO(), detection=detection, mode="realtime"
    )
    assert code == 0, result.get("incomplete_reason")
    json.dumps(result)
    assert result["complete"] and result["mode"] == "realtime"
    ticks = 3000
    assert result["samples"]["ticks"] == result["samples"]["states"] == ticks
    # What lockstep evaluations have, whatever the timing gave.
    assert isinstance(result["false_alarms"], int)
    assert isinstance(result["resumed"], bool)
    [event] = result["events"]
    assert event["kind"] == "collision"
    for key in ("onset_s", "detected_s", "latency_ms", "stiffness_drop_ms", "resumed_s"):
        assert key in event
    loop = result["loop"]
    assert loop["mode"] == "realtime" and loop["period_us"]["p99_us"] is not None
    ages = loop["command_age"]
    assert ages["ticks"] == ticks == sum(ages["by_age"].values())
    # Held: no command yet, or the newest older than the watchdog (20 ticks).
    assert SimServiceConfig().watchdog_ticks == 20
    assert loop["held_ticks"] == ages["by_age"][">20"] + ages["by_age"]["none"]
    fresh = ages["by_age"]["0"] + ages["by_age"]["1"]
    assert ages["no_fresh_share"] == pytest.approx((ticks - fresh) / ticks, abs=1e-6)
    # The clock started once the controller had answered the state of tick 0.
    assert ages["by_age"]["none"] == 0 and loop["first_command_wait_s"] >= 0.0
    assert 0 <= ages["p50_ticks"] <= ages["p99_ticks"] <= ages["max_ticks"]
    taken, sent = loop["command_taken_after"], loop["command_sent_after"]
    assert 0 < taken["n"] <= ticks and sent["n"] + sent["unknown"] == taken["n"]
    # Each tick takes its commands the command window after publishing its state.
    assert taken["p50_us"] >= SimServiceConfig().command_window_s * 1e6
    assert isinstance(loop["commands_late"], int)
    # The supervisor's decisions are not waited for: no barrier in realtime.
    assert result["predictor"]["scores"] > 0


@pytest.mark.processes
def test_a_lockstep_eval_counts_every_tick_at_age_zero(tmp_path):
    path = tmp_path / "ls_short.toml"
    path.write_text('name = "ls_short"\nduration_s = 1.0\n')
    log = io.StringIO()
    code, result = run_eval(str(path), "adaptive", out=log)
    assert code == 0, (result["incomplete_reason"], log.getvalue()[-3000:])
    ages = result["loop"]["command_age"]
    assert ages["by_age"]["0"] == ages["ticks"] == 1000
    assert ages["no_fresh_share"] == 0.0 and ages["max_ticks"] == 0
    assert "command_sent_after" not in result["loop"]  # realtime only
