"""The abnormal score and the mode machine (services/supervisor/abnormal.py, modes.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.errors import ComplyError, ConfigError
from common.forcemodel.sumrule import relative_score
from common.scenario import load_scenario
from services.supervisor.abnormal import (
    AbnormalConfig,
    AbnormalScore,
    period_warning,
    score_period,
)
from services.supervisor.modes import ModeConfig, ModeMachine, Transition

DT = 0.01  # scoring period of these tests [s]
REF = 10.0


def test_abnormal_score_matches_the_formula_step_by_step() -> None:
    cfg = AbnormalConfig(threshold=-1.0, horizon_s=0.5)
    a = AbnormalScore(cfg)
    rng = np.random.default_rng(0)
    scores = rng.normal(REF, 5.0, size=200)
    expect, t_prev = 0.0, None
    for k, s in enumerate(scores):
        t = k * DT
        got = a.update(float(s), REF, t)
        if t_prev is not None:
            expect = expect * math.exp(-(t - t_prev) / 0.5) - max(0.0, REF - s) * (t - t_prev)
        t_prev = t
        assert got == pytest.approx(expect, rel=1e-12, abs=1e-12)
        assert got <= 0.0


def test_abnormal_score_does_not_drift_on_normal_scores() -> None:
    """Scores at or above the reference for a long time: A stays exactly 0."""
    a = AbnormalScore(AbnormalConfig())
    rng = np.random.default_rng(1)
    for k in range(100_000):
        a.update(REF + abs(rng.normal(0, 3)), REF, k * DT)
    assert a.value == 0.0 and not a.abnormal


def test_rare_small_deficits_decay_instead_of_accumulating() -> None:
    """One deficit of 5 every 2 s for 1000 s stays bounded near a single dip (no drift)."""
    cfg = AbnormalConfig(threshold=-1.0, horizon_s=0.5)
    a = AbnormalScore(cfg)
    low = []
    for k in range(100_000):
        s = REF - 5.0 if k % 200 == 0 else REF + 1.0
        low.append(a.update(s, REF, k * DT))
    # The bound is the geometric sum of one dip per 2 s decaying with τ = 0.5 s.
    assert min(low) >= -5.0 * DT / (1 - math.exp(-2.0 / 0.5)) - 1e-12
    assert not a.abnormal


def test_a_severe_drop_crosses_the_threshold_at_the_first_score() -> None:
    a = AbnormalScore(AbnormalConfig(threshold=-2.0))
    a.update(REF, REF, 0.0)
    a.update(REF - 500.0, REF, 1 / 30)
    assert a.abnormal


def test_relative_score_is_normal_if_any_model_is() -> None:
    refs, w = [5.0, -300.0], [0.5, 0.5]
    # Model 1 at its reference, model 2 hopeless: no deficit.
    assert relative_score([5.0, -1e4], refs, w) == pytest.approx(0.0)
    # Model 2, the broad one, at its reference: no deficit either, though its raw
    # log-likelihood is 305 nats below model 1's reference.
    assert relative_score([-1e4, -300.0], refs, w) == pytest.approx(0.0)
    # Both 10 nats below their references: a deficit of 10 − log 2.
    assert relative_score([-5.0, -310.0], refs, w) == pytest.approx(-10.0 + math.log(2.0))


def test_relative_score_sees_the_sharp_model_drop_that_a_broad_model_hides() -> None:
    # A collision: the sharp model drops 20 nats below its reference; the broad recovery model
    # still gives the window a likelihood far above the sharp model's reference.
    refs, w = [-55.0, -300.0], [0.5, 0.5]
    ll = [-75.0, -500.0]
    assert relative_score(ll, refs, w) == pytest.approx(-20.0, abs=1e-6)
    # The plain sum rule against the loosest reference saw nothing (the old formula).
    combined = math.log(0.5 * math.exp(ll[0]) + 0.5 * math.exp(ll[1]))
    assert combined > min(r + math.log(0.5) for r in refs)


def test_relative_score_weights_are_relative_to_the_largest() -> None:
    refs = [0.0, 0.0]
    # The low-weight model alone at its reference leaves a deficit of log(w_max / w).
    assert relative_score([0.0, -1e4], refs, [0.2, 0.8]) == pytest.approx(math.log(0.25))
    assert relative_score([-1e4, 0.0], refs, [0.2, 0.8]) == pytest.approx(0.0)
    assert relative_score([3.0], [1.0], [1.0]) == pytest.approx(2.0)


@pytest.mark.parametrize(
    "args",
    [([1.0], [1.0, 2.0], [1.0]), ([], [], []), ([1.0, 2.0], [0.0, 0.0], [0.0, 0.0])],
)
def test_relative_score_rejects_mismatched_inputs(args) -> None:
    with pytest.raises(ConfigError):
        relative_score(*args)


def test_the_period_warning_names_a_schedule_the_threshold_was_not_calibrated_for() -> None:
    cfg = AbnormalConfig(threshold=-0.01, score_every_ticks=33)  # the paper's 30 Hz
    # The default θ is calibrated for the predictor's default schedule: one default for both.
    from services.predictor.config import PredictorConfig

    assert AbnormalConfig().score_every_ticks == PredictorConfig().score_every_ticks == 11
    assert score_period([k * 33 for k in range(16)]) == 33
    # a loaded machine skips a score now and then: the median spacing is still 33 ticks
    assert score_period([0, 33, 66, 132, 165, 198, 231]) == 33
    assert score_period([1]) is None and score_period([1, 1]) is None
    assert period_warning(33, cfg) == "" and period_warning(None, cfg) == ""
    fast = period_warning(11, cfg)
    assert "every 11 ticks" in fast and "every 33" in fast and "0.33×" in fast
    assert "score_every_ticks" in fast
    assert "3×" in period_warning(100, cfg)
    assert period_warning(11, AbnormalConfig()) == ""
    assert "every 33 ticks" in period_warning(33, AbnormalConfig())


@pytest.mark.parametrize(
    "kw",
    [
        {"threshold": 0.0},
        {"threshold": math.nan},
        {"horizon_s": 0.0},
        {"reference": math.inf},
        {"score_every_ticks": 0},
        {"score_every_ticks": 1.5},
    ],
)
def test_abnormal_config_rejects_bad_values(kw) -> None:
    (key,) = kw
    with pytest.raises(ConfigError, match=rf"^{key} = .*: expected"):
        AbnormalConfig(**kw)


def test_mode_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match="probe_s"):
        ModeConfig(hold_s=3.0, probe_s=1.0)
    with pytest.raises(ConfigError, match="full_scale"):
        ModeConfig(full_scale=0.0)
    with pytest.raises(ConfigError, match=r"contact_force_n = -1.0: expected .* ≥ 0 N"):
        ModeConfig(contact_force_n=-1.0)
    with pytest.raises(ConfigError, match=r"contact_s = nan: expected .* ≥ 0 s"):
        ModeConfig(contact_s=float("nan"))


class Run:
    """Feeds a machine with scores at DT and a simple controller model of the scale."""

    def __init__(self, **mode_kw) -> None:
        self.m = ModeMachine(
            ModeConfig(ignore_before_s=0.0, **mode_kw), AbnormalConfig(threshold=-1.0)
        )
        self.t = 0.0
        self.scale = 1.0
        self.pressing_n = 10.0  # the sponge on the surface
        self.log: list[tuple[float, str, str]] = []

    def feed(self, seconds: float, score: float, recover_s: float = 1.0) -> None:
        for _ in range(round(seconds / DT)):
            self.t += DT
            tr = self.m.step(self.t, score, REF, self.scale, self.pressing_n)
            if tr is not None:
                self.log.append((round(tr.t_s, 4), tr.from_mode, tr.to_mode))
            if self.m.mode == "adaptive":
                self.scale = max(self.scale - DT / 0.25, 0.0)
            elif self.m.mode == "recovery":
                self.scale = min(self.scale + DT / recover_s, 1.0)
            else:
                self.scale = 1.0

    @property
    def path(self) -> list[str]:
        return [to for _, _, to in self.log]


def test_every_transition_in_order() -> None:
    r = Run()
    r.feed(1.0, REF + 1)
    assert r.path == []
    r.feed(0.05, REF - 500)  # collision
    assert r.path == ["adaptive"] and r.log[0][0] == pytest.approx(1.01)
    r.feed(1.0, REF + 1)  # calm again
    assert r.path == ["adaptive", "recovery"]
    t_recovery = r.log[1][0]
    assert t_recovery - r.log[0][0] >= 0.5 - 1e-9  # hold_s
    r.feed(2.0, REF + 1)
    assert r.path == ["adaptive", "recovery", "normal"]
    assert r.log[2][0] - t_recovery == pytest.approx(1.0, abs=2 * DT)  # the controller's ramp


def test_recovery_ends_only_with_the_sponge_on_the_surface() -> None:
    """Full stiffness with the tool in the air (a drag threw it off) is still recovery; it is
    normal once every score of contact_s pressed with at least contact_force_n."""
    r = Run()
    r.feed(0.1, REF - 500)
    r.feed(0.8, REF + 1)
    assert r.path == ["adaptive", "recovery"]
    r.pressing_n = 0.5  # below the default 1 N
    r.feed(2.0, REF + 1)
    assert r.path == ["adaptive", "recovery"] and r.scale == 1.0
    t_contact = r.t + DT  # the first score that presses
    r.pressing_n = 1.0
    r.feed(0.02, REF + 1)
    assert r.path[-1] == "recovery"  # 0.01 s of pressing: not yet the default 0.03 s
    r.feed(0.03, REF + 1)
    assert r.path[-1] == "normal"
    assert r.log[-1][0] == pytest.approx(t_contact + ModeConfig().contact_s)


def test_a_run_of_exactly_its_length_counts_on_the_float_clock() -> None:
    """hold_s, calm_s and contact_s each end exactly on time with scores every 10 ms at
    t = tick · 0.001 s, where 10.11 − 10.00 is 0.10999999999999943 and 10.11 − 10.01 and
    10.22 − 10.12 are 0.09999999999999964: each run below lasts its length only on a clock
    that allows for that."""
    m = ModeMachine(
        ModeConfig(ignore_before_s=0.0, hold_s=0.11, calm_s=0.1, contact_s=0.1),
        AbnormalConfig(threshold=-1.0),
    )
    assert m.step(9.99, REF + 1, REF, 1.0, pressing_n=0.0) is None
    assert m.step(10.0, REF - 500, REF, 1.0, pressing_n=0.0) is not None  # adaptive
    modes, tick = {}, 10_000
    while tick < 11_000:
        tick += 10
        scale = 1.0 if m.mode == "recovery" else 0.0
        pressing = 10.0 if tick >= 10_120 else 0.0
        tr = m.step(tick * 0.001, REF + 1, REF, scale, pressing_n=pressing)
        if tr is not None:
            modes[tr.to_mode] = tick
    # held 0.11 s and calm (from 10.01 s) 0.1 s at 10.11 s; pressing from 10.12 s, 0.1 s of
    # it at 10.22 s, at full scale since 10.12 s
    assert modes == {"recovery": 10_110, "normal": 10_220}


def test_one_pressing_score_in_the_air_does_not_end_recovery() -> None:
    """A tool braking in free air shows its inertia on the sensor for a sample or two; the
    run of pressing scores starts again after every one that does not press."""
    r = Run(contact_s=0.05)
    r.feed(0.1, REF - 500)
    r.feed(0.8, REF + 1)
    r.pressing_n = 0.0
    r.feed(2.0, REF + 1)
    assert r.path == ["adaptive", "recovery"] and r.scale == 1.0
    for _ in range(20):  # 0.04 s pressing, one score not: never 0.05 s in a row
        r.pressing_n = 2.0
        r.feed(0.04, REF + 1)
        r.pressing_n = float("nan")  # a sample that says nothing is no contact either
        r.feed(DT, REF + 1)
    assert r.path == ["adaptive", "recovery"]
    r.pressing_n = 2.0
    r.feed(0.07, REF + 1)
    assert r.path[-1] == "normal"


def test_a_light_task_needs_only_half_its_smallest_target_force() -> None:
    modes, detector = ModeConfig(), AbnormalConfig()
    assert ModeMachine(modes, detector).contact_force_n == 1.0
    assert ModeMachine(modes, detector, min_target_force_n=5.0).contact_force_n == 1.0
    assert ModeMachine(modes, detector, min_target_force_n=0.8).contact_force_n == 0.4
    assert ModeMachine(modes, detector, min_target_force_n=-2.0).contact_force_n == 0.0


def test_contact_force_zero_ends_recovery_at_full_stiffness_anywhere() -> None:
    r = Run(contact_force_n=0.0)
    r.pressing_n = -3.0  # pulled away from the surface
    r.feed(0.1, REF - 500)
    r.feed(3.0, REF + 1)
    assert r.path == ["adaptive", "recovery", "normal"]


def test_recovery_re_enters_adaptive_on_a_new_anomaly() -> None:
    r = Run()
    r.feed(0.1, REF - 500)
    r.feed(0.8, REF + 1)
    assert r.path == ["adaptive", "recovery"]
    r.feed(0.1, REF - 500)
    assert r.path == ["adaptive", "recovery", "adaptive"]
    r.feed(3.0, REF + 1)
    assert r.path[-1] == "normal"


def test_never_calm_probes_recovery_and_gets_stuck() -> None:
    """One model that finds every compliant window improbable: the robot cycles between
    adaptive and recovery and never resumes (paper, Fig. 5, one model)."""
    r = Run()
    r.feed(0.1, REF - 500)
    for _ in range(5):
        r.feed(2.5, REF - 100)  # still abnormal while compliant or ramping
    assert "normal" not in r.path
    assert r.path.count("recovery") >= 2
    assert all(a != b for a, b in zip(r.path, r.path[1:], strict=False))


def test_uninterruptible_recovery_runs_to_full_stiffness_and_normal_is_judged_again() -> None:
    """modes.interrupt_recovery = false (comply learn's collection episodes): the same scores
    that cycle the default machine let the robot reach normal, where they are judged again."""
    r = Run(interrupt_recovery=False)
    r.feed(0.1, REF - 500)
    for _ in range(2):
        r.feed(2.5, REF - 100)
    assert r.path[:4] == ["adaptive", "recovery", "normal", "adaptive"]
    assert r.log[2][0] - r.log[1][0] == pytest.approx(1.0, abs=2 * DT)  # the whole ramp


def test_mode_config_interrupt_recovery_must_be_a_bool() -> None:
    with pytest.raises(ConfigError, match="interrupt_recovery"):
        ModeConfig(interrupt_recovery="no")


def test_a_late_score_of_stiff_wiping_does_not_end_a_recovery() -> None:
    """Scores of a controller that had not applied the machine's mode yet (a predictor lagging
    behind): stiff, in contact, scale 1 — from before the adaptive phase — must not finish the
    recovery that followed it, nor count as calm; the first score of the controller in
    recovery at full scale does."""
    m = ModeMachine(ModeConfig(ignore_before_s=0.0), AbnormalConfig(threshold=-1.0))
    t = 0.0

    def score(value: float, mode: str, scale: float) -> Transition | None:
        nonlocal t
        t += DT
        return m.step(t, value, REF, scale, 10.0, mode)

    for _ in range(10):
        assert score(REF + 1, "normal", 1.0) is None
    assert score(REF - 500, "normal", 1.0).to_mode == "adaptive"
    for _ in range(100):  # calm, but every score is still of the stiff controller
        assert score(REF + 1, "normal", 1.0) is None
    assert m.mode == "adaptive" and m.stale_scores == 100
    n = 1  # the controller compliant: calm_s (0.3 s) of its scores end adaptive
    while (tr := score(REF + 1, "adaptive", 0.0)) is None:
        n += 1
    assert tr.to_mode == "recovery" and 30 <= n <= 32
    for _ in range(5):  # late scores of the compliant controller, then of the stiff one
        assert score(REF + 1, "adaptive", 0.0) is None
        assert score(REF + 1, "normal", 1.0) is None
    assert m.mode == "recovery"
    assert score(REF - 500, "normal", 1.0).to_mode == "adaptive"  # anomalies count, late or not
    t += 1.0  # past hold_s
    while (tr := score(REF + 1, "adaptive", 0.0)) is None:
        pass
    assert tr.to_mode == "recovery"
    assert score(REF + 1, "recovery", 1.0).to_mode == "normal"


@pytest.mark.parametrize("mode", [None, "unknown"])
def test_a_score_that_does_not_report_the_mode_is_taken_as_current(mode) -> None:
    r = Run()
    r.feed(0.1, REF - 500)
    r.feed(0.8, REF + 1)
    assert r.path == ["adaptive", "recovery"]
    r.scale = 1.0
    tr = r.m.step(r.t + DT, REF + 1, REF, 1.0, 10.0, mode)
    assert tr is not None and tr.to_mode == "normal" and r.m.stale_scores == 0


def test_mild_short_dip_is_ignored_but_a_sustained_one_is_not() -> None:
    r = Run()
    r.feed(0.03, REF - 20)  # 3 scores 20 below: A = −0.4 after decay, above −1
    assert r.path == []
    r.feed(1.0, REF + 1)
    r.feed(1.0, REF - 20)  # sustained
    assert r.path[:1] == ["adaptive"]


def test_nothing_is_judged_before_ignore_before_s() -> None:
    m = ModeMachine(ModeConfig(ignore_before_s=2.0), AbnormalConfig(threshold=-1.0))
    for k in range(150):
        assert m.step(k * DT, REF - 1e4, REF, 1.0) is None
    assert m.mode == "normal" and m.abnormal.value == 0.0
    assert m.step(2.0, REF - 1e4, REF, 1.0).to_mode == "adaptive"


# --- the detector replayed on recorded scores --------------------------------------------------


def test_replay_counts_alarms_resets_and_reports_the_lowest_normal_abnormal_score() -> None:
    from comply.replay import ScoreTrace, replay_trace

    t = np.arange(0.0, 10.0, 0.01)
    rel = np.zeros_like(t)
    rel[(t >= 3.995) & (t < 4.045)] = -10.0  # a mild dip in normal wiping: A reaches −0.5
    rel[(t >= 7.995) & (t < 8.495)] = -150.0  # a disturbance: −1.5, then −3 < −2
    trace = ScoreTrace(t, rel)
    rep = replay_trace(
        trace,
        AbnormalConfig(threshold=-2.0, horizon_s=1.0),
        ignore_before_s=3.0,
        windows_s=[(7.99, 9.5)],
    )
    assert rep.alarms_s[0] == pytest.approx(8.01)  # the second score of the disturbance
    assert len(rep.alarms_s) > 1  # A restarts from 0 after each alarm and crosses again
    assert all(7.99 <= a < 8.5 for a in rep.alarms_s)
    assert -0.6 < rep.min_normal < -0.4  # the dip, outside the disturbance window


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


def test_an_episode_passes_its_config_file_to_every_service() -> None:
    from comply.launcher.detection import Detection
    from comply.launcher.episode import episode_services

    plain = episode_services("s.toml", "adaptive", Detection())
    assert all("--config" not in args for args in plain.values())
    given = episode_services("s.toml", "adaptive", Detection(), config_file="comply.toml")
    assert set(given) == {"sim", "controller", "supervisor", "predictor"}
    for args in given.values():
        i = args.index("--config")
        assert args[i + 1] == str(Path("comply.toml").resolve())  # the services' cwd may differ
    i = plain["predictor"].index("--score-samples")
    assert plain["predictor"][i + 1] == "1" and "--reference-offset" not in plain["supervisor"]
    # The force_threshold baseline: |F − F_d| over its threshold, no tolerance beyond it.
    base = episode_services("s.toml", "adaptive", Detection(detector="force_threshold"))
    i = base["supervisor"].index("--reference-offset")
    assert float(base["supervisor"][i + 1]) == 0.0


def test_a_threshold_given_with_a_rate_is_taken_as_calibrated_for_it() -> None:
    import argparse

    from comply.launcher.detection import Detection
    from comply.launcher.episode import episode_services
    from services.supervisor.service import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    # The schedule alone: the default θ, calibrated for every 11 ticks, and a warning of it.
    rate_only = episode_services("s.toml", "adaptive", Detection(score_every_ticks=33))
    assert "--score-every-ticks" not in rate_only["supervisor"]
    args = parser.parse_args(rate_only["supervisor"])
    assert "every 33 ticks" in period_warning(33, config_from_args(args).detector)
    # Schedule and threshold: the threshold is for that schedule, so no warning.
    both = episode_services("s.toml", "adaptive", Detection(score_every_ticks=33, threshold=-0.01))
    detector = config_from_args(parser.parse_args(both["supervisor"])).detector
    assert detector.threshold == -0.01
    assert detector.score_every_ticks == 33
    assert period_warning(33, detector) == ""


def test_a_transition_carries_the_abnormal_score_it_was_decided_on() -> None:
    m = ModeMachine(ModeConfig(ignore_before_s=0.0), AbnormalConfig(threshold=-1.0))
    m.step(0.0, REF + 1, REF, 1.0)
    tr = m.step(DT, REF - 500, REF, 1.0)
    assert tr is not None and tr.to_mode == "adaptive"
    assert tr.abnormal_score == pytest.approx(-500 * DT) and tr.abnormal_score < -1.0
    assert m.abnormal.value == 0.0  # restarted for the next decision


def test_the_cause_shows_the_abnormal_score_beside_a_threshold_of_the_same_size() -> None:
    # A crossing just below θ = −0.01 must not read "-0.01 < -0.01" in the transition's cause.
    m = ModeMachine(ModeConfig(ignore_before_s=0.0), AbnormalConfig(threshold=-0.01))
    m.step(0.0, REF + 1, REF, 1.0)
    tr = m.step(0.033, REF - 0.38, REF, 1.0)  # deficit 0.38 nats for 33 ms: A = −0.01254
    assert tr is not None and tr.to_mode == "adaptive"
    assert tr.cause == "abnormal score -0.0125 < -0.01"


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


def test_replay_names_a_missing_model_instead_of_failing(tmp_path, capsys) -> None:
    import argparse

    from comply import replay

    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    args = parser.parse_args(["x.parquet", "--models", "nosuch", "--models-dir", str(tmp_path)])
    assert replay.main(args) == 2
    assert "no model 'nosuch'" in capsys.readouterr().err
    # Another rate with the default θ (calibrated for every 11 ticks) is warned of; with a
    # threshold given, that threshold is taken as calibrated for the rate.
    slow = ["x.parquet", "--models", "nosuch", "--models-dir", str(tmp_path)]
    slow += ["--score-every-ticks", "33"]
    assert replay.main(parser.parse_args(slow)) == 2
    assert "every 33 ticks" in capsys.readouterr().err
    assert replay.main(parser.parse_args([*slow, "--threshold", "-0.01"])) == 2
    assert "calibrated for" not in capsys.readouterr().err


def test_the_supervisors_command_line_overrides_its_config_file(tmp_path) -> None:
    import argparse

    from common.errors import ConfigError
    from services.supervisor.service import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--scenario", "s.toml"]
    default = config_from_args(parser.parse_args(base))
    assert (default.detector.threshold, default.detector.reference_offset) == (-0.0033, -0.5)
    path = tmp_path / "comply.toml"
    path.write_text(
        "[supervisor.detector]\nthreshold = -0.2\nreference_offset = -1.0\nhorizon_s = 2.0\n"
    )
    from_file = config_from_args(parser.parse_args([*base, "--config", str(path)]))
    assert (from_file.detector.threshold, from_file.detector.reference_offset) == (-0.2, -1.0)
    both = config_from_args(
        parser.parse_args([*base, "--config", str(path), "--reference-offset", "0"])
    )
    assert both.detector.reference_offset == 0.0 and both.detector.threshold == -0.2
    assert both.detector.horizon_s == 2.0  # the rest of the file stays
    with pytest.raises(ConfigError, match=r"command line: supervisor.detector.threshold = 0.5"):
        config_from_args(parser.parse_args([*base, "--threshold", "0.5"]))
    with pytest.raises(ConfigError, match=r"supervisor\.detector\.reference_offset = nan"):
        config_from_args(parser.parse_args([*base, "--reference-offset", "nan"]))
    path.write_text("[detector]\nthreshold = -0.2\n")  # the supervisor's keys need their table
    with pytest.raises(ConfigError, match=r"comply.toml: top-level key 'detector'"):
        config_from_args(parser.parse_args([*base, "--config", str(path)]))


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


def test_non_default_names_only_the_keys_a_config_changed() -> None:
    from common.config import non_default
    from services.controller.force_impedance import ControllerConfig
    from services.supervisor.config import SupervisorConfig

    assert non_default(ControllerConfig()) == {}
    changed = ControllerConfig(feedforward_inertia=1.0, kp_force=0.02)
    assert non_default(changed) == {"feedforward_inertia": 1.0, "kp_force": 0.02}
    nested = SupervisorConfig(modes=ModeConfig(hold_s=1.0))
    assert set(non_default(nested)) == {"modes"}  # a nested table is one key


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
