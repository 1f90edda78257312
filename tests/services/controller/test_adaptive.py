"""The paper's linear adaptation laws (services/controller/adaptive.py)."""

import numpy as np
import pytest

from common.errors import ConfigError
from services.controller.adaptive import AdaptationLaw, adaptation_scales, scaled
from services.controller.config import ControllerConfig

K_MAX = ControllerConfig().k_trans_n_per_m


def test_normal_mode_holds_the_maximum():
    law = AdaptationLaw()
    for t in (0.0, 1.0, 100.0):
        assert law.update(t) == 1.0
    assert law.at_max


def test_adaptive_mode_is_the_papers_linear_drop():
    # K(t) = max(K(t0) − α(t − t0), 0), α = K_max / drop_s, from K(t0) = K_max.
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 2.0)
    assert law.mode == "adaptive"
    alpha = K_MAX / 0.25
    for t in (2.0, 2.05, 2.1, 2.2, 2.25, 2.3, 5.0):
        expected = max(K_MAX - alpha * (t - 2.0), 0.0)
        assert scaled(K_MAX, law.update(t)) == pytest.approx(expected, abs=1e-9)
    assert not law.at_max


def test_recovery_mode_is_the_papers_linear_rise():
    # K(t) = min(K(t0) + β(t − t0), K_max), β = K_max / recover_s, from K(t0) = 0.
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 0.0)
    law.set_mode("recovery", 1.0)
    assert law.mode == "recovery"
    beta = K_MAX / 3.0
    for t in (1.0, 1.5, 2.5, 3.9, 4.0, 4.5, 10.0):
        expected = min(0.0 + beta * (t - 1.0), K_MAX)
        assert scaled(K_MAX, law.update(t)) == pytest.approx(expected, abs=1e-9)
    assert law.at_max
    assert law.mode == "recovery"  # only the supervisor declares "normal" again


def test_switching_mid_ramp_starts_the_new_ramp_from_the_current_value():
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 0.0)
    law.set_mode("recovery", 0.1)  # t0 = 0.1 s, K(t0) = 1 − 0.1 / 0.25 = 0.6
    assert law.update(0.1) == pytest.approx(0.6, abs=1e-12)
    assert law.update(0.4) == pytest.approx(0.6 + 0.3 / 3.0, abs=1e-12)
    law.set_mode("adaptive", 0.4)  # re-entry: t0 = 0.4 s, K(t0) = 0.7
    assert law.update(0.4) == pytest.approx(0.7, abs=1e-12)
    assert law.update(0.5) == pytest.approx(0.7 - 0.1 / 0.25, abs=1e-12)
    assert law.update(0.575) == pytest.approx(0.0, abs=1e-12)
    assert law.update(0.6) == 0.0


def test_setting_the_same_mode_again_does_not_restart_the_ramp():
    law = AdaptationLaw(drop_s=0.25)
    law.set_mode("adaptive", 0.0)
    law.set_mode("adaptive", 0.1)
    assert law.update(0.2) == pytest.approx(1.0 - 0.2 / 0.25, abs=1e-12)


def test_normal_mode_is_the_maximum_at_once():
    law = AdaptationLaw()
    law.set_mode("adaptive", 0.0)
    law.update(1.0)
    law.set_mode("normal", 1.0)
    assert law.scale == 1.0
    assert law.update(1.0) == 1.0


def test_scaled_goes_from_the_floor_to_the_maximum():
    assert scaled(90.0, 0.0, 9.0) == 9.0
    assert scaled(90.0, 1.0, 9.0) == 90.0
    assert scaled(90.0, 0.5, 9.0) == pytest.approx(49.5)


def test_bad_mode_names_the_allowed_ones():
    law = AdaptationLaw()
    with pytest.raises(ConfigError, match=r"'panic'.*allowed: normal, adaptive, recovery"):
        law.set_mode("panic", 0.0)
    with pytest.raises(ConfigError, match=r"'panic'.*allowed: normal, adaptive, recovery"):
        AdaptationLaw(mode="panic")


@pytest.mark.parametrize(
    "drop_s, recover_s", [(0.0, 3.0), (0.25, 0.0), (-1.0, 3.0), (0.25, -3.0), (np.nan, 3.0)]
)
def test_bad_adaptation_times_raise(drop_s, recover_s):
    with pytest.raises(ConfigError, match=r"must be > 0 s"):
        AdaptationLaw(drop_s=drop_s, recover_s=recover_s)


def test_the_scales_of_each_controller_kind():
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 0.0)
    assert adaptation_scales("adaptive", law, 0.1, 0.1) == pytest.approx((0.6, 0.6))
    assert adaptation_scales("fixed_stiff", law, 0.1, 0.1) == (1.0, 1.0)
    assert adaptation_scales("fixed_compliant", law, 0.1, 0.1) == (0.1, 1.0)
