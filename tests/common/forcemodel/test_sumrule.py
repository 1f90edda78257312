"""The sum rule and the mixture of several models (common/forcemodel/sumrule.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import ModelError
from common.forcemodel.sumrule import mixture_log_likelihood, mode_span, weights_in_mode


def test_mixture_log_likelihood_equals_the_direct_log_sum_exp():
    ll = [-3.2, -1.1, -7.5]
    w = [0.2, 0.5, 0.3]
    direct = math.log(sum(wi * math.exp(li) for wi, li in zip(w, ll, strict=True)))
    assert mixture_log_likelihood(ll, w) == pytest.approx(direct, rel=1e-12)
    uniform = math.log(sum(math.exp(li) for li in ll) / 3)
    assert mixture_log_likelihood(ll) == pytest.approx(uniform, rel=1e-12)


def test_the_newest_half_of_a_window_decides_who_judges():
    assert mode_span(660) == 330  # 20 samples of 33 ticks
    assert mode_span(7) == 4 and mode_span(1) == 1  # never empty


def test_weights_in_mode_zero_the_models_that_do_not_judge_the_window():
    modes = [None, ("adaptive", "recovery"), None]  # normal wiping, recovery, no selection
    w = [0.5, 0.3, 0.2]
    # stiff wiping: the recovery model does not judge
    np.testing.assert_allclose(weights_in_mode(w, modes, {"normal"}), [5 / 7, 0, 2 / 7])
    # any window reaching into adaptive or recovery: every model judges
    np.testing.assert_allclose(weights_in_mode(w, modes, {"recovery"}), w)
    np.testing.assert_allclose(weights_in_mode(w, modes, {"recovery", "normal"}), w)
    # nobody judges: every model does, with its own weight
    only_rec = [("adaptive", "recovery"), ("recovery",)]
    np.testing.assert_allclose(weights_in_mode([3.0, 1.0], only_rec, {"normal"}), [0.75, 0.25])
    with pytest.raises(ModelError, match="mode lists"):
        weights_in_mode([1.0], modes, {"normal"})


def test_mixture_log_likelihood_is_stable_for_very_negative_scores_and_exact_for_one_model():
    ll = [-5000.0, -5001.0]
    assert mixture_log_likelihood(ll) == pytest.approx(
        -5000.0 + math.log((1 + math.exp(-1.0)) / 2), rel=1e-12
    )
    assert mixture_log_likelihood([-123.456789]) == -123.456789  # exactly, not approximately
    assert mixture_log_likelihood([-123.456789], [4.0]) == -123.456789
