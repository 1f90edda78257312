"""comply replay: the detector replayed on recorded datasets."""

from __future__ import annotations

import numpy as np
import pytest

from services.supervisor.abnormal import (
    AbnormalConfig,
)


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
