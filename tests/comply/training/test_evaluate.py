"""Offline metrics of force models (comply/training/evaluate.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from comply.training.dataset import Windows
from comply.training.evaluate import (
    average_ranks,
    coverage_3sigma,
    roc_auc,
    standardised_rms,
    window_outputs,
)
from tests.support.forcemodel import tiny_net


def test_window_outputs_equal_the_nets_window_score_and_predict():
    """The one-pass helper of training and model-eval gives what ForceNet's own methods give."""
    net = tiny_net()
    g = torch.Generator().manual_seed(5)
    v = torch.randn(7, net.config.window, 6, generator=g) * 0.1
    f = torch.randn(7, net.config.window, 3, generator=g) * 3.0 + 10.0
    w = Windows(v.numpy(), f.numpy(), np.zeros(7, np.int64), np.arange(7))
    scores, mean, std = window_outputs(net, w, batch=3)  # batches of 3, 3 and 1 windows
    with torch.no_grad():
        m, s = net.predict(v)
        np.testing.assert_allclose(scores, net.window_score(v, f).numpy(), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(mean, m[:, -1].numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(std, s[:, -1].numpy(), rtol=1e-6, atol=1e-6)
    assert scores.dtype == mean.dtype == np.float64 and mean.shape == (7, 3)
    empty = window_outputs(net, Windows(w.v[:0], w.f[:0], w.source[:0], w.end_tick[:0]))
    assert [a.shape for a in empty] == [(0,), (0, 3), (0, 3)]


def test_roc_auc_equals_the_pairwise_definition_with_ties():
    rng = np.random.default_rng(1)
    pos = rng.integers(0, 6, size=40).astype(float) + 1.0  # many ties, shifted up
    neg = rng.integers(0, 6, size=55).astype(float)
    pairs = pos[:, None] - neg[None, :]
    direct = (np.sum(pairs > 0) + 0.5 * np.sum(pairs == 0)) / pairs.size
    assert roc_auc(pos, neg) == pytest.approx(direct, abs=1e-12)
    assert roc_auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert roc_auc(np.array([0.0]), np.array([1.0])) == 0.0
    assert roc_auc(np.array([1.0, 1.0]), np.array([1.0])) == 0.5
    assert roc_auc(np.array([]), neg) is None


def test_average_ranks_share_ties():
    np.testing.assert_array_equal(average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1, 3.5, 2])


def test_coverage_counts_per_axis_and_jointly():
    mean = np.zeros((4, 3))
    std = np.ones((4, 3))
    f = np.array([[0, 0, 0], [3.0, 0, 0], [3.01, 0, 0], [0, -4, 2.9]])
    c = coverage_3sigma(mean, std, f)
    assert c == {"fx": 0.75, "fy": 0.75, "fz": 1.0, "all": 0.5}


def test_standardised_rms_is_one_for_samples_of_the_predicted_gaussian():
    rng = np.random.default_rng(2)
    mean = rng.normal(size=(200_000, 3))
    std = np.array([0.5, 2.0, 10.0]) * np.ones((200_000, 3))
    f = mean + std * rng.normal(size=(200_000, 3))
    z = standardised_rms(mean, std, f)
    assert all(abs(z[a] - 1.0) < 0.01 for a in ("fx", "fy", "fz"))  # standard error 0.0016
    half = standardised_rms(mean, 2.0 * std, f)  # σ twice too wide
    assert all(abs(half[a] - 0.5) < 0.005 for a in ("fx", "fy", "fz"))
