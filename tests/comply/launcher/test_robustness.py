"""`comply robustness`: the report of sampled episodes (comply/launcher/robustness.py)."""

from __future__ import annotations

import argparse
import io
import json

import pytest

from comply.launcher import robustness
from comply.sampler import sample_scenarios


def _event(kind, at_s, latency_ms=None, resumed_s=None, onset_s="at"):
    detected = None if latency_ms is None else at_s + latency_ms / 1e3
    return {"kind": kind, "at_s": at_s, "onset_s": at_s if onset_s == "at" else onset_s,
            "detected_s": detected, "latency_ms": latency_ms, "resumed_s": resumed_s}  # fmt: skip


def test_failures_name_every_reason():
    ok = {"complete": True, "false_alarms": 0, "events": [], "force_rmse_n": 0.3}
    assert robustness.failures(ok, 1.0) == []
    bad = {
        "complete": True,
        "false_alarms": 2,
        "false_alarm_s": [3.25, 7.5],
        "force_rmse_n": 1.4,
        "events": [_event("block", 10.0), _event("drag", 20.0, 50.0, None)],
    }
    why = robustness.failures(bad, 1.0)
    assert why == [
        "2 false alarm(s) at 3.2, 7.5 s",
        "block at 10.0 s not detected",
        "not resumed after the drag at 20.0 s",
        "force RMSE 1.40 N > 1 N",
    ]
    cut = {"complete": False, "incomplete_reason": "controller died", "events": []}
    assert robustness.failures(cut, 1.0) == ["incomplete: controller died"]
    assert robustness.failures({"exit_code": 3, "events": []}, 1.0) == ["comply eval exited with 3"]


def test_summary_counts_per_half_and_per_kind_of_disturbance():
    normal = sample_scenarios(2, seed=3)
    disturbed = sample_scenarios(1, seed=3, disturbances=True)
    d = disturbed[0]
    events = [
        _event(x.kind, x.at_s, 20.0 + 30.0 * i, x.at_s + 5.0) for i, x in enumerate(d.disturbances)
    ]
    runs = [
        (normal[0], {"false_alarms": 0, "force_rmse_n": 0.2, "events": [],
                     "compliant_without_cause_s": 0.0,
                     "predictor": {"relative_score_normal": {"min": 0.31}}}),
        (normal[1], {"false_alarms": 2, "false_alarm_s": [5.0, 9.0], "force_rmse_n": 0.5,
                     "events": [], "compliant_without_cause_s": 4.5}),
        (d, {"false_alarms": 0, "force_rmse_n": 0.4, "events": events}),
    ]  # fmt: skip
    s = robustness.summarize(runs, 1.0)
    assert s["normal"] == {
        "episodes": 2,
        "without_false_alarm": 1,
        "false_alarms": 2,
        "compliant_without_cause_s": 4.5,
        "force_rmse_n": {"median": 0.35, "p90": 0.47, "max": 0.5},
        "rmse_within": 2,
        "passed": 1,
        "lowest_relative_score": 0.31,  # of the episodes that report one
    }
    assert s["disturbed"]["passed"] == 1
    total = sum(k["n"] for k in s["by_kind"].values())
    assert total == len(d.disturbances)
    assert all(k["detected"] == k["n"] == k["resumed"] for k in s["by_kind"].values())
    assert set(s["failed"]) == {normal[1].name}
    text = robustness.report_text(s, "header")
    assert text.startswith("header\n") and normal[1].name in text


ENVELOPE = """
duration_s = 14.0
count = [1, 1]
kinds = ["collision"]
"""


KEPT = ("force_rmse_n", "path_rmse_m", "events", "false_alarms", "transitions", "complete")
"""What a lockstep episode gives whatever the machine does beside it (no timings)."""


@pytest.mark.processes
def test_comply_robustness_runs_sampled_episodes_and_writes_the_report(tmp_path):
    """Two jobs at a time, each episode its own processes and router; a lockstep episode run
    beside another gives what it gives alone."""
    from comply.cli import build_parser
    from comply.launcher.detection import detection_from_args
    from comply.launcher.episode import run_eval

    ranges = tmp_path / "envelope.toml"
    ranges.write_text(ENVELOPE)
    args = build_parser("robustness").parse_args(
        ["robustness", "--n", "1", "--seed", "4", "--ranges", str(ranges), "--out",
         str(tmp_path / "out"), "--detector", "force_threshold", "--jobs", "2"]
    )  # fmt: skip
    out = io.StringIO()
    code = robustness.main(args, detection_from_args(args), out, io.StringIO())
    summary = json.loads((tmp_path / "out" / "robustness.json").read_text())
    assert code == (1 if summary["failed"] else 0)
    assert summary["normal"]["episodes"] == 1 and summary["disturbed"]["episodes"] == 1
    assert summary["by_kind"]["collision"]["n"] == 1
    names = sorted(p.stem for p in (tmp_path / "out" / "eval").glob("*.json"))
    assert names == ["sample-s4-d000", "sample-s4-n000"]
    for name in names:
        result = json.loads((tmp_path / "out" / "eval" / f"{name}.json").read_text())
        assert result["complete"] and result["exit_code"] == 0
    assert (tmp_path / "out" / "robustness.md").read_text() in out.getvalue()
    alone_code, alone = run_eval(
        str(tmp_path / "out" / "scenarios" / "sample-s4-d000.toml"),
        "adaptive",
        out=io.StringIO(),
        detection=detection_from_args(args),
    )
    beside = json.loads((tmp_path / "out" / "eval" / "sample-s4-d000.json").read_text())
    assert alone_code == 0
    assert {k: alone[k] for k in KEPT} == {k: beside[k] for k in KEPT}


def test_bad_arguments_are_refused(tmp_path):
    p = argparse.ArgumentParser()
    robustness.add_arguments(p)
    err = io.StringIO()
    args = p.parse_args(["--n", "0", "--out", str(tmp_path)])
    assert robustness.main(args, None, io.StringIO(), err) == 2
    assert "--n must be 1 to 1000" in err.getvalue()
    args = p.parse_args(["deploy/scenarios/demo.toml", "deploy/scenarios/demo.toml"])
    assert robustness.main(args, None, io.StringIO(), err) == 2
    assert "two of the files have the same scenario name" in err.getvalue()
    args = p.parse_args([str(tmp_path / "none.toml")])
    assert robustness.main(args, None, io.StringIO(), err) == 2


def test_a_friction_patch_may_go_undetected_but_not_leave_the_robot_stuck():
    ok = {"false_alarms": 0, "events": [_event("friction", 10.0, None, 10.0)]}
    assert robustness.failures(ok, 1.0) == []
    stuck = {"false_alarms": 0, "events": [_event("friction", 10.0, 30.0, None)]}
    assert robustness.failures(stuck, 1.0) == ["not resumed after the friction at 10.0 s"]
    lost = {"false_alarms": 0, "events": [_event("lose_contact", 10.0, None, 12.0)]}
    assert robustness.failures(lost, 1.0) == ["lose_contact at 10.0 s not detected"]


def test_an_obstacle_the_tool_never_touched_is_neither_a_detection_nor_a_miss():
    untouched = _event("block", 14.0, None, 16.0, onset_s=None)
    evaluation = {"false_alarms": 0, "force_rmse_n": 0.3, "events": [untouched]}
    assert robustness.failures(evaluation, 1.0) == []
    d = sample_scenarios(1, seed=3, disturbances=True)[0]
    evaluation["events"] = [
        _event(x.kind, x.at_s, None, x.at_s + 3, onset_s=None) for x in d.disturbances
    ]
    kinds = robustness.summarize([(d, evaluation)], 1.0)["by_kind"]
    for x in d.disturbances:
        kind = robustness._drag_kind({"kind": x.kind}, x)
        if x.kind in ("collision", "block"):
            assert kinds[kind]["untouched"] >= 1 and kinds[kind]["n"] == 0
        else:  # a drag acts at its start whatever the onset field says
            assert kinds[kind]["n"] >= 1
