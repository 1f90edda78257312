"""The abnormal score and the mode machine (services/supervisor/abnormal.py, modes.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import ConfigError
from common.forcemodel.sumrule import relative_score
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


def test_non_default_names_only_the_keys_a_config_changed() -> None:
    from common.config import non_default
    from services.controller.force_impedance import ControllerConfig
    from services.supervisor.config import SupervisorConfig

    assert non_default(ControllerConfig()) == {}
    changed = ControllerConfig(feedforward_inertia=1.0, kp_force=0.02)
    assert non_default(changed) == {"feedforward_inertia": 1.0, "kp_force": 0.02}
    nested = SupervisorConfig(modes=ModeConfig(hold_s=1.0))
    assert set(non_default(nested)) == {"modes"}  # a nested table is one key


def test_nothing_is_judged_until_the_wiping_has_run_and_a_compliant_arm_still_recovers() -> None:
    """A start away from the path: the pattern starts at 6 s (after the approach). Abnormal
    scores before 8 s change nothing; after, they do. A machine that begins compliant (a
    restart) while the wiping is young still probes its way to recovery."""
    m = ModeMachine(ModeConfig(), AbnormalConfig(threshold=-1.0))
    for k in range(1, 795):  # to 7.94 s
        t = k * DT
        wiping = max(0.0, t - 6.0)  # the score's phase times the pattern's period
        assert m.step(t, REF - 500, REF, 1.0, 10.0, "normal", wiping) is None
    assert m.wiping_start_s == pytest.approx(6.0, abs=1e-9)
    t = 8.01
    assert m.step(t, REF - 500, REF, 1.0, 10.0, "normal", t - 6.0).to_mode == "adaptive"
    young = ModeMachine(ModeConfig(), AbnormalConfig(threshold=-1.0))
    young.begin("adaptive", 3.2)
    seen = []
    for k in range(321, 600):  # 3.21 to 5.99 s, the wiping 0.1 s old and paused (compliant)
        tr = young.step(k * DT, REF + 1, REF, 0.0, 0.0, "adaptive", 0.1)
        seen += [tr.to_mode] if tr else []
    assert seen == ["recovery"]
