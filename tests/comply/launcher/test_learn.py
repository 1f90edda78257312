"""comply learn: its plan, verdicts, configuration and the paper's rounds."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ComplyError
from common.scenario import load_scenario


def test_learn_verdict_names_what_went_wrong() -> None:
    from comply.launcher.learn import verdict

    ok = {
        "events": [{"kind": "collision", "at_s": 10.0, "detected_s": 10.03, "resumed_s": 15.0}],
        "false_alarms": 0,
        "resumed": True,
    }
    assert verdict(ok) == []
    stuck = {
        "events": [{"kind": "drag", "at_s": 30.0, "detected_s": 30.1, "resumed_s": None}],
        "false_alarms": 2,
        "false_alarm_s": [12.0, 18.5],
        "resumed": False,
    }
    problems = verdict(stuck)
    assert any("stuck" in p for p in problems)
    assert any("2 detection(s) without interference (12.0, 18.5 s)" in p for p in problems)
    missed = {"events": [{"kind": "block", "at_s": 20.0, "onset_s": 20.2, "detected_s": None,
                          "resumed_s": 25.0}]}  # fmt: skip
    assert verdict(missed) == ["block at 20 s not detected"]
    untouched = {"events": [{**missed["events"][0], "onset_s": None}]}  # never reached
    assert verdict(untouched) == []


def test_learn_notes_detections_slower_than_the_papers_70_ms() -> None:
    from comply.launcher.learn import slow_detections, verdict

    events = [
        {"kind": "collision", "latency_ms": 9.0, "detected_s": 10.6, "resumed_s": 15.7},
        {"kind": "block", "latency_ms": 103.0, "detected_s": 20.9, "resumed_s": 24.4},
        {"kind": "drag", "latency_ms": 70.0, "detected_s": 30.1, "resumed_s": 35.9},
        {
            "kind": "friction",
            "at_s": 25.0,
            "latency_ms": None,
            "detected_s": None,
            "resumed_s": 25.0,
        },
    ]
    evaluation = {"events": events, "false_alarms": 0, "resumed": True}
    assert slow_detections(evaluation) == ["block seen 103 ms after its onset (over 70 ms)"]
    assert slow_detections(evaluation, limit_ms=5) == [
        "collision seen 9 ms after its onset (over 5 ms)",
        "block seen 103 ms after its onset (over 5 ms)",
        "drag seen 70 ms after its onset (over 5 ms)",
    ]
    assert verdict(evaluation) == ["friction at 25 s not detected"]  # slow is not a failure


def test_learns_collection_config_is_the_users_with_uninterruptible_recovery(tmp_path) -> None:
    from comply.config import load, render
    from comply.launcher.learn import collect_config

    user = tmp_path / "comply.toml"
    user.write_text("[controller]\nkp_force = 0.02\n[supervisor.detector]\nthreshold = -0.01\n")
    path = tmp_path / "collect.toml"
    path.write_text(render(collect_config(str(user))))
    config = load(path)
    assert config.supervisor.modes.interrupt_recovery is False
    # Judged and controlled as in the rounds otherwise.
    assert config.supervisor.detector == load(user).supervisor.detector
    assert config.controller.kp_force == 0.02 and config.sim == load(user).sim


def test_learn_passes_the_sample_period_and_window_to_every_model_it_trains() -> None:
    import argparse

    from comply.launcher.learn import add_arguments, plan_from_args
    from comply.training.train import TrainConfig

    p = argparse.ArgumentParser()
    add_arguments(p)
    demo = "deploy/scenarios/demo.toml"
    default = plan_from_args(p.parse_args([demo, "--start-models", "wipe@v7"]))
    assert (default.train.sample_period_s, default.train.window) == (
        TrainConfig.sample_period_s,
        TrainConfig.window,
    )
    args = [demo, "--start-models", "wipe@v7", "--sample-period-s", "0.01", "--window", "40"]
    plan = plan_from_args(p.parse_args([*args, "--score-every-ticks", "10"]))
    assert (plan.train.sample_period_s, plan.train.window, plan.score_every_ticks) == (0.01, 40, 10)
    assert plan.train.sigma_floor_n == 3.0 and plan.train.hop_ticks == 30  # the shipped options
    with pytest.raises(ComplyError, match="window"):
        plan_from_args(p.parse_args([demo, "--start-models", "wipe@v7", "--window", "1"]))


def test_learn_runs_every_episode_with_its_config_file(tmp_path, monkeypatch) -> None:
    import io
    from dataclasses import replace

    from comply.launcher import collect
    from comply.launcher import learn as learn_module
    from comply.launcher.learn import LearnPlan, learn

    seen = []

    def failing_episode(path, controller="adaptive", **kw):
        seen.append((controller, kw.get("config_file")))
        return 1, None

    monkeypatch.setattr(learn_module, "run_episode", failing_episode)
    monkeypatch.setattr(collect, "run_episode", failing_episode)
    config = tmp_path / "comply.toml"
    config.write_text("[controller]\nfeedforward_inertia = 1.0\n")
    demo, flat = "deploy/scenarios/demo.toml", "deploy/scenarios/flat.toml"
    rounds = LearnPlan(
        normal=(),
        disturbed=(demo,),
        start_models=("wipe@v7", "recovery@v6"),
        work_dir=str(tmp_path / "a"),
        config_file=str(config),
    )
    with pytest.raises(ComplyError, match="round 1"):
        learn(rounds, out=io.StringIO())
    normal = replace(rounds, normal=(flat,), start_models=(), work_dir=str(tmp_path / "b"))
    with pytest.raises(ComplyError, match="collecting"):
        learn(normal, out=io.StringIO())
    assert seen == [("adaptive", str(config)), ("fixed_stiff", str(config))]
    config.write_text("[controller]\nfeedforward_inertia = 3.0\n")
    with pytest.raises(ComplyError, match=r"controller\.feedforward_inertia"):
        learn(replace(rounds, work_dir=str(tmp_path / "c")), out=io.StringIO())
    assert not (tmp_path / "c").exists()  # refused before anything ran


def test_learn_wipes_a_surface_again_when_the_stop_came_in_stiff_wiping(tmp_path, monkeypatch):
    """A false alarm that left normal mode: stiff normal data of that scenario, a model of normal
    wiping (wipe2) added; a missed block: recovery data, a misbehaviour model (recovery2)."""
    import io

    from comply.launcher import learn as learn_mod

    slope, demo = "deploy/scenarios/slope.toml", "deploy/scenarios/demo.toml"
    fail = {
        slope: {"passed": False, "false_alarm_from": ["normal", "normal"],
                "problems": ["2 detection(s) without interference (5.0, 9.0 s)"]},
        demo: {"passed": False, "false_alarm_from": [],
               "problems": ["block at 20 s not detected"],
               "events": [{"kind": "block", "at_s": 20.0, "onset_s": 20.1, "detected_s": None,
                           "resumed_s": 25.0}]},
    }  # fmt: skip
    rounds, collected, trained = [], [], []

    def fake_round(k, models, plan, out):
        rounds.append(list(models))
        base = {"false_alarm_from": [], "problems": [], "passed": True, "events": []}
        return [
            {**base, **(fail[p] if k == 1 else {}), "path": p, "dataset": f"{p}-{k}.parquet"}
            for p in plan.disturbed
        ]

    def fake_normal(path, seed, out_dir, out, controller_config=None):
        collected.append((path, seed))
        return out_dir / f"{Path(path).stem}-s{seed}.parquet"

    def fake_train(paths, name, config, plan, out):
        trained.append((name, config.select, [Path(p).name for p in paths]))
        return f"{name}@v1"

    monkeypatch.setattr(learn_mod, "_round", fake_round)
    monkeypatch.setattr(learn_mod, "_normal_dataset", fake_normal)
    monkeypatch.setattr(learn_mod, "_collect_recoveries", lambda k, m, paths, plan, out: [])
    monkeypatch.setattr(learn_mod, "_misbehaviour_rows", lambda path: 10)
    monkeypatch.setattr(learn_mod, "_train", fake_train)
    plan = learn_mod.LearnPlan(
        normal=(), disturbed=(slope, demo), start_models=("wipe@v7", "recovery@v6"),
        work_dir=str(tmp_path), episodes=2,
    )  # fmt: skip
    report = learn_mod.learn(plan, out=io.StringIO())
    assert report["passed"] is True
    first = load_scenario(slope).seed
    assert collected == [(slope, first + 2), (slope, first + 3)]  # new seeds: round 1's
    assert trained == [
        ("wipe2", "normal", [f"slope-s{first + 2}.parquet", f"slope-s{first + 3}.parquet"]),
        ("recovery2", "misbehaviour", [f"{Path(demo).name}-1.parquet"]),
    ]
    assert rounds == [["wipe@v7", "recovery@v6"], ["wipe@v7", "recovery@v6", "wipe2@v1",
                                                   "recovery2@v1"]]  # fmt: skip
    assert report["rounds"][0]["collected_normal"][0].endswith(f"slope-s{first + 2}.parquet")
